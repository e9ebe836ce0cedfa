"""Frame, unit and time conventions. Every name in the code base follows these.

- Cameras are OpenCV optical frames: x right, y down, z forward.
- ``T_a_b`` is a 4x4 rigid (or similarity) transform mapping points from frame ``b`` into frame ``a``:
  ``p_a = T_a_b @ p_b``. ``T_world_cam`` is therefore the camera pose (camera-to-world).
- A similarity is stored as ``(scale, quat_xyzw, translation)`` with ``p_a = scale * R @ p_b + t``.
- Quaternions are scalar-last ``quat_xyzw`` (as TUM files and Foxglove).
- Times are integer nanoseconds since the Unix epoch: ``log_time_ns``. Frames are identified by their log time;
  ``frame`` integers are the 0-based index of a frame in the video's image topic.
- ``world`` is the first camera of the video; ``chunk_<k>`` is the first camera of chunk k, at the chunk's own
  (arbitrary) scale.
- Metric units are metres for synthetic ground truth and real depth; predictor outputs have arbitrary scale.
"""

WORLD_FRAME = "world"
CAMERA_FRAME = "camera"


def chunk_frame(chunk: int) -> str:
    """Frame id of chunk ``chunk``'s coordinate system (its first camera)."""
    return f"chunk_{chunk:05d}"
