"""Dense optical flow between consecutive frames and tracks chained along it (OpenCV DIS, no I/O).

A flow map is (H, W, 3) float32 [dx, dy, e]: the flow vector of each pixel and its forward-backward error e in
units of the consistency threshold (consistent where e < 1; :func:`fb_map`). Tracks follow pixels of one
source frame along the chained maps (:class:`Track`, :func:`chained_tracks`); a step's depth test needs the
frames' measured depth (:func:`probe_depth`) and ego-motion.
"""

from __future__ import annotations

import threading
from collections.abc import Callable, Iterator
from concurrent.futures import ThreadPoolExecutor

import cv2
import numpy as np

DIS_PRESETS = {"ultrafast": cv2.DISOPTICAL_FLOW_PRESET_ULTRAFAST, "fast": cv2.DISOPTICAL_FLOW_PRESET_FAST,
               "medium": cv2.DISOPTICAL_FLOW_PRESET_MEDIUM}
OUT_OF_VIEW = 1.0e4  # forward-backward error given to vectors that leave the image / samples outside it


def fb_map(F: np.ndarray, B: np.ndarray, gx: np.ndarray, gy: np.ndarray, threshold_px: float,
           threshold_rel: float) -> np.ndarray:
    """Flow map (H, W, 3) [dx, dy, e] of the forward flow F (H, W, 2) against the backward flow B (H, W, 2),
    with e = |F(x) + B(x + F(x))| / (threshold_px + threshold_rel |F(x)|), so a vector is consistent when
    e < 1; e = OUT_OF_VIEW where x + F(x) leaves the image. gx, gy (H, W) float32: the pixel grid."""
    H, W = gx.shape
    fx, fy = cv2.split(F)
    x1, y1 = gx + fx, gy + fy
    Bs = cv2.remap(B, x1, y1, cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE)
    bx, by = cv2.split(Bs)
    # np.hypot, not cv2.magnitude: the latter's result depends on the buffers' memory alignment (last bit)
    err = np.hypot(fx + bx, fy + by)
    err /= threshold_px + threshold_rel * np.hypot(fx, fy)
    err[(x1 < 0) | (x1 > W - 1) | (y1 < 0) | (y1 > H - 1)] = OUT_OF_VIEW
    return cv2.merge([fx, fy, err])


def dis_flows(grey: np.ndarray, preset: str, threshold_px: float, threshold_rel: float
              ) -> Iterator[tuple[np.ndarray, np.ndarray]]:
    """The forward (j -> j+1) and backward (j+1 -> j) flow maps (:func:`fb_map`) of every consecutive pair of
    grey (S, H, W) uint8, in order, by DIS with ``preset`` (a :data:`DIS_PRESETS` key). Lazy: close the
    iterator to stop early."""
    S, H, W = grey.shape
    if S < 2:
        return
    gx, gy = np.meshgrid(np.arange(W, dtype=np.float32), np.arange(H, dtype=np.float32))
    local = threading.local()

    def pair(j: int) -> tuple[np.ndarray, np.ndarray]:
        dis = getattr(local, "dis", None)
        if dis is None:
            dis = local.dis = cv2.DISOpticalFlow_create(DIS_PRESETS[preset])
        return dis.calc(grey[j], grey[j + 1], None), dis.calc(grey[j + 1], grey[j], None)

    def maps(F: np.ndarray, B: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        return (fb_map(F, B, gx, gy, threshold_px, threshold_rel),
                fb_map(B, F, gx, gy, threshold_px, threshold_rel))

    if cv2.getNumThreads() <= 1:  # one thread asked for (e.g. one of several workers on a machine)
        for j in range(S - 1):
            yield maps(*pair(j))
        return
    # DIS gains little from OpenCV's threads at these sizes and releases the GIL: on one helper thread, the
    # flows of later pairs are computed while the caller works on earlier ones. The consistency maps are made on
    # the caller's thread: the helper's DIS is the longer path, and the caller would otherwise wait for it.
    pool = ThreadPoolExecutor(1)  # two helpers only oversubscribe 2 cores
    try:
        for job in [pool.submit(pair, j) for j in range(S - 1)]:
            yield maps(*job.result())
    finally:
        pool.shutdown(cancel_futures=True)


def probe_depth(depth: np.ndarray, depth_ok: np.ndarray) -> np.ndarray:
    """(S, H, W) float32 measured depth, 0 where not ``depth_ok`` (what a track's end samples)."""
    return np.where(depth_ok, depth, 0.0).astype(np.float32)


class Track:
    """Track of a set of pixels of one source frame (dense: (H, W) grids; sparse: (1, n)): positions,
    validity, accumulated fb error (in units of the forward-backward threshold) and the measured depth at the
    current position (0: none)."""

    __slots__ = ("x", "y", "ok", "err", "z")

    def __init__(self, gx: np.ndarray, gy: np.ndarray, z: np.ndarray):
        self.x, self.y = gx.copy(), gy.copy()
        self.ok = np.ones(gx.shape, bool)
        self.err = np.zeros(gx.shape, np.float32)
        self.z = z.copy()

    def step(self, fmap: np.ndarray, zprobe: np.ndarray, T_next_prev: np.ndarray, Kinv_prev: np.ndarray,
             jump_rel: float) -> None:
        """Follow one flow map ([dx, dy, fb error in threshold units]) sampled bilinearly at the positions.

        A track also dies when the depth measured at its new position (``zprobe``: depth of the next frame,
        0 where invalid) disagrees by more than ``jump_rel`` with the depth its previous point has in the next
        camera (``T_next_prev``, the ego-motion): it slid onto another surface (occlusion boundary)."""
        a = (T_next_prev[2, :3] @ Kinv_prev).astype(np.float32)
        zpred = self.z * (a[0] * self.x + a[1] * self.y + a[2]) + np.float32(T_next_prev[2, 3])
        s = cv2.remap(fmap, self.x, self.y, cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT,
                      borderValue=(0.0, 0.0, OUT_OF_VIEW, 0.0))
        self.x += s[..., 0]
        self.y += s[..., 1]
        e = s[..., 2]
        z = cv2.remap(zprobe, self.x, self.y, cv2.INTER_NEAREST, borderMode=cv2.BORDER_CONSTANT, borderValue=0)
        jump = (self.z > 0) & (z > 0) & (np.abs(z - zpred) > jump_rel * np.abs(zpred))
        self.ok &= (e < 1.0) & ~jump
        self.err += np.minimum(e, 1.0)
        self.z = z


def chained_tracks(fwd: list[np.ndarray], bwd: list[np.ndarray], a: int, targets: set[int],
                   start: Callable[[], Track], motion: Callable[[int, int], np.ndarray], Kinv: np.ndarray,
                   zprobe: np.ndarray, jump_rel: float) -> Iterator[tuple[int, Track]]:
    """Follow frame a's pixels along the chained flows to each target frame in the chunk, nearest first, with
    one fresh track (``start()``) per direction.

    fwd, bwd: the S-1 flow maps F_j (j -> j+1) and B_j (j+1 -> j); ``motion(j, k)``: the (4, 4) ego-motion
    T_k_j of one step; Kinv (S, 3, 3) the inverse intrinsics; zprobe (S, H, W) the measured depth
    (:func:`probe_depth`). Yields (target, track) with the track at that target; it moves on afterwards, so copy
    what you keep."""
    S = zprobe.shape[0]
    for d in (1, -1):
        dest = sorted((b for b in targets if (b - a) * d > 0 and 0 <= b < S), key=lambda b: abs(b - a))
        if not dest:
            continue
        tr, j = start(), a
        for b in dest:
            while j != b:
                tr.step(fwd[j] if d > 0 else bwd[j - 1], zprobe[j + d], motion(j, j + d), Kinv[j], jump_rel)
                j += d
            yield b, tr
