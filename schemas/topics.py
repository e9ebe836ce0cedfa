"""Topic names and encodings of every MCAP channel longdpm writes or expects."""

# Camera topics of synthetic logs (what a real RGB-D camera driver would publish).
CAMERA_IMAGE = "/camera/color/compressed"          # foxglove.CompressedImage (jpeg or png)
CAMERA_DEPTH = "/camera/depth"                     # foxglove.RawImage 32FC1, metres
CAMERA_CALIBRATION = "/camera/calibration"         # foxglove.CameraCalibration

# Ground truth written by `longdpm synth` and the importers.
GT_CAMERA_POSE = "/gt/camera_pose"                 # foxglove.FrameTransform world -> camera (T_world_cam)
GT_CALIBRATION = "/gt/calibration"                 # foxglove.CameraCalibration
GT_DEPTH = "/gt/depth"                             # foxglove.RawImage 32FC1, metres
GT_OBJECT_ID = "/gt/object_id"                     # foxglove.RawImage 16UC1, object id per pixel
GT_DYNAMIC_MASK = "/gt/dynamic_mask"               # foxglove.RawImage mono8, 255 on moving objects
GT_REST_XYZ = "/gt/rest_xyz"                       # longdpm.tensor float32 (H, W, 3): rest-pose coordinates
GT_OBJECTS = "/gt/objects"                         # json: per-object world_from_rest affine at this time
GT_PREFIX = "/gt/"

# Pipeline outputs.
PRED_POINTS = "/longdpm/predict/points_xyz_chunk"  # longdpm.tensor float32 (H, W, 3), one per (source, target)
PRED_CONFIDENCE = "/longdpm/predict/confidence"    # longdpm.tensor float32 (H, W), one per (source, target)
PRED_CONFIDENCE_IMAGE = "/longdpm/predict/confidence_image"  # foxglove.CompressedImage jpeg preview (i == t)
PRED_CLOUD = "/longdpm/predict/cloud"              # foxglove.PointCloud preview in the chunk frame
PRED_CAMERA = "/longdpm/predict/T_chunk_cam"       # foxglove.FrameTransform chunk -> camera
PRED_CALIBRATION = "/longdpm/predict/calibration"  # foxglove.CameraCalibration (predicted intrinsics)

REGISTER_OVERLAP_CLOUD = "/longdpm/register/overlap_cloud"  # foxglove.PointCloud: anchors green, supports red
REGISTER_PAIR = "/longdpm/register/pair"           # json: the pair's Sim(3), fallback level and reason

WORLD_CLOUD = "/longdpm/world/cloud"               # foxglove.PointCloud, decimated, frame world
WORLD_CAMERA = "/longdpm/world/T_world_cam"        # foxglove.FrameTransform world -> camera
WORLD_CONFIDENCE_IMAGE = "/longdpm/world/confidence_image"  # foxglove.CompressedImage jpeg
WORLD_CALIBRATION = "/longdpm/world/calibration"   # foxglove.CameraCalibration
WORLD_IMAGE = "/longdpm/world/image"               # foxglove.CompressedImage (the source frame, for overlay)
WORLD_TRACKS = "/longdpm/world/tracks"             # foxglove.SceneUpdate: trajectories as line strips, by id
WORLD_CAMERA_PATH = "/longdpm/world/camera_path"   # foxglove.SceneUpdate: the camera centres as a line strip
WORLD_STATIC_MAP = "/longdpm/world/static_map"     # foxglove.PointCloud: decimated accumulated static points

PROVENANCE_METADATA = "longdpm.provenance"         # MCAP metadata record name
