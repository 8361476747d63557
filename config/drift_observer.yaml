# Parameters of the drift_observer node (ros2 run ... --ros-args --params-file this.yaml),
# also read by `drift-observer replay IN OUT --params this.yaml`.
drift_observer:
  ros__parameters:
    a: 0.9                # discrete sensor pole at sample_period, [0, 1)
    tau: 0.75             # sensor pure delay (s), [0, max_delay]
    noise_ratio: 1.0      # sigma_w^2 / sigma_v^2, > 0
    sample_period: 0.1    # filter step (s), read-only at runtime
    sensor_timeout: 1.0   # older sensor samples are not used (s)
    model_timeout: 0.5    # older model samples stop the filter (s)
    initial_drift: 0.0    # ppm, when no checkpoint is restored
    state_file: ""        # checkpoint file for the drift; "" = no persistence
    max_delay: 5.0        # history depth (s), read-only at runtime
    drift_limit: 200.0    # diagnostics warn above |drift| (ppm)
