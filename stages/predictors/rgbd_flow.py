"""``rgbd-flow``: a CPU, weights-free local predictor for RGB-D logs (dense optical flow + metric depth).

No learned model: the chunk's geometry comes from the sensor depth, its motion from OpenCV DIS optical flow.
Per chunk of S frames (local index j = 0..S-1):

1. Flow. DIS (``dis_preset``) between consecutive grey frames, forward F_j (j -> j+1) and backward B_j
   (j+1 -> j). A forward vector is kept when the backward flow sampled at its end point brings it back within
   ``fb_threshold_px`` (forward-backward consistency; fails at occlusions, out-of-view motion and flow errors);
   the same test runs for the backward field.
2. Ego-motion. Consistent matches whose depth is valid at both ends (> 0, inside [``min_depth_m``,
   ``max_depth_m``], away from depth discontinuities) are lifted to 3D in their cameras. On a seeded random
   subsample (``ransac_samples``) a 3-point RANSAC (``ransac_iterations`` hypotheses, inlier residual
   ``ransac_threshold_rel`` x depth) picks the rigid motion, refined by depth-weighted Kabsch
   (:func:`stages.geometry.sim3.umeyama_sim3`, ``with_scale=False``) on its inliers. Chaining the steps gives
   ``T_chunk_cam`` (first camera = identity) at metric scale.
3. Tracks. For source frame i the flow is chained to every needed target t (forward for t > i, backward for
   t < i) by bilinear sampling of the flow fields at the tracked positions (``cv2.remap``). A track stays valid
   while every step passes the forward-backward test and stays inside the image. P_i(t) is the depth at t at the
   tracked pixel (nearest sample) lifted in camera t and moved to the chunk frame with T_chunk_cam[t]; P_i(i) is
   the depth of frame i lifted. Lost tracks (occluded, left the view, no depth at t) fall back to the static
   assumption P_i(t) = P_i(i) with low confidence. Invalid depth (0, NaN, below ``min_depth_m``) is filled with
   the nearest valid depth of the frame (its median when none is valid) at confidence near 1; depth beyond
   ``max_depth_m`` (e.g. sky in a rendered log) is clamped to it at the same confidence.
4. Dynamic pixels. Each source frame's pixels are tracked ``dynamic_baseline`` frames ahead (behind at the end
   of the chunk); a pixel whose tracked 3D point moved, in the chunk frame, by more than
   ``dynamic_threshold_rel`` x its depth is flagged dynamic (the 3D residual after removing the ego-motion).
5. Confidence C = 1 + exp(x) with x = ``conf_base`` minus penalties: per pixel of accumulated
   forward-backward error (``conf_fb_scale``), per frame of track length (``conf_track_scale``), per unit of
   the 3D residual in ``dynamic_threshold_rel`` units (``conf_residual_scale``, capped), for dynamic flags
   (``conf_dynamic_penalty``) and depth discontinuities (``conf_edge_penalty``); lost tracks get
   ``conf_lost`` and filled / clamped depth ``conf_invalid``.

Deterministic: the RANSAC subsamples and hypotheses come from ``seed`` and the chunk index; DIS and the
rest are deterministic for a fixed OpenCV build. :meth:`RgbdFlowPredictor.analyse` returns the intermediate
per-chunk state (poses, dynamic flags, per-step inlier counts) for diagnostics and tests.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Literal

import cv2
import numpy as np
from pydantic import Field, model_validator

from pipeline.errors import InputError
from pipeline.params import StageParams
from stages.geometry.sim3 import umeyama_sim3
from stages.predictors.base import ChunkInput, ChunkPrediction

_PRESETS = {"ultrafast": cv2.DISOPTICAL_FLOW_PRESET_ULTRAFAST, "fast": cv2.DISOPTICAL_FLOW_PRESET_FAST,
            "medium": cv2.DISOPTICAL_FLOW_PRESET_MEDIUM}
_BIG = 1.0e4  # forward-backward error given to vectors that leave the image / samples outside it


class RgbdFlowParams(StageParams):
    dis_preset: Literal["ultrafast", "fast", "medium"] = "medium"
    """OpenCV DIS optical-flow preset (medium ~5 ms, fast ~1.5 ms per 320x240 flow on 2 cores)."""
    fb_threshold_px: float = Field(1.0, gt=0)
    """Forward-backward consistency threshold in pixels: larger errors invalidate a flow vector (per step)."""
    min_depth_m: float = Field(0.1, ge=0)
    """Depth below this (metres) is treated as invalid (sensor noise / no return) and filled."""
    max_depth_m: float = Field(80.0, gt=0)
    """Depth beyond this (metres) is unreliable: not used for ego-motion, clamped here, low confidence."""
    edge_threshold_rel: float = Field(0.05, gt=0)
    """Relative depth jump to a 4-neighbour that marks a depth discontinuity (mixed / flying pixels)."""
    ransac_samples: int = Field(2000, ge=10)
    """Matches subsampled per consecutive frame pair for the ego-motion RANSAC and refinement."""
    ransac_iterations: int = Field(256, ge=1)
    """3-point rigid-motion hypotheses per consecutive frame pair."""
    ransac_threshold_rel: float = Field(0.01, gt=0)
    """RANSAC inlier threshold on the 3D residual after the camera motion, relative to the point's depth."""
    refine_iterations: int = Field(3, ge=0)
    """Re-select inliers and re-solve the depth-weighted Kabsch this many times after RANSAC."""
    icp_iterations: int = Field(6, ge=0)
    """Gauss-Newton iterations of the point-to-plane ICP + flow refinement per frame pair (0: flow only)."""
    icp_samples: int = Field(3000, ge=10)
    """Static (RANSAC-consistent) pixels subsampled for the refinement per frame pair."""
    icp_sigma_rel: float = Field(0.003, gt=0)
    """Expected point-to-plane residual of the depth, relative to depth (sensor noise)."""
    icp_assoc_rel: float = Field(0.05, gt=0)
    """Projective ICP associations farther than this (relative to depth) from the target plane are dropped."""
    flow_sigma_px: float = Field(1.0, gt=0)
    """Expected flow error in pixels: weight of the flow matches against the geometric term."""
    huber_k: float = Field(2.0, gt=0)
    """Huber kernel threshold of the refinement, in sigmas."""
    min_matches: int = Field(30, ge=3)
    """Fewer valid matches (or RANSAC inliers) than this: keep the previous step's motion (or identity)."""
    dynamic_baseline: int = Field(3, ge=1)
    """Frames between a source frame and the target its 3D residual (dynamic test) is measured at."""
    dynamic_threshold_rel: float = Field(0.02, gt=0)
    """3D residual after the ego-motion, relative to depth, above which a pixel is flagged dynamic."""
    seed: int = 0
    """Seed of the RANSAC subsample and hypotheses (combined with the chunk index)."""
    conf_base: float = 3.0
    """Log-confidence x of a well-measured static point (C = 1 + exp(x))."""
    conf_fb_scale: float = Field(1.0, ge=0)
    """Log-confidence lost per pixel of forward-backward error accumulated along the track."""
    conf_track_scale: float = Field(0.05, ge=0)
    """Log-confidence lost per frame of track length |t - i|."""
    conf_residual_scale: float = Field(0.5, ge=0)
    """Log-confidence lost per dynamic_threshold_rel of 3D residual after the ego-motion (capped at 4 units)."""
    conf_dynamic_penalty: float = Field(2.0, ge=0)
    """Extra log-confidence lost on dynamic-flagged pixels."""
    conf_edge_penalty: float = Field(1.0, ge=0)
    """Log-confidence lost on depth discontinuities (at the source, or at the track's end for t != i)."""
    conf_lost: float = -2.0
    """Log-confidence of the static fall-back P_i(t) = P_i(i) where the track is lost."""
    conf_invalid: float = -5.0
    """Log-confidence of points whose depth was filled (invalid) or clamped (beyond max_depth_m): C ~ 1."""

    @model_validator(mode="after")
    def _depth_range(self) -> "RgbdFlowParams":
        if not self.min_depth_m < self.max_depth_m:
            raise ValueError(f"min_depth_m ({self.min_depth_m}) must be < max_depth_m ({self.max_depth_m})")
        return self


@dataclass
class RgbdFlowState:
    """Per-chunk intermediate results of :meth:`RgbdFlowPredictor.analyse` (local frame indices)."""

    T_chunk_cam: np.ndarray                  # (S, 4, 4) camera-to-chunk, metric
    depth: np.ndarray                        # (S, H, W) float32 depth used for lifting (filled / clamped)
    depth_ok: np.ndarray                     # (S, H, W) bool: measured depth inside the range
    edge: np.ndarray                         # (S, H, W) bool: depth discontinuity
    fwd: list[np.ndarray]                    # S-1 (H, W, 3) float32: [dx, dy, fb error] of F_j
    bwd: list[np.ndarray]                    # S-1 (H, W, 3) float32: [dx, dy, fb error] of B_j
    matches: np.ndarray                      # (S-1,) valid 3D-3D matches per step
    inliers: np.ndarray                      # (S-1,) RANSAC/refinement inliers per step (0: motion not estimated)
    dynamic: np.ndarray | None = None        # (S, H, W) bool: dynamic flag per source frame
    residual: np.ndarray | None = None       # (S, H, W) float32 relative 3D residual (0 where unknown)
    rays: list[np.ndarray] = field(default_factory=list)  # S (H, W, 3) K^-1 [u, v, 1]


class _Track:
    """Dense track of every pixel of one source frame: positions, validity and accumulated fb error."""

    __slots__ = ("x", "y", "ok", "err", "frame")

    def __init__(self, gx: np.ndarray, gy: np.ndarray, frame: int):
        self.x, self.y = gx.copy(), gy.copy()
        self.ok = np.ones(gx.shape, bool)
        self.err = np.zeros(gx.shape, np.float32)
        self.frame = frame

    def step(self, fmap: np.ndarray, thr: float, frame: int) -> None:
        s = cv2.remap(fmap, self.x, self.y, cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT,
                      borderValue=(0.0, 0.0, _BIG, 0.0))
        self.x += s[..., 0]
        self.y += s[..., 1]
        self.ok &= s[..., 2] < thr
        self.err += np.minimum(s[..., 2], thr)
        self.frame = frame


def _edges(depth: np.ndarray, rel: float) -> np.ndarray:
    """Pixels with a relative depth jump > rel to a 4-neighbour."""
    logd = np.log(np.maximum(depth, 1e-6))
    thr = np.log1p(rel)
    e = np.zeros(depth.shape, bool)
    dx = np.abs(np.diff(logd, axis=1)) > thr
    dy = np.abs(np.diff(logd, axis=0)) > thr
    e[:, 1:] |= dx
    e[:, :-1] |= dx
    e[1:, :] |= dy
    e[:-1, :] |= dy
    return e


def _fill_nearest(depth: np.ndarray, ok: np.ndarray, fallback: float) -> np.ndarray:
    """Replace pixels where ``ok`` is False by the nearest ok pixel's depth (``fallback`` when none is)."""
    if ok.all():
        return depth
    if not ok.any():
        return np.full(depth.shape, fallback, np.float32)
    src = np.where(ok, 0, 255).astype(np.uint8)  # distance to the nearest zero (= valid) pixel
    _, labels = cv2.distanceTransformWithLabels(src, cv2.DIST_L2, 3, labelType=cv2.DIST_LABEL_PIXEL)
    lut = np.zeros(int(labels.max()) + 1, np.float32)
    lut[labels[ok]] = depth[ok]
    return np.where(ok, depth, lut[labels]).astype(np.float32)


def _batched_kabsch(P: np.ndarray, Q: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Rigid (R, t) with Q ~ R P + t for each of M point triples: P, Q (M, k, 3) -> R (M, 3, 3), t (M, 3)."""
    cp, cq = P.mean(axis=1), Q.mean(axis=1)
    Hm = np.einsum("mki,mkj->mij", Q - cq[:, None], P - cp[:, None])  # sum (q - cq)(p - cp)^T
    U, _, Vt = np.linalg.svd(Hm)
    d = np.sign(np.linalg.det(U) * np.linalg.det(Vt))
    d[d == 0] = 1.0
    U[:, :, 2] *= d[:, None]
    R = U @ Vt
    t = cq - np.einsum("mij,mj->mi", R, cp)
    return R, t


def _lift(z: np.ndarray, x: np.ndarray, y: np.ndarray, Kinv: np.ndarray) -> np.ndarray:
    """Camera-frame points (..., 3) of depth z at pixel positions (x, y)."""
    rx = Kinv[0, 0] * x + Kinv[0, 1] * y + Kinv[0, 2]
    ry = Kinv[1, 0] * x + Kinv[1, 1] * y + Kinv[1, 2]
    rz = Kinv[2, 0] * x + Kinv[2, 1] * y + Kinv[2, 2]
    return np.stack([rx * z, ry * z, rz * z], axis=-1)


def _skew_sum(Xw: np.ndarray) -> np.ndarray:
    """sum_n [x_n]_x for the rows of Xw (the cross-product matrix is linear in x)."""
    x, y, z = Xw.sum(axis=0)
    return np.array([[0.0, -z, y], [z, 0.0, -x], [-y, x, 0.0]])


def _to_chunk(T: np.ndarray, X: np.ndarray) -> np.ndarray:
    return (X @ T[:3, :3].T.astype(np.float32) + T[:3, 3].astype(np.float32)).astype(np.float32)


class RgbdFlowPredictor:
    """Depth + DIS optical flow predictor; see the module docstring for the method.

    ``num_threads``: OpenCV threads while predicting (None keeps the process setting; pass 1 in multi-threaded
    workers). It is restored afterwards and never changes results.
    """

    name = "rgbd-flow"

    def __init__(self, params: RgbdFlowParams, num_threads: int | None = None):
        self.p = params
        self.num_threads = num_threads

    # ------------------------------------------------------------------ public API

    def predict(self, chunk: ChunkInput, pairs: list[tuple[int, int]]) -> ChunkPrediction:
        self._check(chunk)
        prev = cv2.getNumThreads()
        if self.num_threads is not None:
            cv2.setNumThreads(int(self.num_threads))
        try:
            return self._predict(chunk, pairs)[0]
        finally:
            if self.num_threads is not None:
                cv2.setNumThreads(prev)

    def analyse(self, chunk: ChunkInput, pairs: list[tuple[int, int]] | None = None
                ) -> tuple[ChunkPrediction, RgbdFlowState]:
        """Like :meth:`predict` (own-time pairs only when ``pairs`` is None), plus the intermediate state."""
        self._check(chunk)
        if pairs is None:
            pairs = [(int(f), int(f)) for f in chunk.frames]
        return self._predict(chunk, pairs)

    # ------------------------------------------------------------------ steps

    def _check(self, chunk: ChunkInput) -> None:
        if chunk.depth_m is None:
            raise InputError(f"chunk {chunk.chunk} of {chunk.source_path} has no depth: rgbd-flow needs a depth "
                             "topic; pass --depth-topic or use a monocular predictor")
        if chunk.K is None:
            raise InputError(f"chunk {chunk.chunk} of {chunk.source_path} has no intrinsics: rgbd-flow needs a "
                             "calibration topic; pass --calibration-topic or use a monocular predictor")
        if chunk.depth_m.shape != chunk.rgb.shape[:3]:
            raise InputError(f"chunk {chunk.chunk}: depth {chunk.depth_m.shape} does not match images "
                             f"{chunk.rgb.shape[:3]}; pass --depth-topic with depth aligned to the colour camera")

    def _prepare(self, chunk: ChunkInput) -> RgbdFlowState:
        p = self.p
        rgb = chunk.rgb
        S, H, W = rgb.shape[:3]
        raw = np.nan_to_num(np.asarray(chunk.depth_m, np.float32), nan=0.0, posinf=0.0, neginf=0.0)
        measured = raw >= max(p.min_depth_m, 1e-6)
        depth_ok = measured & (raw <= p.max_depth_m)
        fallback = float(np.median(raw[depth_ok])) if depth_ok.any() else 1.0
        depth = np.empty((S, H, W), np.float32)
        edge = np.empty((S, H, W), bool)
        for j in range(S):
            d = np.minimum(raw[j], p.max_depth_m)
            depth[j] = _fill_nearest(d, measured[j], fallback)
            edge[j] = _edges(depth[j], p.edge_threshold_rel)
        K = np.asarray(chunk.K, np.float64)
        gx, gy = np.meshgrid(np.arange(W, dtype=np.float32), np.arange(H, dtype=np.float32))
        rays = [_lift(np.ones((H, W), np.float32), gx, gy, np.linalg.inv(K[j]).astype(np.float32)) for j in range(S)]

        fwd, bwd = [], []
        if S > 1:
            dis = cv2.DISOpticalFlow_create(_PRESETS[p.dis_preset])
            grey = [cv2.cvtColor(np.ascontiguousarray(im), cv2.COLOR_RGB2GRAY) for im in rgb]
            for j in range(S - 1):
                F = dis.calc(grey[j], grey[j + 1], None)
                B = dis.calc(grey[j + 1], grey[j], None)
                fwd.append(self._fb_map(F, B, gx, gy))
                bwd.append(self._fb_map(B, F, gx, gy))
        return RgbdFlowState(T_chunk_cam=np.tile(np.eye(4), (S, 1, 1)), depth=depth, depth_ok=depth_ok, edge=edge,
                             fwd=fwd, bwd=bwd, matches=np.zeros(max(S - 1, 0), int),
                             inliers=np.zeros(max(S - 1, 0), int), rays=rays)

    @staticmethod
    def _fb_map(F: np.ndarray, B: np.ndarray, gx: np.ndarray, gy: np.ndarray) -> np.ndarray:
        """[dx, dy, |F(x) + B(x + F(x))|] with error _BIG where x + F(x) leaves the image."""
        H, W = gx.shape
        x1, y1 = gx + F[..., 0], gy + F[..., 1]
        Bs = cv2.remap(B, x1, y1, cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE)
        err = np.hypot(F[..., 0] + Bs[..., 0], F[..., 1] + Bs[..., 1])
        inside = (x1 >= 0) & (x1 <= W - 1) & (y1 >= 0) & (y1 <= H - 1)
        err = np.where(inside, err, _BIG)
        return np.dstack([F, err]).astype(np.float32)

    def _ego_motion(self, st: RgbdFlowState, chunk: ChunkInput) -> None:
        p = self.p
        S, H, W = st.depth.shape
        K = np.asarray(chunk.K, np.float64)
        rng = np.random.default_rng([p.seed, int(chunk.chunk), 0x52474244])
        gx, gy = np.meshgrid(np.arange(W, dtype=np.float32), np.arange(H, dtype=np.float32))
        usable = st.depth_ok & ~st.edge
        cams = [st.depth[j][..., None] * st.rays[j] for j in range(S)]  # camera-frame points (H, W, 3)
        prev_T = np.eye(4)
        for j in range(S - 1):
            fm = st.fwd[j]
            x1, y1 = gx + fm[..., 0], gy + fm[..., 1]
            cand = (fm[..., 2] < p.fb_threshold_px) & usable[j]
            xi = np.clip(np.rint(x1), 0, W - 1).astype(np.intp)
            yi = np.clip(np.rint(y1), 0, H - 1).astype(np.intp)
            cand &= usable[j + 1][yi, xi]
            idx = np.flatnonzero(cand)
            st.matches[j] = idx.size
            T_rel = None
            if idx.size >= p.min_matches:
                sub = np.sort(rng.choice(idx, p.ransac_samples, replace=False)) if idx.size > p.ransac_samples else idx
                X = cams[j].reshape(-1, 3)[sub].astype(np.float64)
                Y = self._flow_targets(st.depth[j + 1], x1.ravel()[sub], y1.ravel()[sub], K[j + 1])
                T_rel, inl = self._ransac(X, Y, X[:, 2], rng, prev_T)
                st.inliers[j] = int(inl.sum())
                if T_rel is not None and p.icp_iterations > 0:
                    # geometric refinement on pixels whose flow agrees with the RANSAC motion (static)
                    Xa = cams[j].reshape(-1, 3)[idx].astype(np.float64)
                    Ya = self._flow_targets(st.depth[j + 1], x1.ravel()[idx], y1.ravel()[idx], K[j + 1])
                    r = Xa @ T_rel[:3, :3].T + T_rel[:3, 3] - Ya
                    static = np.einsum("ni,ni->n", r, r) < (p.ransac_threshold_rel * Xa[:, 2]) ** 2
                    pick = np.flatnonzero(static)
                    if pick.size > p.icp_samples:
                        pick = np.sort(rng.choice(pick, p.icp_samples, replace=False))
                    if pick.size >= p.min_matches:
                        T_rel = self._refine(T_rel, Xa[pick], Ya[pick], cams[j + 1], usable[j + 1], K[j + 1])
            if T_rel is None:
                T_rel = prev_T  # constant-velocity fall-back (identity at the first step)
            prev_T = T_rel
            st.T_chunk_cam[j + 1] = st.T_chunk_cam[j] @ np.linalg.inv(T_rel)

    @staticmethod
    def _flow_targets(depth1: np.ndarray, x: np.ndarray, y: np.ndarray, K1: np.ndarray) -> np.ndarray:
        """Camera points of frame j+1 at the flow end points (bilinear depth: callers exclude depth edges)."""
        H, W = depth1.shape
        xc = np.clip(x.astype(np.float64), 0, W - 1)
        yc = np.clip(y.astype(np.float64), 0, H - 1)
        x0 = np.minimum(xc.astype(np.intp), W - 2) if W > 1 else np.zeros(xc.shape, np.intp)
        y0 = np.minimum(yc.astype(np.intp), H - 2) if H > 1 else np.zeros(yc.shape, np.intp)
        ax, ay = xc - x0, yc - y0
        x1, y1 = np.minimum(x0 + 1, W - 1), np.minimum(y0 + 1, H - 1)
        z = ((1 - ay) * ((1 - ax) * depth1[y0, x0] + ax * depth1[y0, x1])
             + ay * ((1 - ax) * depth1[y1, x0] + ax * depth1[y1, x1]))
        return _lift(z, x.astype(np.float64), y.astype(np.float64), np.linalg.inv(K1))

    def _refine(self, T: np.ndarray, X: np.ndarray, Y: np.ndarray, cam1: np.ndarray, usable1: np.ndarray,
                K1: np.ndarray) -> np.ndarray:
        """Gauss-Newton on point-to-plane ICP (projective association into frame j+1) + flow matches X -> Y.

        Residuals are normalised by ``icp_sigma_rel`` x depth (geometry) and by the flow's ``flow_sigma_px``
        at that depth (flow), with a Huber kernel at ``huber_k`` sigmas. The flow term holds directions the
        geometry leaves free (e.g. translation along a corridor); the geometric term is immune to flow bias.
        """
        p = self.p
        H, W = usable1.shape
        f = 0.5 * (K1[0, 0] + K1[1, 1])
        sig_f = X[:, 2] * p.flow_sigma_px / f
        T = T.copy()
        for _ in range(p.icp_iterations):
            R, t = T[:3, :3], T[:3, 3]
            Xp = X @ R.T + t
            # --- geometric term
            zp = np.maximum(Xp[:, 2], 1e-6)
            u = (K1[0, 0] * Xp[:, 0] + K1[0, 1] * Xp[:, 1]) / zp + K1[0, 2]
            v = K1[1, 1] * Xp[:, 1] / zp + K1[1, 2]
            ui, vi = np.rint(u).astype(np.intp), np.rint(v).astype(np.intp)
            ok = (Xp[:, 2] > 1e-6) & (ui >= 1) & (ui < W - 1) & (vi >= 1) & (vi < H - 1)
            ui, vi = np.where(ok, ui, 1), np.where(ok, vi, 1)
            ok &= usable1[vi, ui] & usable1[vi, ui - 1] & usable1[vi, ui + 1] & usable1[vi - 1, ui] & usable1[vi + 1, ui]
            Q = cam1[vi, ui].astype(np.float64)
            n = np.cross(cam1[vi, ui + 1] - cam1[vi, ui - 1], cam1[vi + 1, ui] - cam1[vi - 1, ui]).astype(np.float64)
            nn = np.linalg.norm(n, axis=1)
            ok &= nn > 0
            n /= np.maximum(nn, 1e-30)[:, None]
            rg = np.einsum("ni,ni->n", n, Xp - Q)
            sig_g = p.icp_sigma_rel * zp
            ok &= np.abs(rg) < p.icp_assoc_rel * zp
            A = np.zeros((6, 6))
            b = np.zeros(6)
            if ok.sum() >= 6:
                Jg = np.hstack([n[ok], np.cross(Xp[ok], n[ok])])           # d r / d (v, w), X' += v + w x X'
                e = rg[ok] / sig_g[ok]
                w = np.minimum(1.0, p.huber_k / np.maximum(np.abs(e), 1e-12)) / sig_g[ok] ** 2
                A += Jg.T @ (Jg * w[:, None])
                b += Jg.T @ (w * rg[ok])
            # --- flow term (3 residuals per match)
            rf = Xp - Y
            ef = np.linalg.norm(rf, axis=1) / sig_f
            wf = np.minimum(1.0, p.huber_k / np.maximum(ef, 1e-12)) / sig_f ** 2
            # J of (X' - Y) wrt (v, w): [I, -[X']x]
            sw = wf.sum()
            A[:3, :3] += sw * np.eye(3)
            Xw = Xp * wf[:, None]
            C = _skew_sum(Xw)                                  # sum w [X']x
            A[:3, 3:] -= C
            A[3:, :3] += C
            A[3:, 3:] += (Xw * Xp).sum() * np.eye(3) - Xp.T @ Xw  # sum w ([X']x)^T [X']x
            b[:3] += (wf[:, None] * rf).sum(axis=0)
            b[3:] += np.cross(Xp, rf * wf[:, None]).sum(axis=0)
            try:
                xi = -np.linalg.solve(A, b)
            except np.linalg.LinAlgError:
                break
            dT = np.eye(4)
            dT[:3, :3] = cv2.Rodrigues(xi[3:].reshape(3, 1))[0]
            dT[:3, 3] = xi[:3]
            T = dT @ T
            if np.linalg.norm(xi[3:]) < 1e-7 and np.linalg.norm(xi[:3]) < 1e-7 * max(float(np.median(X[:, 2])), 1.0):
                break
        return T

    def _ransac(self, X: np.ndarray, Y: np.ndarray, z: np.ndarray, rng: np.random.Generator,
                prior: np.ndarray) -> tuple[np.ndarray | None, np.ndarray]:
        """T (4x4) mapping camera j points X onto camera j+1 points Y (None if too few inliers), inlier mask."""
        p = self.p
        n = X.shape[0]
        M = p.ransac_iterations
        tri = rng.integers(0, n, (M, 3))
        R, t = _batched_kabsch(X[tri], Y[tri])
        # candidates: the hypotheses plus the previous step's motion (constant velocity)
        R = np.concatenate([R, prior[None, :3, :3]])
        t = np.concatenate([t, prior[None, :3, 3]])
        thr = p.ransac_threshold_rel * z                                   # (n,)
        res = np.einsum("mij,nj->mni", R, X) + t[:, None, :] - Y[None]     # (M+1, n, 3)
        r2 = np.einsum("mni,mni->mn", res, res)
        # MSAC score: truncated squared relative residual
        score = np.minimum(r2 / (thr * thr)[None], 1.0).sum(axis=1)
        best = int(np.argmin(score))
        Rb, tb = R[best], t[best]
        inl = np.einsum("ij,nj->ni", Rb, X) + tb - Y
        inl = np.einsum("ni,ni->n", inl, inl) < thr * thr
        if inl.sum() < max(p.min_matches, 3):
            return None, inl
        w = 1.0 / (z * z)
        T = np.eye(4)
        T[:3, :3], T[:3, 3] = Rb, tb
        for _ in range(max(p.refine_iterations, 1)):
            try:
                sim = umeyama_sim3(X[inl], Y[inl], w[inl], with_scale=False)
            except ValueError:
                break
            T[:3, :3], T[:3, 3] = sim.R, sim.t
            r = X @ sim.R.T + sim.t - Y
            new = np.einsum("ni,ni->n", r, r) < thr * thr
            if new.sum() < max(p.min_matches, 3) or np.array_equal(new, inl):
                break
            inl = new
        return T, inl

    def _predict(self, chunk: ChunkInput, pairs: list[tuple[int, int]]) -> tuple[ChunkPrediction, RgbdFlowState]:
        p = self.p
        st = self._prepare(chunk)
        self._ego_motion(st, chunk)
        S, H, W = st.depth.shape
        pos = {int(f): j for j, f in enumerate(chunk.frames)}
        local = []
        for i, t in pairs:
            if i not in pos or t not in pos:
                raise ValueError(f"rgbd-flow: pair ({i}, {t}) is outside chunk {chunk.chunk} "
                                 f"(frames {int(chunk.frames[0])}..{int(chunk.frames[-1])})")
            local.append((pos[i], pos[t]))
        targets: dict[int, set[int]] = {}
        for i, t in local:
            targets.setdefault(i, set()).add(t)
        T = st.T_chunk_cam
        K = np.asarray(chunk.K, np.float64)

        # own-time points of every frame (needed for the fall-back and the residuals)
        own = [_to_chunk(T[j], st.depth[j][..., None] * st.rays[j]) for j in range(S)]
        gx, gy = np.meshgrid(np.arange(W, dtype=np.float32), np.arange(H, dtype=np.float32))
        usable = st.depth_ok & ~st.edge
        st.dynamic = np.zeros((S, H, W), bool)
        st.residual = np.zeros((S, H, W), np.float32)

        def sample_target(tr: _Track, jt: int):
            """Chunk-frame point at the track's end, its validity, and whether it sits on a depth edge."""
            xi = np.rint(tr.x).astype(np.intp)
            yi = np.rint(tr.y).astype(np.intp)
            inside = (xi >= 0) & (xi < W) & (yi >= 0) & (yi < H)
            xi, yi = np.clip(xi, 0, W - 1), np.clip(yi, 0, H - 1)
            ok = tr.ok & inside & st.depth_ok[jt][yi, xi]
            z = st.depth[jt][yi, xi]
            X = _to_chunk(T[jt], _lift(z, tr.x, tr.y, np.linalg.inv(K[jt]).astype(np.float32)))
            return X, ok, st.edge[jt][yi, xi]

        results: dict[tuple[int, int], tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray]] = {}
        for i in range(S):
            tgts = {t for t in targets.get(i, ()) if t != i}
            b = p.dynamic_baseline
            jd = i + b if i + b < S else max(i - b, 0)
            if S > 1 and jd == i:
                jd = i + 1 if i + 1 < S else i - 1
            want = tgts | ({jd} if jd != i else set())
            if not want:
                continue
            for direction in (1, -1):
                dest = sorted((t for t in want if (t - i) * direction > 0), key=lambda t: abs(t - i))
                if not dest:
                    continue
                tr = _Track(gx, gy, i)
                j = i
                for t in dest:
                    while j != t:
                        fmap = st.fwd[j] if direction > 0 else st.bwd[j - 1]
                        j += direction
                        tr.step(fmap, p.fb_threshold_px, j)
                    X, ok, edge_t = sample_target(tr, t)
                    resid = np.linalg.norm(X - own[i], axis=-1) / np.maximum(st.depth[i], 1e-6)
                    resid = np.where(ok & st.depth_ok[i], resid, 0.0).astype(np.float32)
                    if t == jd:
                        st.residual[i] = resid
                        st.dynamic[i] = (resid > p.dynamic_threshold_rel) & usable[i] & ~edge_t
                    if t in tgts:
                        results[(i, t)] = (X, ok, edge_t, tr.err.copy(), resid)

        points, confidence = {}, {}
        cap = 4.0
        for (i, t), (gi, gt_) in zip(pairs, local):
            dyn = st.dynamic[gi]
            if gi == gt_:
                x = np.full((H, W), p.conf_base, np.float32)
                x -= p.conf_residual_scale * np.minimum(st.residual[gi] / p.dynamic_threshold_rel, cap)
                x -= p.conf_dynamic_penalty * dyn + p.conf_edge_penalty * st.edge[gi]
                x = np.where(st.depth_ok[gi], x, p.conf_invalid)
                P = own[gi]
            else:
                X, ok, edge_t, err, resid = results[(gi, gt_)]
                x = (p.conf_base - p.conf_fb_scale * err - p.conf_track_scale * abs(gt_ - gi)
                     - p.conf_residual_scale * np.minimum(resid / p.dynamic_threshold_rel, cap)
                     - p.conf_dynamic_penalty * dyn - p.conf_edge_penalty * (edge_t | st.edge[gi]))
                # tracked but no measured depth at the source: as uncertain as a lost track
                x = np.where(st.depth_ok[gi], x, np.minimum(x, p.conf_lost))
                lost = np.where(st.depth_ok[gi], p.conf_lost - p.conf_dynamic_penalty * dyn, p.conf_invalid)
                x = np.where(ok, x, np.minimum(lost, x))
                P = np.where(ok[..., None], X, own[gi])
            points[(i, t)] = np.ascontiguousarray(P, np.float32)
            confidence[(i, t)] = (1.0 + np.exp(np.clip(x, -20.0, 20.0))).astype(np.float32)
        pred = ChunkPrediction(T_chunk_cam=T.copy(), K=K.copy(), points=points, confidence=confidence)
        return pred, st
