# Example config for a nightly `longdpm batch` over an RGB-D archive (stage -> params; `longdpm config show
# --config workflows/nightly.yaml` prints the resolved values). Everything not named here keeps its default.
#
#   longdpm batch /data/archive --store /data/longdpm-store --config workflows/nightly.yaml
#
# Changing any value below re-executes that stage and its dependents for every video, and nothing else.
chunk:
  length: 16          # frames per chunk: prediction memory is bounded by this
  overlap: 4          # frames shared by adjacent chunks (registration and association work on them)
predict:
  predictor: rgbd-flow   # weights-free, CPU; a model on GPU workers: predictor: torch (+ --device cuda)
register:
  method: static-irls
associate:
  refine: se3
