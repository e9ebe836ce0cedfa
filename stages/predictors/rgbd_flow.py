"""``rgbd-flow``: a CPU, weights-free local predictor for RGB-D logs (dense optical flow + metric depth).

No learned model: the chunk's geometry comes from the sensor depth, its motion from OpenCV DIS optical flow.
Per chunk of S frames (local index j = 0..S-1):

0. Working resolution. A log whose longer side exceeds ``work_max_side`` is processed at that size: images
   area-averaged, depth block-averaged (the block's nearest surface where it straddles a discontinuity, so no
   mixed depth), intrinsics scaled (fx, fy by the factor s, cx, cy to (c + 0.5) s - 0.5). Steps 1-5 run there
   (their pixel-valued params are working pixels); the point maps and confidences (step 6) are at the log's
   resolution: P_i(i) is the log's depth lifted with the log's K, a tracked P_i(t) the log's depth at the working
   track's end (read bilinearly at the log pixel's working position, scaled back to log pixels), dead where that
   depth is invalid or off the working track's surface (``track_jump_rel``); flags, residuals, fb errors and the
   static hold are those of the working pixel the log pixel lies in, depth validity and edges the log's
   (unmeasured log pixels are filled from the working depth).
1. Flow. DIS (``dis_preset``) between consecutive grey frames, forward F_j (j -> j+1) and backward B_j
   (j+1 -> j). A vector is kept when the opposite flow sampled at its end point brings it back within
   ``fb_threshold_px + fb_threshold_rel |F|`` (forward-backward consistency; fails at occlusions, out-of-view
   motion and gross flow errors).
2. Frame-to-frame ego-motion (the initialisation). Consistent matches whose depth is valid at both ends
   (inside [``min_depth_m``, ``max_depth_m``], away from depth discontinuities) are lifted to 3D in their
   cameras. On a seeded random subsample (``ransac_samples``) a 3-point RANSAC (``ransac_iterations``
   hypotheses plus the previous step's motion, MSAC score, inlier residual ``ransac_threshold_rel`` x depth)
   picks the rigid motion, re-solved by depth-weighted Kabsch (:func:`stages.geometry.sim3.umeyama_sim3`,
   ``with_scale=False``) on its inliers; chained, the steps initialise ``T_chunk_cam`` (first camera =
   identity). With ``window_gaps=()`` (no window solve) each pair is instead refined in place on its
   RANSAC-consistent pixels (``icp_samples``; the refinement of step 3b without the photometric term) and the
   chain is the result.
3. Window solve: the chunk is seen whole, so the motion is measured over several baselines and solved jointly.
   Per frame pair a moving object moves about as far as the camera does (~1 % of its depth for the odyssey
   crowd), inside the inlier threshold, so the per-pair RANSAC takes it in; a crowd moving with the camera
   shortens the estimated translation (~20-25 % on odyssey at 160 x 120).

   a. Static test. ``window_samples`` usable pixels of every frame are tracked (sparse, as in step 4) up to
      ``static_baseline`` frames (forward, or backward near the chunk end; the longest baseline that keeps
      ``static_min_tracked`` of them), where a moving object has drifted ~ baseline x its per-frame motion
      off the rigid motion. RANSAC as in step 2 (prior: the chained motion) on that baseline marks the samples
      within its inlier threshold static.
   b. Edges (a, a + g) for every g in ``window_gaps`` (consecutive ones first: chained, they initialise the
      longer ones) on the static samples of a tracked to a + g that the initial motion explains within the
      inlier threshold. ``icp_iterations`` Gauss-Newton steps refine the motion jointly on point-to-plane ICP
      against frame a + g's depth (projective association), on the track matches (flow term) and on a
      photometric term (``photo_sigma``, images blurred by ``photo_blur_px``), and give its 6 x 6
      information. The geometry is immune to flow bias but leaves directions free (translation along a
      corridor or a wall); the flow term holds them, but DIS shrinks sub-pixel flows by 10-20 %; the
      photometric term is not biased that way.
   c. Pose graph. ``window_iterations`` Gauss-Newton steps minimise sum e^T I e over the edges (e: the 6-dof
      residual of the edge's motion, I its information; first camera held), from the chained consecutive
      edges. A consecutive pair without an edge keeps its chained motion at unit (negligible) information.
      The result is ``T_chunk_cam`` at metric scale.
4. Tracks. For source frame i the flow is chained to every needed target t (forward for t > i, backward for
   t < i) by bilinear sampling of the flow fields at the tracked positions (``cv2.remap``). A track stays valid
   while every step passes the forward-backward test, stays inside the image and does not jump surfaces (the
   depth at its new position within ``track_jump_rel`` of its previous point's depth in the new camera).
   P_i(t) is the depth at t at the tracked pixel (nearest sample) lifted in camera t and moved to the chunk frame
   with T_chunk_cam[t]; P_i(i) is the depth of frame i lifted. A tracked point on a pixel not flagged dynamic is
   static, and keeps P_i(t) = P_i(i) (so static geometry does not pick up flow and depth noise along the track),
   when its residual after the ego-motion at t (as in step 5) is below ``static_snap_rel`` x depth, or when t is
   within the baseline the dynamic test measured the pixel over (``static_hold_tested``). Lost tracks
   (occluded, left the view, no depth at t) fall back to the static assumption P_i(t) = P_i(i) with low
   confidence, and so do tracked points that are not held on pixels the dynamic test could not measure (a depth
   edge, no usable depth: ``untested_fallback``). Invalid depth (0, NaN, below ``min_depth_m``) is filled with
   the nearest valid depth of the frame (its median when none is valid) at confidence near 1; depth beyond
   ``max_depth_m`` (e.g. sky in a rendered log) is clamped to it, same confidence.
5. Dynamic pixels. Each source frame's pixels are tracked ``dynamic_baseline`` frames ahead (behind at the end
   of the chunk; one frame where the longer track is lost). The residual is the relative 3D distance between
   the tracked point and the static prediction (the source's own point seen from the target camera), with its
   along-ray part measured point-to-plane so that sub-pixel drift on slanted surfaces is not motion; above
   ``dynamic_threshold_rel`` x depth a pixel is flagged dynamic.
6. Confidence C = 1 + exp(x) with x = ``conf_base`` minus penalties: per unit of accumulated
   forward-backward error (``conf_fb_scale``), per frame of track length (``conf_track_scale``), per
   ``dynamic_threshold_rel`` of residual (``conf_residual_scale``, capped), for dynamic flags
   (``conf_dynamic_penalty``) and depth discontinuities (``conf_edge_penalty``); lost tracks get
   ``conf_lost`` (minus the dynamic penalty) and filled / clamped depth ``conf_invalid``.

Deterministic: the RANSAC subsamples and hypotheses come from ``seed`` and the chunk index, and results do not
depend on the OpenCV thread count. :meth:`RgbdFlowPredictor.analyse` also returns the intermediate state
(:class:`RgbdFlowState`: flows, per-step inliers, the chained initialisation, the window solve's edges, dynamic
flags, residuals) for diagnostics and tests; ``benchmarks/rgbd_diagnose.py`` compares the motion with a log's
ground truth step by step.
Cost at 320 x 240 on 2 cores: ~2 x 5 ms of DIS per frame pair, ~5 ms of numpy per frame for the frame-to-frame
RANSAC and ~12 ms for the window solve, ~2 ms per point map. A 640 x 480 log at the default working size: the
same, plus ~6 ms per point map at the log's resolution and ~5 ms per frame for its depth and edges.

Code: the params and the state are in :mod:`stages.predictors.rgbd_flow_params`, the ego-motion (steps 2-3) in
:mod:`stages.predictors.rgbd_motion`; the geometry is in ``stages/geometry/`` (``flow_tracks``: flow maps and
tracks, ``se3``, ``pose_graph``, ``photometric``, ``depth_maps``, ``resample``: the working resolution). This
module runs the steps and makes the point maps (steps 4-6).
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable, Iterator

import cv2
import numpy as np

from pipeline.errors import InputError
from stages.geometry.depth_maps import depth_edges, fill_nearest, lift_planes, pixel_rays, surface_normals
from stages.geometry.flow_tracks import OUT_OF_VIEW, Track, chained_tracks, dis_flows, probe_depth
from stages.geometry.resample import Resample, downsample_depth, remap_at, working_intrinsics
from stages.geometry.se3 import transform_planes
from stages.predictors.base import ChunkInput, ChunkPrediction
from stages.predictors.rgbd_flow_params import RgbdFlowParams, RgbdFlowState
from stages.predictors.rgbd_motion import EgoMotion

__all__ = ["RgbdFlowParams", "RgbdFlowPredictor", "RgbdFlowState"]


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
        return self.analyse(chunk, pairs)[0]

    def analyse(self, chunk: ChunkInput, pairs: list[tuple[int, int]] | None = None
                ) -> tuple[ChunkPrediction, RgbdFlowState]:
        """Like :meth:`predict` (own-time pairs only when ``pairs`` is None), plus the intermediate state."""
        self._check(chunk)
        if pairs is None:
            pairs = [(int(f), int(f)) for f in chunk.frames]
        prev = cv2.getNumThreads()
        if self.num_threads is not None:
            cv2.setNumThreads(int(self.num_threads))
        try:
            return self._predict(chunk, pairs)
        finally:
            if self.num_threads is not None:
                cv2.setNumThreads(prev)

    # ------------------------------------------------------------------ steps

    def _check(self, chunk: ChunkInput) -> None:
        if chunk.depth_m is None:
            raise InputError(f"chunk {chunk.chunk} of {chunk.source_path} has no depth: rgbd-flow needs a depth "
                             "topic; pass --depth-topic or use a monocular predictor")
        if chunk.K is None:
            raise InputError(f"chunk {chunk.chunk} of {chunk.source_path} has no intrinsics: rgbd-flow needs a "
                             "calibration topic; pass --calibration-topic or use a monocular predictor")
        K = np.asarray(chunk.K)
        if K.shape != (chunk.rgb.shape[0], 3, 3) or not np.allclose(K[:, 2], [0.0, 0.0, 1.0]):
            raise InputError(f"chunk {chunk.chunk}: intrinsics must be (S, 3, 3) pinhole matrices with last row "
                             f"[0, 0, 1], got shape {K.shape}; check the calibration topic")
        if chunk.depth_m.shape != chunk.rgb.shape[:3]:
            raise InputError(f"chunk {chunk.chunk}: depth {chunk.depth_m.shape} does not match images "
                             f"{chunk.rgb.shape[:3]}; pass --depth-topic with depth aligned to the colour camera")

    def _working(self, chunk: ChunkInput) -> tuple[ChunkInput, tuple[float, float] | None]:
        """The chunk at the working resolution (``work_max_side``) and its per-axis scales (sx, sy) = working /
        log pixels, or the chunk itself and None when it is no larger. Images are area-averaged, depth
        block-averaged (:func:`stages.geometry.resample.downsample_depth`), and K maps the same rays to the
        working pixels (:func:`stages.geometry.resample.working_intrinsics`)."""
        m = self.p.work_max_side
        S, H, W = chunk.rgb.shape[:3]
        if m is None or max(H, W) <= m:
            return chunk, None
        w, h = max(round(W * m / max(H, W)), 1), max(round(H * m / max(H, W)), 1)
        sx, sy = w / W, h / H
        rgb = np.stack([cv2.resize(np.ascontiguousarray(im), (w, h), interpolation=cv2.INTER_AREA)
                        for im in chunk.rgb])
        depth = np.stack([downsample_depth(d, (w, h), self.p.min_depth_m, self.p.edge_threshold_rel)
                          for d in np.asarray(chunk.depth_m, np.float32)])
        K = working_intrinsics(chunk.K, (sx, sy))
        return dataclasses.replace(chunk, rgb=rgb, depth_m=depth, K=K), (sx, sy)

    def _depth_maps(self, depth_m: np.ndarray, fill: Callable[[int], np.ndarray] | None = None
                    ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """depth (S, H, W) float32 filled / clamped, depth_ok (S, H, W) and edge (S, H, W) of raw depth_m
        (S, H, W) metres. Unmeasured pixels take the nearest measured depth, or frame j's ``fill(j)`` (H, W)
        when given (the working resolution's filled depth: no second nearest-pixel search at the log's)."""
        p = self.p
        raw = np.nan_to_num(np.asarray(depth_m, np.float32), nan=0.0, posinf=0.0, neginf=0.0)
        measured = raw >= max(p.min_depth_m, 1e-6)
        depth_ok = measured & (raw <= p.max_depth_m)
        fallback = float(np.median(raw[depth_ok])) if depth_ok.any() and fill is None else 1.0
        depth = np.empty(raw.shape, np.float32)
        edge = np.empty(raw.shape, bool)
        for j in range(raw.shape[0]):
            clamped = np.minimum(raw[j], p.max_depth_m)
            depth[j] = (fill_nearest(clamped, measured[j], fallback) if fill is None
                        else np.where(measured[j], clamped, fill(j)))
            edge[j] = depth_edges(depth[j], p.edge_threshold_rel)
        return depth, depth_ok, edge

    def _prepare(self, chunk: ChunkInput) -> RgbdFlowState:
        """The state's per-frame maps of ``chunk`` (at the working resolution: ``_working``'s chunk)."""
        p = self.p
        S, H, W = chunk.rgb.shape[:3]
        K = np.asarray(chunk.K, np.float64)
        depth, depth_ok, edge = self._depth_maps(chunk.depth_m)
        gx, gy = np.meshgrid(np.arange(W, dtype=np.float32), np.arange(H, dtype=np.float32))
        cams = np.stack([lift_planes(depth[j], gx, gy, np.linalg.inv(K[j])) for j in range(S)])
        normals = np.stack([surface_normals(cams[j], depth_ok[j] & ~edge[j], p.normal_step_px) for j in range(S)])
        grey = np.stack([cv2.cvtColor(np.ascontiguousarray(im), cv2.COLOR_RGB2GRAY) for im in chunk.rgb])
        return RgbdFlowState(T_chunk_cam=np.tile(np.eye(4), (S, 1, 1)), grey=grey, depth=depth, depth_ok=depth_ok,
                             edge=edge, cams=cams, normals=normals, K=K, matches=np.zeros(max(S - 1, 0), int),
                             inliers=np.zeros(max(S - 1, 0), int))

    def _flows(self, grey: np.ndarray) -> Iterator[tuple[np.ndarray, np.ndarray]]:
        """The forward and backward flow maps [dx, dy, fb error] of every consecutive pair of grey (S, H, W), in
        order (:func:`stages.geometry.flow_tracks.dis_flows`; a hook: ``benchmarks/rgbd_diagnose.py`` plants
        ground-truth flow)."""
        p = self.p
        return dis_flows(grey, p.dis_preset, p.fb_threshold_px, p.fb_threshold_rel)

    # ------------------------------------------------------------------ tracks and point maps

    def _predict(self, chunk: ChunkInput, pairs: list[tuple[int, int]]) -> tuple[ChunkPrediction, RgbdFlowState]:
        p = self.p
        work, scale = self._working(chunk)
        st = self._prepare(work)
        flows = self._flows(st.grey)
        try:
            EgoMotion(p).estimate(st, chunk.chunk, flows)
        finally:
            flows.close()  # stops the flow thread at once if the ego-motion raised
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
            if i != t:
                targets.setdefault(i, set()).add(t)
        T = st.T_chunk_cam
        T_cam_chunk = np.linalg.inv(T)
        Kinv = np.linalg.inv(st.K)
        gx, gy = np.meshgrid(np.arange(W, dtype=np.float32), np.arange(H, dtype=np.float32))
        usable = st.depth_ok & ~st.edge
        st.dynamic = np.zeros((S, H, W), bool)
        st.residual = np.zeros((S, H, W), np.float32)
        st.testable = usable.copy()
        st.test_baseline = np.zeros((S, H, W), np.int16)

        # what a track's end samples, packed for one nearest-neighbour remap per evaluation:
        # [signed depth (0: invalid, < 0: on a depth edge), normal x, y, z]
        zprobe = probe_depth(st.depth, st.depth_ok)
        probe = []
        for j in range(S):
            zs = np.where(st.edge[j], -zprobe[j], zprobe[j])
            probe.append(cv2.merge([zs.astype(np.float32), st.normals[j][0], st.normals[j][1], st.normals[j][2]]))

        def track_end(tr: Track, jt: int):
            """At the track's end in frame jt: depth (H, W), ray planes (2, H, W) with z = 1, validity,
            depth-edge flag, normal planes (3, H, W)."""
            s = cv2.remap(probe[jt], tr.x, tr.y, cv2.INTER_NEAREST, borderMode=cv2.BORDER_CONSTANT, borderValue=0)
            zs = s[..., 0]
            ray = pixel_rays(Kinv[jt], tr.x, tr.y)
            return np.abs(zs), ray, tr.ok & (zs != 0), zs < 0, s[..., 1:].transpose(2, 0, 1)

        def lift(z: np.ndarray, ray: np.ndarray) -> np.ndarray:
            return np.stack([ray[0] * z, ray[1] * z, z])

        def residual(i: int, jt: int, z: np.ndarray, ray: np.ndarray, ok: np.ndarray, n: np.ndarray) -> np.ndarray:
            """Relative 3D distance between the tracked point z * ray and the static prediction Xs (source i's
            own point seen from camera jt). Its along-ray part is measured point-to-plane against the surface at
            the track's end, so tracks sliding along a slanted surface (sub-pixel drift) are not motion; the
            lateral part is Xs's distance from the tracked pixel's ray at Xs's depth (reprojection error)."""
            Xs = transform_planes(T_cam_chunk[jt] @ T[i], st.cams[i])
            d2 = Xs[2] - z
            along = np.where((n[0] * n[0] + n[1] * n[1] + n[2] * n[2]) > 0.5,
                             n[0] * (Xs[0] - ray[0] * z) + n[1] * (Xs[1] - ray[1] * z) + n[2] * d2, d2)
            l0 = Xs[0] - ray[0] * Xs[2]
            l1 = Xs[1] - ray[1] * Xs[2]
            r = np.sqrt(along * along + l0 * l0 + l1 * l1) / st.depth[i]
            # a tracked point whose static prediction is behind camera jt is not static
            return np.where(ok & st.depth_ok[i], np.where(Xs[2] > 1e-6, r, OUT_OF_VIEW), 0.0).astype(np.float32)

        # (i, t) -> (P_i(t) (3, H, W) chunk frame, ok, edge_t, err); with a scale (the log is larger) the track's
        # end (H, W, 2) working px and the depth there instead of P_i(t) (the log's pixels read them later)
        results: dict[tuple[int, int], tuple[np.ndarray, ...]] = {}
        held: dict[tuple[int, int], np.ndarray] = {}  # (i, t) -> (H, W) bool: P_i(t) = P_i(i) (static hold)
        own: dict[int, np.ndarray] = {}  # i -> (3, H, W) P_i(i) in the chunk frame
        b = p.dynamic_baseline

        def hold(i: int, t: int, r: np.ndarray) -> np.ndarray:
            # within the baseline the dynamic test measured the pixel over: a fixed limit on a residual near it
            # would hold such a pixel at some targets and not at others (the caller keeps only unflagged pixels)
            if not p.static_hold_tested:
                return r < p.static_snap_rel
            return (st.testable[i] & (abs(t - i) <= st.test_baseline[i])) | (r < p.static_snap_rel)

        for i in range(S):
            tgts = targets.get(i, set())
            # dynamic test: dynamic_baseline frames ahead (behind near the chunk end); the first step in that
            # direction fills in pixels whose longer track is lost
            dyn_at: list[int] = []
            if S > 1:
                jd = i + b if i + b < S else max(i - b, 0)
                if jd == i:
                    jd = i + 1 if i + 1 < S else i - 1
                step1 = i + (1 if jd > i else -1)
                dyn_at = [step1] + ([jd] if jd != step1 else [])
            snap_residual: dict[int, np.ndarray] = {}
            for t, tr in chained_tracks(st.fwd, st.bwd, i, tgts | set(dyn_at), lambda: Track(gx, gy, zprobe[i]),
                                        lambda j, k: T_cam_chunk[k] @ T[j], Kinv, zprobe, p.track_jump_rel):
                z, ray, ok, edge_t, n = track_end(tr, t)
                snap = t in tgts and p.static_snap_rel > 0
                r = residual(i, t, z, ray, ok, n) if t in dyn_at or snap else None
                if t in dyn_at:  # nearer target first; the longer baseline overrides where it is known
                    known = ok & st.depth_ok[i]
                    st.residual[i] = np.where(known, r, st.residual[i])
                    st.testable[i] &= ~(known & edge_t)
                    st.test_baseline[i] = np.where(known, abs(t - i), st.test_baseline[i])
                    st.dynamic[i] = np.where(known, (r > p.dynamic_threshold_rel) & usable[i] & ~edge_t,
                                             st.dynamic[i])
                if t in tgts:
                    results[(i, t)] = ((transform_planes(T[t], lift(z, ray)), ok, edge_t, tr.err.copy())
                                       if scale is None else (cv2.merge([tr.x, tr.y]), z, ok, edge_t, tr.err.copy()))
                if snap:
                    snap_residual[t] = r
            if snap_residual:  # once the dynamic test is final: a flagged pixel is never held still
                still = st.depth_ok[i] & ~st.dynamic[i]
                for t, r in snap_residual.items():
                    keep = results[(i, t)][-3] & still & hold(i, t, r)
                    held[(i, t)] = keep
                    if scale is None:
                        own[i] = own[i] if i in own else transform_planes(T[i], st.cams[i])
                        X, ok, edge_t, err = results[(i, t)]
                        results[(i, t)] = (np.where(keep[None], own[i], X), ok, edge_t, err)
        if scale is not None:
            points, confidence = self._log_maps(chunk, st, pairs, local, results, held, scale)
            return ChunkPrediction(T_chunk_cam=T.copy(), K=np.asarray(chunk.K, np.float64).copy(), points=points,
                                   confidence=confidence), st

        points, confidence = {}, {}
        f32 = np.float32
        bases: dict[int, np.ndarray] = {}
        for (i, t), (gi, gt_) in zip(pairs, local):
            if gi not in bases:
                if gi not in own:
                    own[gi] = transform_planes(T[gi], st.cams[gi])
                bases[gi] = self._conf_base(st.residual[gi], st.dynamic[gi])
            base = bases[gi]
            src_ok = st.depth_ok[gi]
            if gi == gt_:
                x = np.where(src_ok, base - np.where(st.edge[gi], f32(p.conf_edge_penalty), f32(0.0)),
                             f32(p.conf_invalid))
                P = own[gi]
            else:
                X, ok, edge_t, err = results[(gi, gt_)]
                x = base - f32(p.conf_fb_scale) * err - f32(p.conf_track_scale * abs(gt_ - gi))
                x -= np.where(edge_t | st.edge[gi], f32(p.conf_edge_penalty), f32(0.0))
                if p.untested_fallback:  # a moved point the dynamic test never measured: as a lost track
                    kept = held.get((gi, gt_))
                    ok = ok & (st.testable[gi] | (False if kept is None else kept))
                x = np.where(ok & src_ok, x, np.minimum(x, np.where(ok, f32(p.conf_lost),
                                                                    self._conf_lost(src_ok, st.dynamic[gi]))))
                P = np.where(ok[None], X, own[gi])
            points[(i, t)] = cv2.merge([P[0], P[1], P[2]])
            confidence[(i, t)] = f32(1.0) + np.exp(np.clip(x, f32(-20.0), f32(20.0)))
        pred = ChunkPrediction(T_chunk_cam=T.copy(), K=np.asarray(chunk.K, np.float64).copy(), points=points,
                               confidence=confidence)
        return pred, st

    def _conf_base(self, residual: np.ndarray, dynamic: np.ndarray) -> np.ndarray:
        """Per source pixel: x = conf_base - residual penalty - dynamic penalty (float32 throughout)."""
        p, f32 = self.p, np.float32
        r = np.minimum(residual * f32(1.0 / p.dynamic_threshold_rel), f32(4.0))
        return f32(p.conf_base) - f32(p.conf_residual_scale) * r - np.where(dynamic, f32(p.conf_dynamic_penalty),
                                                                              f32(0.0))

    def _conf_lost(self, src_ok: np.ndarray, dynamic: np.ndarray) -> np.ndarray:
        """Log-confidence of lost tracks: the static fall-back, at conf_lost (less on dynamic pixels, conf_invalid
        without source depth); tracked without source depth: no better than a lost track (the caller's min)."""
        p, f32 = self.p, np.float32
        return np.where(src_ok, f32(p.conf_lost) - np.where(dynamic, f32(p.conf_dynamic_penalty), f32(0.0)),
                        f32(p.conf_invalid))

    def _log_maps(self, chunk: ChunkInput, st: RgbdFlowState, pairs: list[tuple[int, int]],
                  local: list[tuple[int, int]], results: dict, held: dict, scale: tuple[float, float]
                  ) -> tuple[dict, dict]:
        """Point maps (H, W, 3) and confidences (H, W) at the log's resolution from the working one's tracks.

        P_i(i) is the log's depth lifted with the log's K. Each log pixel takes the results of the working pixel
        it lies in: track validity, static hold, flags, fb error and the confidence terms they give; depth
        validity and edges are the log's. Only where a track is valid and not held is its end needed: the
        working track's end is read bilinearly at the pixel's working position, scaled back to log pixels, and
        the log's depth there is lifted along that ray (the working K maps the same rays); the track dies where
        that depth is invalid or off the working track's surface (``track_jump_rel``: an end read across a
        motion boundary). A held point's depth-edge flag at t is its source's (its point is the source's).
        ``results`` (i, t) -> (end (h, w, 2), depth there, ok, edge_t, err), ``held`` (i, t)
        -> (h, w) bool, both at the working resolution with local indices (``local``: those of ``pairs``)."""
        p, f32 = self.p, np.float32
        T = st.T_chunk_cam
        Kf = np.asarray(chunk.K, np.float64)
        H, W = chunk.shape_hw
        up = Resample((H, W), scale)
        depth, depth_ok, edge = self._depth_maps(chunk.depth_m, lambda j: up.nearest(st.depth[j]))
        probe = np.where(depth_ok, np.where(edge, -depth, depth), f32(0.0))  # (S, H, W) as the working probe
        gy, gx = np.mgrid[:H, :W].astype(np.float32)

        def lifted(j: int, K: np.ndarray, x: np.ndarray, y: np.ndarray, z: np.ndarray) -> np.ndarray:
            """(H, W, 3) or (n, 3) chunk-frame points of depth z at pixels (x, y) (H, W) or (n,) of camera j with
            intrinsics K."""
            M = np.hstack([T[j][:3, :3] @ np.linalg.inv(K), T[j][:3, 3:]])
            X = cv2.merge([x * z, y * z, z]) if x.ndim == 2 else np.stack([x * z, y * z, z], -1)[:, None]
            return cv2.transform(X, M).reshape(*x.shape, 3)

        pen = f32(p.conf_edge_penalty)
        own: dict[int, np.ndarray] = {}
        base_w: dict[int, np.ndarray] = {}
        cap: dict[int, tuple[np.ndarray, np.ndarray]] = {}
        untested: dict[int, np.ndarray] = {}
        points, confidence = {}, {}
        for (i, t), (gi, gt_) in zip(pairs, local):
            if gi not in own:
                own[gi] = lifted(gi, Kf[gi], gx, gy, depth[gi])
                base_w[gi] = self._conf_base(st.residual[gi], st.dynamic[gi])
                # the most a pixel's x may be: tracked (no cap; conf_lost without source depth), lost
                cap[gi] = (np.where(depth_ok[gi], f32(np.inf), f32(p.conf_lost)),
                           self._conf_lost(depth_ok[gi], up.nearest(st.dynamic[gi])))
                if p.untested_fallback:
                    untested[gi] = ~up.nearest(st.testable[gi])
            if gi == gt_:
                x = np.where(depth_ok[gi], up.nearest(base_w[gi]) - edge[gi] * pen, f32(p.conf_invalid))
                P = own[gi].copy()
            else:
                end, z_w, ok_w, _, err_w = results.pop((gi, gt_))
                keep = held.pop((gi, gt_), None)
                x_w = base_w[gi] - f32(p.conf_fb_scale) * err_w - f32(p.conf_track_scale * abs(gt_ - gi))
                nn = up.nearest(cv2.merge([ok_w.astype(f32), z_w, x_w,
                                           np.zeros_like(z_w) if keep is None else keep.astype(f32)]))
                ok = nn[..., 0] > 0.5
                idx = np.flatnonzero(ok & (nn[..., 3] < 0.5))  # tracked, not held: read the end
                e = remap_at(end, up.ux.ravel()[idx], up.uy.ravel()[idx], cv2.INTER_LINEAR)
                f = up.to_full(e[None])[0]
                zs = remap_at(probe[gt_], f[:, 0], f[:, 1], cv2.INTER_NEAREST)
                z, zt = np.abs(zs), nn[..., 1].ravel()[idx]
                good = (z > 0) & (np.abs(z - zt) <= f32(p.track_jump_rel) * zt)
                if p.untested_fallback:  # a moved point the dynamic test never measured: as a lost track
                    good &= ~untested[gi].ravel()[idx]
                ok.ravel()[idx] = good
                # depth edge at the source, or at the end of a tracked, not held point (a held one is the source's)
                on_edge = edge[gi].copy()
                on_edge.ravel()[idx] |= zs < 0
                x = np.minimum(nn[..., 2] - on_edge * pen, np.where(ok, *cap[gi]))
                P = own[gi].copy()
                if good.any():
                    P.reshape(-1, 3)[idx[good]] = lifted(gt_, st.K[gt_], e[good, 0], e[good, 1], z[good])
            points[(i, t)] = P
            confidence[(i, t)] = f32(1.0) + cv2.exp(np.clip(x, f32(-20.0), f32(20.0)))
        return points, confidence
