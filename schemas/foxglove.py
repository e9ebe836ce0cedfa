"""Builders for the Foxglove protobuf messages longdpm writes. Arrays in, messages out; no I/O here."""

from __future__ import annotations

import numpy as np
from foxglove_schemas_protobuf.CameraCalibration_pb2 import CameraCalibration
from foxglove_schemas_protobuf.CompressedImage_pb2 import CompressedImage
from foxglove_schemas_protobuf.FrameTransform_pb2 import FrameTransform
from foxglove_schemas_protobuf.PackedElementField_pb2 import PackedElementField
from foxglove_schemas_protobuf.PointCloud_pb2 import PointCloud
from foxglove_schemas_protobuf.RawImage_pb2 import RawImage
from foxglove_schemas_protobuf.SceneUpdate_pb2 import SceneUpdate

from schemas.geometry_np import matrix_to_quat_xyzw

POINT_DTYPE = np.dtype(
    [("x", "<f4"), ("y", "<f4"), ("z", "<f4"), ("red", "u1"), ("green", "u1"), ("blue", "u1"), ("alpha", "u1")]
)
_POINT_FIELDS = [
    ("x", 0, PackedElementField.FLOAT32),
    ("y", 4, PackedElementField.FLOAT32),
    ("z", 8, PackedElementField.FLOAT32),
    ("red", 12, PackedElementField.UINT8),
    ("green", 13, PackedElementField.UINT8),
    ("blue", 14, PackedElementField.UINT8),
    ("alpha", 15, PackedElementField.UINT8),
]


def point_cloud(points_xyz: np.ndarray, rgb_u8: np.ndarray, frame_id: str, log_time_ns: int,
                alpha_u8: np.ndarray | None = None) -> PointCloud:
    """foxglove.PointCloud with separate red/green/blue/alpha fields. points (N, 3), rgb (N, 3) uint8."""
    n = len(points_xyz)
    buf = np.empty(n, dtype=POINT_DTYPE)
    buf["x"], buf["y"], buf["z"] = points_xyz[:, 0], points_xyz[:, 1], points_xyz[:, 2]
    buf["red"], buf["green"], buf["blue"] = rgb_u8[:, 0], rgb_u8[:, 1], rgb_u8[:, 2]
    buf["alpha"] = 255 if alpha_u8 is None else alpha_u8
    msg = PointCloud(frame_id=frame_id, point_stride=POINT_DTYPE.itemsize, data=buf.tobytes(),
                     fields=[PackedElementField(name=n_, offset=o, type=t) for n_, o, t in _POINT_FIELDS])
    msg.pose.orientation.w = 1.0  # an unset quaternion is all zeros, which Foxglove rejects
    msg.timestamp.FromNanoseconds(int(log_time_ns))
    return msg


def frame_transform(T_parent_child: np.ndarray, parent: str, child: str, log_time_ns: int) -> FrameTransform:
    """foxglove.FrameTransform: the child's pose in the parent frame. A similarity's scale is dropped."""
    R = T_parent_child[:3, :3]
    scale = np.cbrt(np.linalg.det(R))
    q = matrix_to_quat_xyzw(R / scale)
    msg = FrameTransform(parent_frame_id=parent, child_frame_id=child)
    msg.timestamp.FromNanoseconds(int(log_time_ns))
    msg.translation.x, msg.translation.y, msg.translation.z = (float(v) for v in T_parent_child[:3, 3])
    msg.rotation.x, msg.rotation.y, msg.rotation.z, msg.rotation.w = (float(v) for v in q)
    return msg


def raw_image(array: np.ndarray, encoding: str, frame_id: str, log_time_ns: int) -> RawImage:
    """foxglove.RawImage; ``encoding`` one of rgb8, bgr8, mono8, 16UC1, 32FC1."""
    arr = np.ascontiguousarray(array)
    h, w = arr.shape[:2]
    msg = RawImage(frame_id=frame_id, width=w, height=h, encoding=encoding, step=arr.strides[0], data=arr.tobytes())
    msg.timestamp.FromNanoseconds(int(log_time_ns))
    return msg


def compressed_image(data: bytes, fmt: str, frame_id: str, log_time_ns: int) -> CompressedImage:
    """foxglove.CompressedImage; ``fmt`` is "jpeg" or "png"."""
    msg = CompressedImage(frame_id=frame_id, data=data, format=fmt)
    msg.timestamp.FromNanoseconds(int(log_time_ns))
    return msg


def camera_calibration(K: np.ndarray, width: int, height: int, frame_id: str, log_time_ns: int) -> CameraCalibration:
    """foxglove.CameraCalibration of a pinhole camera without distortion. K (3, 3)."""
    P = np.zeros((3, 4))
    P[:, :3] = K
    msg = CameraCalibration(frame_id=frame_id, width=int(width), height=int(height), distortion_model="plumb_bob",
                            D=[0.0] * 5, K=[float(v) for v in K.ravel()], R=[1, 0, 0, 0, 1, 0, 0, 0, 1],
                            P=[float(v) for v in P.ravel()])
    msg.timestamp.FromNanoseconds(int(log_time_ns))
    return msg


def confidence_preview(confidence: np.ndarray) -> np.ndarray:
    """Map confidences (>= 1, V-DPM style) to a mono8 image: log scale, robustly normalised."""
    c = np.log(np.maximum(confidence, 1e-6))
    hi = float(np.percentile(c, 99)) if c.size else 1.0
    return np.clip(255.0 * c / max(hi, 1e-6), 0, 255).astype(np.uint8)


def id_colour(track_id: int) -> tuple[float, float, float]:
    """A stable, well-spread RGB colour in [0, 1] per id (golden-ratio hue steps)."""
    import colorsys

    return colorsys.hsv_to_rgb((int(track_id) * 0.6180339887) % 1.0, 0.85, 0.95)


def line_strips(strips: list[np.ndarray], ids: list[str], rgb: list[tuple[float, float, float]], frame_id: str,
                log_time_ns: int, thickness_px: float = 2.0) -> SceneUpdate:
    """foxglove.SceneUpdate with one entity per polyline (points (n_i, 3)), drawn at a constant pixel width."""
    msg = SceneUpdate()
    for pts, ident, (r, g, b) in zip(strips, ids, rgb):
        e = msg.entities.add(frame_id=frame_id, id=ident)
        e.timestamp.FromNanoseconds(int(log_time_ns))
        line = e.lines.add(type=0, thickness=thickness_px, scale_invariant=True)  # 0 = LINE_STRIP
        line.pose.orientation.w = 1.0
        line.color.r, line.color.g, line.color.b, line.color.a = r, g, b, 1.0
        for x, y, z in np.asarray(pts, dtype=np.float64):
            line.points.add(x=x, y=y, z=z)
    return msg
