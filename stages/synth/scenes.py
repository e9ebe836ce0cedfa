"""Deterministic synthetic scene families with full ground truth (no I/O).

A :class:`Scene` is a camera (intrinsics ``K``, per-frame pose ``T_world_cam``) plus objects, each a primitive of
:mod:`stages.synth.render` placed by a per-frame 3x4 affine ``world_from_rest``. Families (``build_scene(name,
...)``), all built from ``np.random.default_rng(seed)`` and valid for any frame count >= 2:

- ``kubric``: rigid textured boxes and spheres falling, bouncing, sliding and rolling on a checker floor inside a
  textured room, seen by an orbiting camera (spirit of Kubric MOVi-F/G). A small vectorised rigid-body simulation:
  gravity, floor contact with restitution, Coulomb-like sliding friction, rolling spheres, boxes settling flat,
  sphere-approximated object collisions, and periodic kicks so long videos keep moving.
- ``odyssey``: a long camera loop through a furnished room around a crowd (spirit of PointOdyssey): 6-8
  articulated walkers (torso, head and four limbs, one object each; a slow stroller, a runner, some children),
  two squashing-and-stretching crawlers and a hopping blob, simulated as agents that walk goal to goal, stop and
  go, avoid each other and the camera, and crowd in front of it so that ~25-35% of the pixels are dynamic (and
  >~40% static in every frame); plus a fly orbiting a pillar (in and out of occlusion), two balloons drifting
  slowly and breathing, a breathing jelly, a drone and a sliding crate.
- ``driving``: a camera driving forward along a street between facades, with a road, sidewalks, parked cars and
  moving vehicles in both directions under a far sky box (spirit of Waymo).

World frame: metres, z up (the pipeline re-bases on the first camera anyway). Cameras are OpenCV optical frames.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Callable

import numpy as np

from stages.synth.crowd import walk_crowd
from stages.synth.render import Texture

FRAME_PERIOD_NS = {"kubric": 33_333_333, "odyssey": 33_333_333, "driving": 100_000_000}
SCENES = tuple(FRAME_PERIOD_NS)
_UP = np.array([0.0, 0.0, 1.0])


@dataclass(frozen=True)
class SceneObject:
    """One object. ``id`` is unique in the scene (uint16, 0 allowed); ``dynamic`` False means it never moves."""

    id: int
    name: str
    dynamic: bool
    primitive: str
    texture: Texture


@dataclass(frozen=True)
class Scene:
    """A synthetic video's ground truth.

    K: (3, 3) pinhole intrinsics. T_world_cam: (F, 4, 4) camera-to-world, OpenCV optical. Object affines are kept
    as ``static_world_from_rest`` (n, 3, 4) for every object (the frame-0 pose of dynamic ones) plus
    ``dynamic_world_from_rest`` (F, n_dynamic, 3, 4) for the objects at ``dynamic_index``; use
    :meth:`world_from_rest` for one frame.
    """

    name: str
    K: np.ndarray
    width: int
    height: int
    period_ns: int
    T_world_cam: np.ndarray
    objects: tuple[SceneObject, ...]
    static_world_from_rest: np.ndarray
    dynamic_world_from_rest: np.ndarray
    dynamic_index: np.ndarray

    @property
    def frames(self) -> int:
        return int(self.T_world_cam.shape[0])

    def world_from_rest(self, frame: int) -> np.ndarray:
        """(n, 3, 4) affines of all objects at ``frame``, in :attr:`objects` order."""
        A = self.static_world_from_rest.copy()
        A[self.dynamic_index] = self.dynamic_world_from_rest[frame]
        return A

    def affines_at(self, frame: int) -> dict[int, np.ndarray]:
        """Object id -> (3, 4) ``world_from_rest`` at ``frame``."""
        A = self.world_from_rest(frame)
        return {o.id: A[i] for i, o in enumerate(self.objects)}


def build_scene(name: str, frames: int, seed: int, width: int, height: int) -> Scene:
    """Build scene family ``name`` (one of :data:`SCENES`) with ``frames`` frames at ``width`` x ``height``."""
    if name not in _BUILDERS:
        raise ValueError(f"unknown scene {name!r}; use one of {SCENES}")
    if frames < 2:
        raise ValueError("frames must be >= 2")
    return _BUILDERS[name](int(frames), int(seed), int(width), int(height))


# ---------------------------------------------------------------------------------------------------- helpers
def intrinsics(width: int, height: int, hfov_deg: float) -> np.ndarray:
    """(3, 3) pinhole K with square pixels, horizontal field of view ``hfov_deg`` and the principal point at the
    image centre (pixel centres at integer coordinates)."""
    fx = 0.5 * width / np.tan(np.radians(hfov_deg) / 2)
    return np.array([[fx, 0.0, (width - 1) / 2], [0.0, fx, (height - 1) / 2], [0.0, 0.0, 1.0]])


def look_at(eye: np.ndarray, target: np.ndarray, up: np.ndarray = _UP) -> np.ndarray:
    """(F, 4, 4) T_world_cam of OpenCV cameras at ``eye`` (F, 3) looking at ``target`` (F, 3); image up ~ ``up``."""
    forward = target - eye
    forward /= np.linalg.norm(forward, axis=-1, keepdims=True)
    right = np.cross(forward, up)
    right /= np.linalg.norm(right, axis=-1, keepdims=True)
    down = np.cross(forward, right)
    T = np.zeros(eye.shape[:-1] + (4, 4))
    T[..., :3, 0], T[..., :3, 1], T[..., :3, 2], T[..., :3, 3] = right, down, forward, eye
    T[..., 3, 3] = 1.0
    return T


def rot_z(theta: np.ndarray) -> np.ndarray:
    """(..., 3, 3) rotations about z by ``theta`` (radians)."""
    c, s = np.cos(theta), np.sin(theta)
    z, o = np.zeros_like(c), np.ones_like(c)
    return np.stack([np.stack([c, -s, z], -1), np.stack([s, c, z], -1), np.stack([z, z, o], -1)], -2)


def rot_y(theta: np.ndarray) -> np.ndarray:
    """(..., 3, 3) rotations about y by ``theta`` (radians)."""
    c, s = np.cos(theta), np.sin(theta)
    z, o = np.zeros_like(c), np.ones_like(c)
    return np.stack([np.stack([c, z, s], -1), np.stack([z, o, z], -1), np.stack([-s, z, c], -1)], -2)


def rodrigues(rotvec: np.ndarray) -> np.ndarray:
    """(n, 3) rotation vectors (axis * angle) -> (n, 3, 3) rotation matrices."""
    theta = np.linalg.norm(rotvec, axis=-1)
    k = rotvec / np.maximum(theta, 1e-12)[..., None]
    Kx = np.zeros(rotvec.shape[:-1] + (3, 3))
    Kx[..., 0, 1], Kx[..., 0, 2], Kx[..., 1, 2] = -k[..., 2], k[..., 1], -k[..., 0]
    Kx[..., 1, 0], Kx[..., 2, 0], Kx[..., 2, 1] = k[..., 2], -k[..., 1], k[..., 0]
    s, c = np.sin(theta)[..., None, None], np.cos(theta)[..., None, None]
    return np.eye(3) + s * Kx + (1 - c) * (Kx @ Kx)


def affine(R: np.ndarray, center: np.ndarray, half_extents: np.ndarray) -> np.ndarray:
    """(..., 3, 4) world_from_rest = [R @ diag(half_extents) | center] (broadcasting over leading dims)."""
    R, center, half = np.asarray(R, float), np.asarray(center, float), np.asarray(half_extents, float)
    shape = np.broadcast_shapes(R.shape[:-2], center.shape[:-1], half.shape[:-1])
    A = np.zeros(shape + (3, 4))
    A[..., :3] = R * half[..., None, :]
    A[..., 3] = center
    return A


def _hsv(h: float, s: float, v: float) -> tuple[float, float, float]:
    """HSV in [0, 1] -> RGB tuple in [0, 1]."""
    i = int(h * 6) % 6
    f = h * 6 - int(h * 6)
    p, q, t = v * (1 - s), v * (1 - f * s), v * (1 - (1 - f) * s)
    return [(v, t, p), (q, v, p), (p, v, t), (p, q, v), (t, p, v), (v, p, q)][i]


def _random_colors(rng: np.random.Generator, s=(0.45, 0.9), v=(0.55, 0.95)):
    """Two contrasting colours of a random hue."""
    h = rng.uniform()
    a = _hsv(h, rng.uniform(*s), rng.uniform(*v))
    b = _hsv((h + rng.uniform(0.08, 0.5)) % 1.0, rng.uniform(*s), rng.uniform(0.2, 0.5))
    return a, b


def _texture(rng: np.random.Generator, kind: str, half_extents, frequency: float, colors=None, **kw) -> Texture:
    a, b = colors if colors is not None else _random_colors(rng)
    return Texture(kind=kind, color_a=tuple(map(float, a)), color_b=tuple(map(float, b)), frequency=float(frequency),
                   scale=tuple(float(x) for x in np.broadcast_to(half_extents, 3)),
                   seed=int(rng.integers(2**31)), **kw)


class _Builder:
    """Accumulates objects with consecutive ids; static affines are (3, 4), dynamic ones (F, 3, 4)."""

    def __init__(self, frames: int):
        self.frames = frames
        self.objects: list[SceneObject] = []
        self.affines: list[np.ndarray] = []

    def add(self, name: str, primitive: str, texture: Texture, world_from_rest: np.ndarray) -> int:
        A = np.asarray(world_from_rest, dtype=np.float64)
        dynamic = A.ndim == 3
        if dynamic and A.shape != (self.frames, 3, 4) or not dynamic and A.shape != (3, 4):
            raise ValueError(f"{name}: world_from_rest has shape {A.shape}")
        oid = len(self.objects)
        self.objects.append(SceneObject(oid, name, dynamic, primitive, texture))
        self.affines.append(A)
        return oid

    def build(self, name: str, K: np.ndarray, width: int, height: int, T_world_cam: np.ndarray) -> Scene:
        static = np.stack([A if A.ndim == 2 else A[0] for A in self.affines])
        dyn_idx = np.array([i for i, o in enumerate(self.objects) if o.dynamic], dtype=np.int64)
        dyn = (np.stack([self.affines[i] for i in dyn_idx], axis=1) if dyn_idx.size
               else np.zeros((self.frames, 0, 3, 4)))
        return Scene(name=name, K=K, width=width, height=height, period_ns=FRAME_PERIOD_NS[name],
                     T_world_cam=np.ascontiguousarray(T_world_cam), objects=tuple(self.objects),
                     static_world_from_rest=static, dynamic_world_from_rest=np.ascontiguousarray(dyn),
                     dynamic_index=dyn_idx)


def _times(name: str, frames: int) -> np.ndarray:
    return np.arange(frames) * (FRAME_PERIOD_NS[name] * 1e-9)


# ---------------------------------------------------------------------------------------------------- kubric
def _simulate_rigid(rng: np.random.Generator, frames: int, dt: float, half: np.ndarray, sphere: np.ndarray,
                    p: np.ndarray, v: np.ndarray, R: np.ndarray, w: np.ndarray, arena_radius: float,
                    substeps: int = 4) -> tuple[np.ndarray, np.ndarray]:
    """Simulate n rigid bodies on the floor z = 0; returns per-frame centres (F, n, 3) and rotations (F, n, 3, 3).

    half (n, 3) half extents (spheres: radius in all three); p, v, w (n, 3) and R (n, 3, 3) initial state
    (modified in place). Objects get random kicks (Poisson, every ~3 s each, from t ~2 s on) to keep moving.
    """
    n, g, h = len(half), 9.81, dt / substeps
    restitution = rng.uniform(0.35, 0.6, n)
    mu = rng.uniform(0.3, 0.6, n)
    radius = half[:, 0]
    r_coll = np.where(sphere, radius, 0.9 * np.sqrt(np.sum(np.sort(half, axis=1)[:, 1:] ** 2, axis=1)))
    kicks: dict[int, list[int]] = {}
    duration = frames * dt
    for i in range(n):
        t_k = rng.uniform(1.5, 4.0)
        while t_k < duration:
            kicks.setdefault(int(t_k / h), []).append(i)
            t_k += 1.0 + rng.exponential(2.5)
    kick_rng = np.random.default_rng(rng.integers(2**63))
    out_p = np.empty((frames, n, 3))
    out_R = np.empty((frames, n, 3, 3))
    for step in range(frames * substeps):
        if step % substeps == 0:
            out_p[step // substeps], out_R[step // substeps] = p, R
        for i in kicks.get(step, ()):
            aim = kick_rng.uniform(-1.0, 1.0, 2) - p[i, :2]
            aim /= max(np.linalg.norm(aim), 1e-6)
            v[i, :2] = aim * kick_rng.uniform(0.8, 2.2)
            v[i, 2] = kick_rng.uniform(2.5, 4.5)
            w[i] += kick_rng.normal(0.0, 4.0, 3)
        v[:, 2] -= g * h
        p += v * h
        R = rodrigues(w * h) @ R
        support = np.where(sphere, radius, np.sum(np.abs(R[:, 2, :]) * half, axis=1))
        pen = p[:, 2] - support
        below = pen < 0
        p[below, 2] = support[below]
        bounce = below & (v[:, 2] < 0)
        v[bounce, 2] *= -restitution[bounce]
        contact = pen <= 1e-3
        v[contact & (np.abs(v[:, 2]) < 0.4), 2] = 0.0
        # sliding friction
        speed = np.linalg.norm(v[:, :2], axis=1)
        factor = np.clip(1.0 - mu * g * h / np.maximum(speed, 1e-9), 0.0, 1.0)
        v[contact, :2] *= factor[contact, None]
        # spheres roll; boxes damp their spin and settle onto the face closest to the floor
        roll = contact & sphere
        w[roll] = np.cross(_UP, v[roll]) / radius[roll, None]
        box = contact & ~sphere
        if box.any():
            j = np.argmax(np.abs(R[box, 2, :]), axis=1)
            col = R[box][np.arange(box.sum()), :, j]
            col *= np.sign(col[:, 2:3])
            axis = np.cross(col, _UP)
            s = np.linalg.norm(axis, axis=1)
            angle = np.arcsin(np.clip(s, 0.0, 1.0))
            settle = axis / np.maximum(s, 1e-12)[:, None] * (8.0 * angle)[:, None]
            w[box, :2] = settle[:, :2]
            w[box, 2] = w[box, 2] * np.exp(-1.5 * h) + settle[:, 2]
        # invisible circular arena wall keeps objects in view
        r_h = np.linalg.norm(p[:, :2], axis=1)
        out = r_h + r_coll > arena_radius
        if out.any():
            nrm = p[out, :2] / np.maximum(r_h[out, None], 1e-9)
            vr = np.sum(v[out, :2] * nrm, axis=1)
            v[out, :2] -= ((1 + restitution[out]) * np.maximum(vr, 0.0))[:, None] * nrm
            p[out, :2] = nrm * (arena_radius - r_coll[out, None])
        # pairwise collisions, objects approximated by spheres of radius r_coll (equal masses)
        diff = p[None, :, :] - p[:, None, :]
        dist = np.linalg.norm(diff, axis=2)
        ii, jj = np.nonzero(np.triu(dist < r_coll[:, None] + r_coll[None, :], k=1))
        for a, b in zip(ii, jj):
            nrm = diff[a, b] / max(dist[a, b], 1e-9)
            overlap = r_coll[a] + r_coll[b] - dist[a, b]
            p[a] -= 0.5 * overlap * nrm
            p[b] += 0.5 * overlap * nrm
            vn = float(np.dot(v[b] - v[a], nrm))
            if vn < 0:
                e = 0.5 * (restitution[a] + restitution[b])
                v[a] += 0.5 * (1 + e) * vn * nrm
                v[b] -= 0.5 * (1 + e) * vn * nrm
    return out_p, out_R


def _kubric(frames: int, seed: int, width: int, height: int) -> Scene:
    rng = np.random.default_rng(seed)
    t = _times("kubric", frames)
    b = _Builder(frames)
    room_half = np.array([8.0, 8.0, 4.0])
    b.add("room", "room", _texture(rng, "noise", room_half, 0.9, _random_colors(rng, s=(0.1, 0.4))),
          affine(np.eye(3), [0, 0, 3.9], room_half))
    floor_half = np.array([9.0, 9.0, 0.25])
    b.add("floor", "box", _texture(rng, "checker", floor_half, 1.25, _random_colors(rng, s=(0.05, 0.35))),
          affine(np.eye(3), [0, 0, -0.25], floor_half))

    n = int(rng.integers(7, 11))
    sphere = rng.uniform(size=n) < 0.45
    half = np.where(sphere[:, None], rng.uniform(0.3, 0.6, n)[:, None], rng.uniform(0.25, 0.6, (n, 3)))
    p = np.zeros((n, 3))
    bound = 0.9 * np.linalg.norm(half, axis=1)
    for i in range(n):  # rejection-sample separated drop positions
        for _ in range(200):
            r, a = 2.2 * np.sqrt(rng.uniform()), rng.uniform(0, 2 * np.pi)
            p[i, :2] = r * np.cos(a), r * np.sin(a)
            if all(np.linalg.norm(p[i, :2] - p[j, :2]) > bound[i] + bound[j] for j in range(i)):
                break
        p[i, 2] = rng.uniform(0.6, 2.6) + bound[i]
    v = np.concatenate([-p[:, :2] * rng.uniform(0.1, 0.5, (n, 1)) + rng.normal(0, 0.5, (n, 2)),
                        rng.uniform(-0.5, 1.5, (n, 1))], axis=1)
    R = rodrigues(rng.normal(0, 1.5, (n, 3)))
    w = rng.normal(0, 3.0, (n, 3))
    centres, rots = _simulate_rigid(rng, frames, 1 / 30, half, sphere, p, v, R, w, arena_radius=2.7)
    for i in range(n):
        prim = "ellipsoid" if sphere[i] else "box"
        kind = rng.choice(["noise", "checker", "stripes"])
        freq = rng.uniform(1.5, 4.0) if kind != "noise" else rng.uniform(1.0, 2.5)
        tex = _texture(rng, str(kind), half[i], freq, axis=int(rng.integers(3)))
        b.add(f"{'sphere' if sphere[i] else 'box'}_{i}", prim, tex, affine(rots[:, i], centres[:, i], half[i]))

    r_c, h_c = rng.uniform(4.2, 5.0), rng.uniform(1.9, 2.8)
    omega = rng.choice([-1.0, 1.0]) * rng.uniform(0.12, 0.3)
    ph = rng.uniform(0, 2 * np.pi, 5)
    theta = ph[0] + omega * t
    radius = r_c + 0.35 * np.sin(0.37 * t + ph[1])
    eye = np.stack([radius * np.cos(theta), radius * np.sin(theta), h_c + 0.3 * np.sin(0.5 * t + ph[2])], -1)
    target = np.stack([0.3 * np.sin(0.23 * t + ph[3]), 0.3 * np.cos(0.29 * t + ph[4]), np.full_like(t, 0.45)], -1)
    return b.build("kubric", intrinsics(width, height, rng.uniform(60, 68)), width, height, look_at(eye, target))


# ---------------------------------------------------------------------------------------------------- odyssey
def _add_walker(b: _Builder, rng: np.random.Generator, t: np.ndarray, name: str, s: float, xy: np.ndarray,
                heading: np.ndarray, speed: np.ndarray) -> None:
    """An articulated walker of size ``s`` following ``xy`` (F, 2) facing ``heading`` (F,) at ``speed`` (F,):
    torso, head, two arms, two legs, each part its own object. Gait phase advances with the distance walked and
    the limbs' swing grows with speed, so a standing walker's limbs hang still."""
    dt = float(t[1] - t[0])
    pos = np.concatenate([xy, np.zeros((len(t), 1))], axis=1)
    R_b = rot_z(heading)
    walked = np.concatenate([[0.0], np.cumsum(0.5 * (speed[1:] + speed[:-1]) * dt)])
    gait = 2 * np.pi * walked / (1.35 * s) + rng.uniform(0, 2 * np.pi)
    amp = 0.55 * np.clip(speed / (1.1 * s), 0.0, 1.15)
    swing = amp * np.sin(gait)
    bob = 0.05 * amp * (1 - np.cos(2 * gait))

    def body_point(offset):  # (F, 3) body-frame offsets -> world
        return pos + np.einsum("fij,fj->fi", R_b, offset)

    def col(z):
        return np.stack([np.zeros_like(t), np.zeros_like(t), z], -1)

    skin = _hsv(rng.uniform(0.03, 0.1), rng.uniform(0.3, 0.6), rng.uniform(0.5, 0.9))
    shirt = _random_colors(rng)
    pants = _random_colors(rng, v=(0.3, 0.6))
    torso_half = s * np.array([0.11, 0.19, 0.3])
    b.add(f"{name}_torso", "box", _texture(rng, "stripes", torso_half, 7.0, shirt, axis=2),
          affine(R_b, body_point(col(s * 1.2 + bob)), torso_half))
    head_half = s * np.array([0.1, 0.09, 0.12])
    b.add(f"{name}_head", "ellipsoid", _texture(rng, "noise", head_half, 9.0, (skin, tuple(0.6 * c for c in skin))),
          affine(R_b, body_point(col(s * 1.64 + bob)), head_half))
    for side, sgn in (("l", 1.0), ("r", -1.0)):
        for part, y, z, half, angle, colors in (
                ("arm", 0.25, 1.46, np.array([0.045, 0.045, 0.31]), -0.8 * sgn * swing, shirt),
                ("leg", 0.1, 0.9, np.array([0.065, 0.065, 0.44]), sgn * swing, pants)):
            half = s * half
            R = R_b @ rot_y(angle)
            pivot = np.stack([np.zeros_like(t), np.full_like(t, sgn * s * y), s * z + bob], -1)
            centre = body_point(pivot) + np.einsum("fij,j->fi", R, [0.0, 0.0, -half[2]])
            b.add(f"{name}_{part}_{side}", "box", _texture(rng, "noise", half, 8.0, colors), affine(R, centre, half))


def _odyssey(frames: int, seed: int, width: int, height: int) -> Scene:
    rng = np.random.default_rng(seed)
    t = _times("odyssey", frames)
    zeros, ones = np.zeros_like(t), np.ones_like(t)
    b = _Builder(frames)

    # camera: long loop around the room, looking towards a wandering point near the centre
    ph = rng.uniform(0, 2 * np.pi, 6)
    phi = ph[0] + rng.choice([-1, 1]) * 2 * np.pi / rng.uniform(28, 40) * t
    eye = np.stack([4.0 * np.cos(phi) + 0.25 * np.sin(0.7 * t + ph[1]), 3.2 * np.sin(phi) + 0.25 * np.cos(0.5 * t),
                    1.45 + 0.25 * np.sin(0.3 * t + ph[2])], -1)
    target = np.stack([1.3 * np.sin(0.21 * t + ph[3]), 1.1 * np.sin(0.17 * t + ph[4]),
                       1.0 + 0.3 * np.sin(0.13 * t + ph[5])], -1)
    fwd = target[:, :2] - eye[:, :2]
    fwd /= np.linalg.norm(fwd, axis=1, keepdims=True)
    K = intrinsics(width, height, rng.uniform(62, 70))

    room_half = np.array([6.0, 5.0, 1.55])
    b.add("room", "room", _texture(rng, "noise", room_half, 1.2, _random_colors(rng, s=(0.1, 0.35))),
          affine(np.eye(3), [0, 0, 1.45], room_half))
    floor_half = np.array([6.5, 5.5, 0.2])
    b.add("floor", "box", _texture(rng, "stripes", floor_half, 4.0, _random_colors(rng, s=(0.3, 0.6)), axis=1),
          affine(np.eye(3), [0, 0, -0.2], floor_half))
    pillar_half = np.array([0.45, 0.45, 1.6])
    b.add("pillar", "box", _texture(rng, "checker", pillar_half, 2.5), affine(np.eye(3), [0, 0, 1.5], pillar_half))

    # static furniture along the walls and in the corners (outside the camera loop)
    sx, sy = rng.choice([-1.0, 1.0], 2)
    furniture = [
        ("shelf_a", [5.6, rng.uniform(-2.5, 2.5), 1.0], [0.35, rng.uniform(0.8, 1.4), 1.0]),
        ("shelf_b", [-5.6, rng.uniform(-2.5, 2.5), 0.8], [0.35, rng.uniform(0.8, 1.4), 0.8]),
        ("sofa", [rng.uniform(-2.5, 2.5), 4.45, 0.4], [rng.uniform(0.9, 1.4), 0.45, 0.4]),
        ("table", [-4.8 * sx, 3.9 * sy, 0.38], [0.6, 0.45, 0.38]),
        ("cabinet", [4.9 * sx, 3.9 * sy, 0.45], [0.4, 0.35, 0.45]),
        ("crate_stack", [4.9 * sx, -3.9 * sy, 0.5], [0.5, 0.5, 0.5]),
        ("armchair", [-4.9 * sx, -3.9 * sy, 0.45], [0.5, 0.5, 0.45]),
    ]
    for fname, centre, half in furniture:
        kind = str(rng.choice(["noise", "checker", "stripes"]))
        b.add(fname, "box", _texture(rng, kind, half, rng.uniform(2.0, 5.0), axis=int(rng.integers(3))),
              affine(rot_z(rng.uniform(-0.15, 0.15)), centre, half))
    cabinet_top = np.array([4.9 * sx, 3.9 * sy, 0.9])

    # a crowd walking inside the camera loop: articulated walkers (one slow stroller, one runner, the rest at
    # walking pace; some children), deforming crawlers and a hopping blob, stopping and going, crossing in front of
    # the camera, some slow, some fast
    n_walk, n_crawl = int(rng.integers(6, 8)), 2
    size = np.where(rng.uniform(size=n_walk) < 0.2, rng.uniform(0.65, 0.8, n_walk), rng.uniform(0.9, 1.08, n_walk))
    v_walk = rng.uniform(0.85, 1.35, n_walk)
    v_walk[0], v_walk[1] = rng.uniform(0.3, 0.5), rng.uniform(1.8, 2.3)
    crawl_len = rng.uniform(0.32, 0.42, n_crawl)
    blob_r = rng.uniform(0.24, 0.3)
    radius = np.concatenate([0.32 * size, 1.25 * crawl_len, [1.25 * blob_r]])
    v_pref = np.concatenate([v_walk, rng.uniform(0.15, 0.4, n_crawl), [rng.uniform(0.5, 0.9)]])
    pause_p = np.concatenate([rng.uniform(0.3, 0.8, n_walk), rng.uniform(0.5, 0.9, n_crawl), [0.5]])
    size_wh = np.concatenate([np.stack([0.5 * size, 1.76 * size], -1), np.stack([1.6 * crawl_len, 1.1 * crawl_len], -1),
                              [[2.0 * blob_r, 3.0 * blob_r]]])
    tan_half = (0.5 * width / K[0, 0], 0.5 * height / K[1, 1])
    xy, heading, speed = walk_crowd(rng, t, eye[:, :2], fwd, radius, v_pref, pause_p, size_wh, tan_half, coverage=0.34)
    for i in range(n_walk):
        _add_walker(b, rng, t, f"walker_{chr(ord('a') + i)}", float(size[i]), xy[:, i], heading[:, i], speed[:, i])
    for j in range(n_crawl):  # peristaltic squash and stretch along the heading, volume preserving
        i, r = n_walk + j, crawl_len[j]
        k = 1.0 + 0.25 * np.sin(rng.uniform(2.0, 4.0) * t + rng.uniform(0, 2 * np.pi))
        half = r * np.stack([k, 0.75 / np.sqrt(k), 0.55 / np.sqrt(k)], -1)
        centre = np.concatenate([xy[:, i], half[:, 2:]], axis=1)
        b.add(f"crawler_{j}", "ellipsoid", _texture(rng, "noise", r, 6.0), affine(rot_z(heading[:, i]), centre, half))
    # the blob hops along (in place while it pauses) with volume-preserving squash and stretch
    r = blob_r
    hop = np.pi * rng.uniform(1.2, 1.8) * t
    k = 1.0 + 0.3 * np.cos(2 * hop)
    half = np.stack([r / np.sqrt(k), r / np.sqrt(k), r * k], -1)
    centre = np.concatenate([xy[:, -1], (r * k + 0.45 * np.abs(np.sin(hop)))[:, None]], axis=1)
    b.add("blob", "ellipsoid", _texture(rng, "noise", r, 6.0), affine(rot_z(heading[:, -1]), centre, half))

    # fast fly orbiting the pillar above the heads: repeatedly hidden behind it
    r = 0.12
    psi = rng.uniform(0, 2 * np.pi) + rng.choice([-1, 1]) * 2 * np.pi / rng.uniform(0.8, 1.1) * t
    centre = np.stack([0.9 * np.cos(psi), 0.9 * np.sin(psi), 2.3 + 0.15 * np.sin(3.1 * t)], -1)
    b.add("fly", "ellipsoid", _texture(rng, "checker", r, 12.0), affine(rot_z(3 * psi), centre, [r, r, r]))

    # two balloons drifting slowly above the heads on one circle (opposite sides), breathing
    rad, z0 = rng.uniform(1.4, 1.8), rng.uniform(2.4, 2.55)
    psi = rng.uniform(0, 2 * np.pi) + rng.choice([-1, 1]) * rng.uniform(0.04, 0.1) * t
    for j in range(2):
        r = rng.uniform(0.2, 0.26)
        om = rng.uniform(1.0, 2.0)
        half = r * np.stack([1 + 0.15 * np.sin(om * t), 1 + 0.15 * np.sin(om * t + 2.1),
                             1 + 0.2 * np.sin(om * t + 4.2)], -1)
        a = psi + np.pi * j
        centre = np.stack([rad * np.cos(a), rad * np.sin(a), z0 + 0.06 * np.sin(0.7 * t + 3 * j)], -1)
        b.add(f"balloon_{j}", "ellipsoid", _texture(rng, "noise", r, 5.0), affine(rot_z(0.3 * t + j), centre, half))

    # breathing jelly on the cabinet: anisotropic, time-varying scale, slow spin
    r = rng.uniform(0.18, 0.24)
    om = rng.uniform(2.0, 3.5)
    half = r * np.stack([1 + 0.3 * np.sin(om * t), 1 + 0.3 * np.sin(om * t + 2.1), 1 + 0.25 * np.sin(om * t + 4.2)],
                        -1)
    centre = cabinet_top + np.stack([zeros, zeros, half[:, 2]], -1)
    b.add("jelly", "ellipsoid", _texture(rng, "noise", r, 8.0), affine(rot_z(0.4 * t), centre, half))

    # drone circling under the ceiling, above heads and camera
    half = np.array([0.25, 0.25, 0.07])
    psi = rng.uniform(0, 2 * np.pi) + rng.choice([-1, 1]) * rng.uniform(0.3, 0.45) * t
    centre = np.stack([3.3 * np.cos(psi) + 0.3 * np.sin(0.9 * t), 2.7 * np.sin(psi), 2.45 + 0.1 * np.sin(1.7 * t)],
                      -1)
    b.add("drone", "box", _texture(rng, "stripes", half, 8.0), affine(rot_z(2.0 * t), centre, half))

    # crate sliding back and forth along the -y wall
    half = np.full(3, 0.3)
    om = rng.uniform(0.4, 0.6)
    centre = np.stack([3.0 * np.sin(om * t + rng.uniform(0, 2 * np.pi)), -4.3 * ones, 0.3 * ones], -1)
    b.add("crate", "box", _texture(rng, "checker", half, 5.0), affine(rot_z(0.2 * np.sin(0.7 * t)), centre, half))

    return b.build("odyssey", K, width, height, look_at(eye, target))


# ---------------------------------------------------------------------------------------------------- driving
_ROAD_HALF = 8.5         # 4 lanes of 3.5 m plus 1.5 m parking strips
_LANES_FORWARD = (-1.75, -5.25)
_LANES_ONCOMING = (1.75, 5.25)


def _vehicle_half(rng: np.random.Generator) -> np.ndarray:
    if rng.uniform() < 0.15:  # truck / bus
        return np.array([rng.uniform(4.0, 6.0), 1.25, rng.uniform(1.4, 1.7)])
    return np.array([rng.uniform(2.0, 2.5), rng.uniform(0.85, 0.98), rng.uniform(0.7, 0.9)])


def _driving(frames: int, seed: int, width: int, height: int) -> Scene:
    rng = np.random.default_rng(seed)
    t = _times("driving", frames)
    duration = frames * FRAME_PERIOD_NS["driving"] * 1e-9
    b = _Builder(frames)
    ones = np.ones_like(t)

    v_cam = rng.uniform(8.0, 12.0)
    ph = rng.uniform(0, 2 * np.pi, 4)
    x_cam = v_cam * t + 0.8 * np.sin(0.25 * t + ph[0]) - 0.8 * np.sin(ph[0])
    length = v_cam * duration + 200.0  # street length covered by buildings
    x0, x1 = -80.0, length
    sky_half = np.array([0.5 * (x1 - x0) + 600.0, 600.0, 300.0])
    mid = 0.5 * (x0 + x1)
    b.add("sky", "room", _texture(rng, "sky", sky_half, 1 / 220.0, ((0.32, 0.5, 0.85), (0.85, 0.88, 0.92)),
                                  shaded=False, detail=0.0), affine(np.eye(3), [mid, 0, sky_half[2] - 5.0], sky_half))
    ground_half = np.array([sky_half[0], sky_half[1], 0.5])
    b.add("road", "box", _texture(rng, "road", ground_half, 1.5, ((0.3, 0.3, 0.32), (0.92, 0.92, 0.85))),
          affine(np.eye(3), [mid, 0, -0.5], ground_half))
    for side in (-1.0, 1.0):
        half = np.array([sky_half[0], 1.5, 0.075])
        b.add(f"sidewalk_{'l' if side > 0 else 'r'}", "box",
              _texture(rng, "checker", half, 1 / 0.6, _random_colors(rng, s=(0.0, 0.15))),
              affine(np.eye(3), [mid, side * (_ROAD_HALF + 1.5), 0.075], half))

    # facades on both sides
    for side in (-1.0, 1.0):
        x = x0 + rng.uniform(0, 10)
        while x < x1:
            length_b = rng.uniform(12, 40)
            half = np.array([0.5 * length_b, rng.uniform(4, 8), rng.uniform(3, 15)])
            setback = _ROAD_HALF + 3.0 + rng.uniform(0.2, 2.0)
            centre = [x + half[0], side * (setback + half[1]), half[2]]
            wall = _hsv(rng.uniform(0, 1), rng.uniform(0.1, 0.45), rng.uniform(0.55, 0.9))
            glass = _hsv(rng.uniform(0.5, 0.65), rng.uniform(0.2, 0.5), rng.uniform(0.15, 0.35))
            b.add(f"building_{len(b.objects)}", "box",
                  _texture(rng, "windows", half, 1 / rng.uniform(2.5, 3.5), (wall, glass)),
                  affine(np.eye(3), centre, half))
            x += length_b + (rng.uniform(2, 12) if rng.uniform() < 0.35 else 0.3)

    def vehicle(name, half, centre_xy, heading, dynamic):
        kind = str(rng.choice(["noise", "stripes", "checker"]))
        tex = _texture(rng, kind, half, rng.uniform(1.5, 4.0), _random_colors(rng, v=(0.6, 1.0)),
                       axis=int(rng.integers(3)))
        if dynamic:
            centre = np.stack([centre_xy[0], centre_xy[1] * ones, half[2] * ones], -1)
            A = affine(rot_z(np.full_like(t, heading)), centre, half)
        else:
            A = affine(rot_z(heading), [centre_xy[0], centre_xy[1], half[2]], half)
        b.add(name, "box", tex, A)

    # parked cars in the parking strips (static)
    for side in (-1.0, 1.0):
        x = x0 + rng.uniform(0, 30)
        while x < x1:
            half = _vehicle_half(rng)
            half[1] = min(half[1], 0.95)
            vehicle(f"parked_{len(b.objects)}", half, (x, side * 7.75), rng.choice([0.0, np.pi]), False)
            x += 2 * half[0] + rng.uniform(3.0, 60.0)
    # lead vehicle in the camera's lane, keeping its distance
    gap = rng.uniform(14, 25)
    vehicle("lead_vehicle", _vehicle_half(rng), (x_cam + gap + 3 * np.sin(0.2 * t + ph[1]), _LANES_FORWARD[0]),
            0.0, True)
    # vehicles in the outer forward lane at a common speed near the camera's (they overtake or fall behind)
    v = v_cam + rng.uniform(-2.5, 2.5)
    x = rng.uniform(-40, 0)
    for _ in range(int(rng.integers(2, 4))):
        vehicle(f"vehicle_{len(b.objects)}", _vehicle_half(rng), (x + v * t, _LANES_FORWARD[1]), 0.0, True)
        x += rng.uniform(25, 70)
    # oncoming traffic, spread so that some cross the view all along the drive
    for lane in _LANES_ONCOMING:
        v = rng.uniform(8.0, 14.0)
        x = rng.uniform(10, 60)
        while x < (v + v_cam) * duration + 150:
            vehicle(f"vehicle_{len(b.objects)}", _vehicle_half(rng), (x - v * t, lane), np.pi, True)
            x += rng.uniform(60, 160)

    # camera: forward along +x with slight lateral sway, yaw wobble and pitch
    eye = np.stack([x_cam, _LANES_FORWARD[0] + 0.2 * np.sin(0.3 * t + ph[2]), 1.55 + 0.02 * np.sin(9.0 * t)], -1)
    yaw = 0.02 * np.sin(0.4 * t + ph[3])
    pitch = -0.03
    target = eye + np.stack([np.cos(yaw), np.sin(yaw), np.full_like(t, np.tan(pitch))], -1)
    return b.build("driving", intrinsics(width, height, rng.uniform(60, 70)), width, height, look_at(eye, target))


_BUILDERS: dict[str, Callable[[int, int, int, int], Scene]] = {
    "kubric": _kubric, "odyssey": _odyssey, "driving": _driving}
