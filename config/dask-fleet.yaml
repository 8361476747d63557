# Dask settings for the workers and scheduler of a cluster that runs `drift-observer fleet`
# (docs/fleet.md): the same as the embedded local cluster's (drift_observer.tools.fleet.
# LOCAL_CONFIG; a test keeps them equal). Point Dask at this file on every machine of the
# cluster before starting `dask scheduler` / `dask worker`:
#     DASK_CONFIG=/path/to/dask-fleet.yaml dask worker tcp://scheduler:8786 --nthreads 1
distributed:
  scheduler:
    allowed-failures: 1      # a task whose worker died is retried once, then a failed row
    worker-saturation: 1.0   # a worker holds only the task it runs
  admin:
    tick:
      interval: 1s           # the workers' periodic chores woken less often (the GIL)
    system-monitor:
      interval: 5s
  worker:
    memory:
      monitor-interval: 1s
    profile:
      enabled: false         # the statistical profiler samples every stack every 10 ms
  nanny:
    pre-spawn-environ:
      MALLOC_TRIM_THRESHOLD_: null   # Dask's 65536 turns off glibc's dynamic mmap threshold
      OMP_NUM_THREADS: 1
      MKL_NUM_THREADS: 1
      OPENBLAS_NUM_THREADS: 1
