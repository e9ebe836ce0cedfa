"""``oracle``: a simulated frozen local predictor built from the log's ground truth (/gt/ channels).

It produces the exact V-DPM output contract with errors structured the way real feed-forward predictors err,
so that registration and association benchmarks measure something. The error model, per chunk k with frames
s_k..e_k (u_tau = (tau - s_k) / (S - 1) in [0, 1] is the position inside the chunk):

1. Frame and scale. Points are expressed in the chunk's first camera and multiplied by a random chunk scale
   sigma_k (log-uniform in ``scale_range``): chunks only agree up to Sim(3).
2. Geometry drift E_tau, a rigid random walk that starts at the identity at s_k and grows with tau
   (``pose_rot_deg``, ``pose_trans_rel`` per frame step). It moves source frame tau's whole point map and its
   predicted camera together. On top, the predicted camera alone gets an independent per-frame error
   (``camera_rot_deg``, ``camera_trans_rel``, also growing towards the chunk ends; none on the chunk's first
   camera, which defines the chunk frame):
   a camera head is a separate estimate that is not exactly consistent with the dense point maps (VGGT-style
   models predict both; their point maps are the denser, better-constrained output).
   The camera head is also misled by moving objects (``camera_dynamic_gain``): it regresses one global motion
   from every pixel, so it absorbs a fraction of the motion a static-world fit would attribute to the camera.
   For frame tau that fit is the rigid A_tau (Kabsch, every pixel equally) taking the frame's surface points at
   time tau onto the same physical points at the chunk's first time s_k: the identity for a static frame,
   growing with the moving share and their motion since s_k. The predicted camera is A_tau^gain applied to it
   (rotation vector and translation scaled by the gain). 0 is a head that separates motion perfectly, 1 one
   that assumes a static world (the DUSt3R failure MonST3R documents); the paper's premise is that dynamic
   content corrupts predicted poses (its TUM-dynamics discussion). The point maps of static pixels, placed by
   their own depth and texture, do not get this error.
3. Depth error along each camera ray, relative to depth: a spatially smooth random field (``field_std``,
   correlation length ~ image width / ``field_cells``), correlated in space and time. A share
   ``field_image_share`` of its variance is determined by the frame itself (keyed by log and frame, varying
   smoothly along the video), so the same frame seen in two chunks errs alike, as a feed-forward network's
   depth error is largely a function of the image; the rest is chunk-specific and evolves with AR(1)
   coefficient ``field_rho`` from frame to frame. Plus i.i.d. noise (``iid_std``), plus a chunk scale drift
   epsilon_k * u_tau (``scale_drift``), all multiplied by an end-of-chunk factor 1 + ``edge_boost`` *
   (2 |u_tau - 1/2|)^2, and extra noise near occlusion boundaries (``boundary_std``).
4. Moving objects: each dynamic object o gets a chunk-dependent rigid error, a rotation about its centroid
   (``dynamic_rot_deg``) and an offset of relative size ``dynamic_offset_rel`` of its depth, mostly along the
   viewing ray (a wrong depth), which drifts over the chunk's target time (``dynamic_drift``). The same moving
   point seen from two chunks thus lands in inconsistent places, and that error is coherent over the object so
   it does not average out. Dynamic pixels also get extra depth noise (``dynamic_std``).
5. Confidence C = 1 + exp(x): x decreases with the expected relative error of the pixel (the noise terms the
   simulator knows, growing with depth beyond ``far_depth_rel`` x the median depth, e.g. sky) plus jitter
   (``conf_jitter``), so it is informative but imperfect. For a random
   ``overconfident_fraction`` of the dynamic objects per chunk the rigid object error is *not* reflected in
   the confidence: predictors are overconfident on moving foreground, so confidence weighting alone cannot
   remove that error, while a rigidity test across overlap times can.
6. Intrinsics: focal length error ``focal_error`` (relative, per chunk).

Static points seen from frame tau are the same physical point at every target time, so P_tau(t) = P_tau(tau)
up to a small temporal jitter (``temporal_jitter``); dynamic points follow the ground-truth motion.
All randomness derives from (``seed``, chunk index, the log): re-running a chunk reproduces it exactly, and
different logs get different error realisations.
"""

from __future__ import annotations

import hashlib

import cv2
import numpy as np
from pydantic import Field

from pipeline.params import StageParams
from stages.geometry.sim3 import umeyama_sim3
from stages.predictors.base import ChunkInput, ChunkPrediction


class OracleParams(StageParams):
    seed: int = 0
    """Base seed of the simulated errors (combined with the chunk index)."""
    scale_range: tuple[float, float] = (0.5, 2.0)
    """Range of the random per-chunk scale (log-uniform): chunks agree only up to Sim(3)."""
    pose_rot_deg: float = Field(0.1, ge=0)
    """Rotation drift of a frame's point map and camera, added per frame step in a chunk (random walk), deg."""
    pose_trans_rel: float = Field(0.0015, ge=0)
    """Translation drift of a frame's point map and camera per frame step, relative to the median depth."""
    camera_rot_deg: float = Field(0.3, ge=0)
    """Independent per-frame rotation error of the predicted camera (not of its point map), degrees."""
    camera_trans_rel: float = Field(0.004, ge=0)
    """Independent per-frame translation error of the predicted camera, relative to the median depth."""
    camera_dynamic_gain: float = Field(0.25, ge=0, le=1)
    """Fraction of the static-world fit's apparent ego-motion (moving objects' motion since the chunk's first
    frame, see the module docstring) that the predicted camera absorbs: 0 separates motion perfectly, 1 assumes
    a static world. 0.25 was fixed a priori (a model trained on dynamic data separates most motion, not all)."""
    iid_std: float = Field(0.005, ge=0)
    """Independent per-pixel depth noise, relative to depth."""
    field_std: float = Field(0.01, ge=0)
    """Spatially smooth depth error field, relative to depth."""
    field_cells: int = Field(5, ge=1)
    """Correlation length of the smooth field: about image width / field_cells."""
    field_rho: float = Field(0.85, ge=0, le=1)
    """Frame-to-frame AR(1) coefficient of the chunk-specific part of the smooth field (temporal correlation)."""
    field_image_share: float = Field(0.7, ge=0, le=1)
    """Share of the smooth field's variance fixed by the frame itself (the same in every chunk seeing it)."""
    scale_drift: float = Field(0.01, ge=0)
    """Std of the per-chunk depth scale drift reached at the chunk's last frame."""
    edge_boost: float = Field(0.5, ge=0)
    """Extra error factor at the chunk's first and last frames (quadratic in distance from the middle)."""
    boundary_std: float = Field(0.03, ge=0)
    """Extra depth noise within boundary_px of occlusion boundaries, relative to depth."""
    boundary_px: int = Field(1, ge=0)
    """Width of the occlusion-boundary band, pixels."""
    dynamic_std: float = Field(0.01, ge=0)
    """Extra depth noise on moving objects, relative to depth."""
    dynamic_offset_rel: float = Field(0.08, ge=0)
    """Per-chunk rigid placement error of each moving object, relative to its depth (mostly along the ray)."""
    dynamic_rot_deg: float = Field(3.0, ge=0)
    """Per-chunk rotation error of each moving object about its centroid, degrees."""
    dynamic_drift: float = Field(0.5, ge=0)
    """How much the object error grows over the chunk's target time (fraction of the initial error)."""
    overconfident_fraction: float = Field(0.7, ge=0, le=1)
    """Share of moving objects whose placement error the confidence does not reveal."""
    temporal_jitter: float = Field(0.002, ge=0)
    """Relative noise of static points between target times of the same source frame."""
    conf_gain: float = Field(1.5, gt=0)
    """How strongly the log-confidence follows the expected error (higher = more informative)."""
    conf_jitter: float = Field(0.5, ge=0)
    """Noise on the log-confidence (lower = more informative)."""
    focal_error: float = Field(0.01, ge=0)
    """Relative focal-length error of the predicted intrinsics."""
    far_depth_rel: float = Field(4.0, gt=0)
    """Beyond this multiple of the median depth (e.g. sky) the confidence drops with depth."""


def _small_rotation(rng: np.random.Generator, std_rad: float) -> np.ndarray:
    return cv2.Rodrigues(rng.normal(0.0, std_rad, 3).reshape(3, 1))[0]


def _smooth_field(rng: np.random.Generator, h: int, w: int, cells: int) -> np.ndarray:
    """Unit-std random field with correlation length ~ w / cells (bicubic upsampling of a coarse grid)."""
    gw = max(2, cells + 1)
    gh = max(2, int(round(gw * h / max(w, 1))) + 1)
    coarse = rng.normal(0.0, 1.0, (gh, gw)).astype(np.float32)
    f = cv2.resize(coarse, (w, h), interpolation=cv2.INTER_CUBIC)
    return f / max(float(f.std()), 1e-6)


IMAGE_FIELD_PERIOD = 8
"""Frames between independent image-determined fields; in between they blend smoothly (temporal correlation)."""


def _image_field(log_id: str, seed: int, frame: int, h: int, w: int, cells: int) -> np.ndarray:
    """Unit-std smooth field that depends only on (log, frame), not on the chunk: variance-preserving blend of
    the fields of the surrounding anchor frames."""
    key = int.from_bytes(hashlib.sha256(log_id.encode()).digest()[:8], "little")
    a, frac = divmod(frame, IMAGE_FIELD_PERIOD)
    f0 = _smooth_field(np.random.default_rng([seed, key, a]), h, w, cells)
    f1 = _smooth_field(np.random.default_rng([seed, key, a + 1]), h, w, cells)
    phase = 0.5 * np.pi * frac / IMAGE_FIELD_PERIOD
    return np.cos(phase) * f0 + np.sin(phase) * f1


def _boundary_mask(depth: np.ndarray, px: int) -> np.ndarray:
    """Pixels near a depth discontinuity (> 5 % relative jump to a neighbour)."""
    logd = np.log(np.maximum(depth, 1e-6))
    jump = np.zeros(depth.shape, bool)
    jump[:, 1:] |= np.abs(np.diff(logd, axis=1)) > 0.05
    jump[:, :-1] |= np.abs(np.diff(logd, axis=1)) > 0.05
    jump[1:, :] |= np.abs(np.diff(logd, axis=0)) > 0.05
    jump[:-1, :] |= np.abs(np.diff(logd, axis=0)) > 0.05
    if px > 0:
        jump = cv2.dilate(jump.astype(np.uint8), np.ones((2 * px + 1, 2 * px + 1), np.uint8)) > 0
    return jump


def _absorbed_motion(g, g_first, T_chunk_world: np.ndarray, gain: float, stride: int = 4) -> np.ndarray:
    """(4, 4) chunk-frame rigid motion a camera head absorbs from frame ``g``'s moving objects (module doc, 2.).

    The static-world fit A maps the frame's surface points at its own time onto where the same points were at
    the chunk's first frame ``g_first`` (every ``stride``-th pixel, equal weights); returns A^gain.
    """
    from stages.geometry.rest_pose import points_at_time

    if gain == 0.0:
        return np.eye(4)
    rest, ids = g.rest_xyz[::stride, ::stride], g.object_id[::stride, ::stride]
    now = points_at_time(rest, ids, g.world_from_rest).reshape(-1, 3)
    then = points_at_time(rest, ids, g_first.world_from_rest).reshape(-1, 3)
    ok = np.isfinite(now).all(axis=1) & np.isfinite(then).all(axis=1)
    if ok.sum() < 3:
        return np.eye(4)
    R, t = T_chunk_world[:3, :3], T_chunk_world[:3, 3]
    A = umeyama_sim3(now[ok] @ R.T + t, then[ok] @ R.T + t, with_scale=False)
    rotvec = cv2.Rodrigues(np.asarray(A.R, np.float64))[0]
    out = np.eye(4)
    out[:3, :3] = cv2.Rodrigues(gain * rotvec)[0]
    out[:3, 3] = gain * np.asarray(A.t, np.float64)
    return out


class OraclePredictor:
    """Ground truth + structured errors; see the module docstring for the model."""

    name = "oracle"

    def __init__(self, params: OracleParams):
        self.p = params

    def predict(self, chunk: ChunkInput, pairs: list[tuple[int, int]]) -> ChunkPrediction:
        from stages.geometry.rest_pose import points_at_time
        from stages.io.ground_truth import read_gt_frames

        p = self.p
        gt = read_gt_frames(chunk.source_path, int(chunk.log_time_ns[0]), int(chunk.log_time_ns[-1]))
        wanted = {int(t) for t in chunk.log_time_ns}  # the input may skip frames (two-view evaluation)
        gt = [g for g in gt if g.log_time_ns in wanted]
        if len(gt) != len(chunk.frames):
            from pipeline.errors import InputError

            raise InputError(f"{chunk.source_path}: ground truth has {len(gt)} frames in chunk {chunk.chunk}'s "
                             f"time range, images have {len(chunk.frames)}; the oracle needs /gt/ for every frame")
        # Errors differ between logs (keyed by the chunk's first ground-truth pose), are reproducible per chunk.
        log_key = int.from_bytes(hashlib.sha256(gt[0].T_world_cam.tobytes()).digest()[:8], "little")
        rng = np.random.default_rng([p.seed, chunk.chunk, log_key])
        S = len(gt)
        H, W = gt[0].depth_m.shape
        pos = {int(f): j for j, f in enumerate(chunk.frames)}
        u = np.arange(S) / max(S - 1, 1)
        edge = 1.0 + p.edge_boost * (2.0 * np.abs(u - 0.5)) ** 2

        T_chunk_world = np.linalg.inv(gt[0].T_world_cam)
        T_chunk_cam = np.einsum("ij,sjk->sik", T_chunk_world, np.stack([g.T_world_cam for g in gt]))
        median_depth = float(np.median(gt[0].depth_m))
        lo, hi = np.log(p.scale_range[0]), np.log(p.scale_range[1])
        sigma = float(np.exp(rng.uniform(lo, hi)))

        # 2. pose error: rigid random walk from the identity at the chunk's first frame.
        E = np.tile(np.eye(4), (S, 1, 1))
        for j in range(1, S):
            step = np.eye(4)
            step[:3, :3] = _small_rotation(rng, np.deg2rad(p.pose_rot_deg))
            step[:3, 3] = rng.normal(0.0, p.pose_trans_rel * median_depth, 3)
            E[j] = step @ E[j - 1]

        # 3. depth error fields per source frame (AR(1) in time).
        fields = np.empty((S, H, W), np.float32)
        fields[0] = _smooth_field(rng, H, W, p.field_cells)
        for j in range(1, S):
            fresh = _smooth_field(rng, H, W, p.field_cells)
            fields[j] = p.field_rho * fields[j - 1] + np.sqrt(1 - p.field_rho ** 2) * fresh
        image_share = np.sqrt(p.field_image_share)
        for j, f in enumerate(chunk.frames):
            fields[j] = (image_share * _image_field(chunk.log_id, p.seed, int(f), H, W, p.field_cells)
                         + np.sqrt(1.0 - p.field_image_share) * fields[j])
        drift = rng.normal(0.0, p.scale_drift)

        # 4. per-object rigid errors for this chunk.
        dyn_ids = sorted(set().union(*(g.dynamic_ids for g in gt)))
        obj_err = {}
        for o in dyn_ids:
            ray_dir = np.array([0.0, 0.0, 1.0]) + rng.normal(0.0, 0.35, 3)
            obj_err[o] = dict(R=_small_rotation(rng, np.deg2rad(p.dynamic_rot_deg)),
                              offset=ray_dir * rng.normal(0.0, p.dynamic_offset_rel),
                              overconfident=bool(rng.random() < p.overconfident_fraction))

        per_source = {}
        for i in sorted({i for i, _ in pairs}):
            j = pos[i]
            g = gt[j]
            dyn = np.isin(g.object_id, dyn_ids) if dyn_ids else np.zeros((H, W), bool)
            boundary = _boundary_mask(g.depth_m, p.boundary_px)
            noise = (p.field_std * fields[j] + rng.normal(0.0, p.iid_std, (H, W))
                     + boundary * rng.normal(0.0, p.boundary_std, (H, W))
                     + dyn * rng.normal(0.0, p.dynamic_std, (H, W))) * edge[j] + drift * u[j]
            expected = np.sqrt(p.iid_std ** 2 + p.field_std ** 2 + boundary * p.boundary_std ** 2
                               + dyn * p.dynamic_std ** 2) * edge[j]
            for o in dyn_ids:
                on_o = g.object_id == o
                if obj_err[o]["overconfident"]:  # confidence as if the pixel were static
                    expected = np.where(on_o, np.sqrt(p.iid_std ** 2 + p.field_std ** 2 + boundary * p.boundary_std ** 2)
                                        * edge[j], expected)
                else:
                    expected = np.where(on_o, np.hypot(expected, p.dynamic_offset_rel), expected)
            expected = expected * np.maximum(1.0, g.depth_m / (p.far_depth_rel * median_depth))
            per_source[i] = (noise.astype(np.float32), expected.astype(np.float32), dyn, g)

        points, confidence = {}, {}
        ref = max(p.iid_std, 1e-4)
        for i, t in pairs:
            noise, expected, dyn, g = per_source[i]
            j, jt = pos[i], pos[t]
            X_world = points_at_time(g.rest_xyz, g.object_id, gt[jt].world_from_rest)
            X = X_world.reshape(-1, 3) @ T_chunk_world[:3, :3].T + T_chunk_world[:3, 3]
            X = X.reshape(H, W, 3)
            for o in dyn_ids:
                m = g.object_id == o
                if not m.any():
                    continue
                err = obj_err[o]
                c = X[m].mean(axis=0)
                d = float(np.linalg.norm(c))
                X[m] = (X[m] - c) @ err["R"].T + c + err["offset"] * d * (1.0 + p.dynamic_drift * u[jt])
            cam_center = T_chunk_cam[j, :3, 3]
            rel = noise if i == t else noise + rng.normal(0.0, p.temporal_jitter, noise.shape).astype(np.float32)
            X = cam_center + (X - cam_center) * (1.0 + rel)[..., None]
            X = X @ E[j, :3, :3].T + E[j, :3, 3]
            points[(i, t)] = (sigma * X).astype(np.float32)
            x = -p.conf_gain * np.log(np.maximum(expected, 1e-6) / ref) + rng.normal(0.0, p.conf_jitter, expected.shape)
            confidence[(i, t)] = (1.0 + np.exp(np.clip(x, -20, 20))).astype(np.float32)

        E_cam = E.copy()
        for j in range(1, S):
            jitter = np.eye(4)
            jitter[:3, :3] = _small_rotation(rng, np.deg2rad(p.camera_rot_deg) * edge[j])
            jitter[:3, 3] = rng.normal(0.0, p.camera_trans_rel * median_depth * edge[j], 3)
            absorbed = _absorbed_motion(gt[j], gt[0], T_chunk_world, p.camera_dynamic_gain) if dyn_ids else np.eye(4)
            E_cam[j] = jitter @ E[j] @ absorbed
        T_pred = np.einsum("sij,sjk->sik", E_cam, T_chunk_cam)
        T_pred[:, :3, 3] *= sigma
        K = np.stack([g.K for g in gt]).astype(np.float64)
        f_err = 1.0 + rng.normal(0.0, p.focal_error)
        K[:, 0, 0] *= f_err
        K[:, 1, 1] *= f_err
        return ChunkPrediction(T_chunk_cam=T_pred, K=K, points=points, confidence=confidence)
