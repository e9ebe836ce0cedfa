# Dask config for workers started by hand (`dask worker`): point DASK_CONFIG at this folder, e.g.
#   DASK_CONFIG=/opt/longdpm/workflows/dask dask worker tcp://SCHED:8786 --nthreads 1 --resources "CPU=1"
# The nanny's default MALLOC_TRIM_THRESHOLD_=65536 turns off glibc's adaptive mmap threshold, and longdpm's
# stages ran 1.7x slower with it (docs/benchmarks.md). These are the settings `longdpm` itself and the local
# cluster of `longdpm batch` run with (pipeline/allocator.py): freed multi-MB arrays stay in the heap for reuse,
# in at most two malloc arenas.
distributed:
  nanny:
    pre-spawn-environ:
      MALLOC_MMAP_THRESHOLD_: "33554432"
      MALLOC_TRIM_THRESHOLD_: "268435456"
      MALLOC_TOP_PAD_: "67108864"
      MALLOC_ARENA_MAX: "2"
