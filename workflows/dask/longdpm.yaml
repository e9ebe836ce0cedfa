# Dask config for workers started by hand (`dask worker`): point DASK_CONFIG at this folder, e.g.
#   DASK_CONFIG=/opt/longdpm/workflows/dask dask worker tcp://SCHED:8786 --nthreads 1 --resources "CPU=1"
# The nanny's default MALLOC_TRIM_THRESHOLD_=65536 turns off glibc's adaptive mmap threshold, and longdpm's
# stages ran 1.7x slower with it (docs/benchmarks.md); the local cluster of `longdpm batch` unsets it the same way.
distributed:
  nanny:
    pre-spawn-environ:
      MALLOC_TRIM_THRESHOLD_: null
