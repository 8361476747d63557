# Parameters of the drift_observer node (ros2 run ... --ros-args --params-file this.yaml),
# also read by `drift-observer replay IN OUT --params this.yaml`.
# '/**' applies to the node under any namespace and node name (launch files, two benches).
# It is a wildcard section, so a name no node declares is ignored there; put settings for
# one node under its own key (drift_observer: or /bench1/drift_observer:), where an unknown
# name is an error naming the closest known one.
/**:
  ros__parameters:
    a: 0.9                # discrete sensor pole at sample_period, [0, 0.999999999]
    tau: 0.75             # sensor pure delay (s), [0, max_delay]
    noise_ratio: 1.0      # sigma_w^2 / sigma_v^2, [1e-12, 1e12]
    sample_period: 0.1    # filter step (s), read-only at runtime
    sensor_timeout: 1.0   # older sensor samples are not used (s)
    sensor_stamp: receive # node only, read-only: sample time = receive, or source (DDS stamp)
    model_timeout: 0.5    # older model samples stop the filter (s)
    initial_drift: 0.0    # ppm, when no checkpoint is restored (and after ~/reset)
    initial_drift_ratio: 0.0  # its error variance / sigma_v^2: 0 steady-state start, 1e6 vague
    state_file: ""        # checkpoint file for the drift; "" = no persistence
    max_delay: 5.0        # history depth (s), (0, 60], read-only at runtime
    drift_limit: 200.0    # diagnostics warn above |drift| (ppm)
    valid_range: [-500.0, 5000.0]  # plausible model/sensor values (ppm), read-only
    hold_drift: false     # true: drift held (no sensor updates), estimates still published
    clock_jump_threshold: 1.0  # a clock going back further resets the delay line (s)
    drift_std_window: 100.0  # window of nox/drift_std (s of sensor updates)
    drift_map:            # the operating-point drift map (docs/drift-map.md)
      enabled: false      # read-only: learn and publish the map (engine/speed, engine/fuel_mass in)
      speed_breakpoints: [1000.0, 1500.0, 2000.0, 2500.0, 3000.0]  # rpm, read-only
      fuel_breakpoints: [5.0, 15.0, 25.0, 35.0, 45.0]             # mg/stroke, read-only
      learning: true      # false freezes the map (still used for nox/estimate_map)
      file: ""            # read-only: start from this map file (replay --map-out)
      op_timeout: 0.5     # older speed/fuel samples are stale (s)
