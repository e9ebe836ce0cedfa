"""Importers: turn public RGB-D / video datasets on disk into one longdpm input MCAP each.

Every importer writes the same standard Foxglove channels as ``longdpm synth`` (frame id ``camera``), per frame at
its ``log_time_ns``:

- ``/camera/color/compressed`` ``foxglove.CompressedImage``. JPEG and PNG sources are copied byte for byte (the
  format is taken from the file's magic bytes, not its extension); video frames are encoded as JPEG quality 95.
- ``/camera/depth`` ``foxglove.RawImage`` when the dataset has depth: TUM as ``32FC1`` metres (raw / 5000, exact
  in float32), 7-Scenes as ``16UC1`` millimetres (the raw PNG values, lossless; 65535 -> 0). 0 = invalid.
- ``/camera/calibration`` ``foxglove.CameraCalibration`` on every frame, when intrinsics are known.
- ``/gt/camera_pose`` ``foxglove.FrameTransform`` ``world`` -> ``camera`` (``T_world_cam``, camera-to-world, in
  the dataset's world frame) and ``/gt/calibration`` when the dataset has ground truth.

Log times are the dataset's own timestamps when it has them (TUM), else ``LOG_TIME_START_NS + i * period_ns``
(``i`` the frame number in the file name for 7-Scenes, the 0-based frame index otherwise). The MCAP carries a
``longdpm.provenance`` record ``{"stage": "import", "importer", "source", "params", "version"}``. It is written to
``<out>.tmp-<pid>`` and moved into place with ``os.replace`` only when complete; on any failure the temp file is
deleted, so there is never a partial output.

Problems with the input are :class:`~pipeline.errors.InputError`, bad arguments
:class:`~pipeline.errors.ConfigError`; each is one line naming the problem and the fix.
"""

from stages.io.importers.common import LOG_TIME_START_NS
from stages.io.importers.frames import import_frames
from stages.io.importers.sevenscenes import import_sevenscenes
from stages.io.importers.tum import TUM_INTRINSICS, import_tum, tum_intrinsics_for

__all__ = ["LOG_TIME_START_NS", "TUM_INTRINSICS", "import_frames", "import_sevenscenes", "import_tum",
           "tum_intrinsics_for"]
