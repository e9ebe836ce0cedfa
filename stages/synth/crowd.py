"""The odyssey family's crowd: disc agents walking goal to goal on the floor, with pauses, around each other, the
pillar's hub and the camera, and crowding in front of it (pure compute; ``stages.synth.scenes`` dresses each agent
as an articulated walker or a crawler).
"""

from __future__ import annotations

import numpy as np

WALK_ELLIPSE = np.array([3.2, 2.55])  # walking agents keep inside this ellipse (inside the camera loop) ...
HUB_RADIUS = 0.8                      # ... and outside this disc around the pillar
CAMERA_CLEARANCE = 0.9                # soft clearance (m) agents keep from the camera, beyond their own radius


def clamp_walkable(p: np.ndarray, margin: float) -> np.ndarray:
    """Project (2,) ``p`` into the walkable annulus, ``margin`` metres inside its borders."""
    rho = np.linalg.norm(p / (WALK_ELLIPSE - margin))
    p = p / max(rho, 1.0)
    r = np.linalg.norm(p)
    return p * (HUB_RADIUS + margin) / max(r, 1e-6) if r < HUB_RADIUS + margin else p


def walking_goal(rng: np.random.Generator, cam_xy: np.ndarray, fwd_xy: np.ndarray, here: np.ndarray | None,
                 margin: float, stride: float = 1.0) -> np.ndarray:
    """A walking goal ``margin`` inside the walkable annulus: in front of the camera at ``cam_xy`` looking along
    ``fwd_xy``, or ``stride`` * 1-2.5 m from ``here`` if given."""
    if here is None:
        side = np.array([-fwd_xy[1], fwd_xy[0]])
        p = cam_xy + rng.uniform(1.4, 3.2) * (fwd_xy + side * rng.uniform(-0.55, 0.55))
    else:
        a = rng.uniform(0, 2 * np.pi)
        p = here + stride * rng.uniform(1.0, 2.5) * np.array([np.cos(a), np.sin(a)])
    return clamp_walkable(p, margin)


def walk_crowd(rng: np.random.Generator, t: np.ndarray, cam_xy: np.ndarray, cam_fwd: np.ndarray,
               radius: np.ndarray, v_pref: np.ndarray, pause_p: np.ndarray, size_wh: np.ndarray,
               tan_half_fov: tuple[float, float], coverage: float, substeps: int = 3
               ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Walk n disc agents (``radius`` (n,)) on the floor, goal to goal with pauses, around each other, the hub and
    the camera (``cam_xy`` (F, 2) looking along the unit ``cam_fwd`` (F, 2)).

    Every 1-3 s or on arrival an agent picks a new goal, nearby or in front of the camera, mostly the one that
    brings the crowd's estimated share of the camera's view (each agent a half-filled ``size_wh`` (n, 2) box at
    its depth, with the half field of view's tangents ``tan_half_fov``) closest to ``coverage``; then it may
    pause 0.8-3.5 s (probability ``pause_p`` (n,) on arrival, half that otherwise; turning towards the goal).
    It walks there at its preferred speed ``v_pref`` (n,) while exponential social forces push it off the other
    agents (with a sidestep, so they pass; the faster gives way more, a standing one hardly), the hub (and around
    it), the camera and the walkable ellipse's border; hard limits then keep bodies apart, inside the annulus and
    at least 0.9 m off the camera. A deterministic function of ``rng``'s state. Returns per-frame positions
    (F, n, 2), headings (F, n) and speeds (F, n).
    """
    F, n = len(t), len(radius)
    dt = float(t[1] - t[0])
    h = dt / substeps
    goal_rng = np.random.default_rng(rng.integers(2**63))
    heading = rng.uniform(-np.pi, np.pi, n)
    lead = max(1, int(round(4.0 / dt)))  # aim front goals at where the camera will look in ~4 s

    def cover(xy: np.ndarray, who: np.ndarray, g: int) -> np.ndarray:
        """Crude share of frame ``g``'s view that agents ``who`` at ``xy`` (m, 2) take: their (width, height)
        boxes at their depth, half filled."""
        rel = xy - cam_xy[g]
        depth = rel @ cam_fwd[g]
        lateral = np.abs(rel[:, 0] * cam_fwd[g, 1] - rel[:, 1] * cam_fwd[g, 0])
        d = np.maximum(depth, 0.3)
        share = 0.5 * (np.minimum(size_wh[who, 0] / (2 * d * tan_half_fov[0]), 1.0)
                       * np.minimum(size_wh[who, 1] / (2 * d * tan_half_fov[1]), 1.0))
        return np.where((depth > 0.3) & (lateral < depth * tan_half_fov[0] + 0.3), share, 0.0)

    # starts: of 60 candidates (half in front of the camera) clear of the camera and of the agents placed so far,
    # mostly the one that brings the crowd's share of the first view closest to ``coverage`` (else the roomiest)
    pos = np.zeros((n, 2))
    for i in range(n):
        cands = np.stack([walking_goal(rng, cam_xy[0], cam_fwd[0], None, radius[i] + 0.1) for _ in range(30)]
                         + [clamp_walkable(np.sqrt(rng.uniform(0.2, 1.0)) * WALK_ELLIPSE
                                           * np.array([np.cos(a), np.sin(a)]), radius[i] + 0.1)
                            for a in rng.uniform(0, 2 * np.pi, 30)])
        room = np.linalg.norm(cands - cam_xy[0], axis=1) - 1.5 - radius[i]
        if i:
            gaps = np.linalg.norm(cands[:, None] - pos[None, :i], axis=2) - radius[:i] - radius[i]
            room = np.minimum(room, gaps.min(axis=1))
        miss = np.abs(np.sum(cover(pos[:i], np.arange(i), 0)) + cover(cands, np.full(len(cands), i), 0) - coverage)
        ok = np.flatnonzero(room > 0.2)
        if ok.size == 0:
            pos[i] = cands[np.argmax(room)]
        else:
            pos[i] = cands[ok[rng.integers(ok.size)] if rng.uniform() < 0.15 else ok[np.argmin(miss[ok])]]

    def new_goal(i: int, f: int) -> np.ndarray:
        # of three goals in front of the camera (where it will look in a while) and two nearby ones, mostly take
        # the one that brings the crowd's share of the view closest to ``coverage``
        g = min(f + lead, F - 1)
        others = np.arange(n) != i
        rest = float(np.sum(cover(goal[others], np.flatnonzero(others), g)))
        cands = np.stack([walking_goal(goal_rng, cam_xy[g], cam_fwd[g], None if c >= 2 else pos[i], radius[i] + 0.3,
                                    max(1.0, v_pref[i])) for c in range(5)])
        miss = np.abs(rest + cover(cands, np.full(5, i), g) - coverage)
        return cands[int(goal_rng.integers(5)) if goal_rng.uniform() < 0.15 else int(np.argmin(miss))]

    goal = pos.copy()
    for i in range(n):
        goal[i] = new_goal(i, 0)
    deadline = goal_rng.uniform(1.0, 3.0, n)
    pause_until = np.zeros(n)
    vel = np.zeros((n, 2))
    v_max = np.maximum(1.5 * v_pref, 1.4)
    # the camera's position 0.3 s ahead of every substep (agents anticipate it a little)
    t_sub = (t[:, None] + h * np.arange(substeps)[None]).ravel()
    cam_sub = np.stack([np.interp(t_sub + 0.3, t, cam_xy[:, 0]), np.interp(t_sub + 0.3, t, cam_xy[:, 1])], -1)
    out_pos, out_head, out_speed = np.empty((F, n, 2)), np.empty((F, n)), np.empty((F, n))
    eye = np.eye(n, dtype=bool)
    for step in range(F * substeps):
        f, now = step // substeps, float(t_sub[step])
        if step % substeps == 0:
            out_pos[f], out_head[f], out_speed[f] = pos, heading, np.linalg.norm(vel, axis=1)
        to_goal = goal - pos
        dist = np.linalg.norm(to_goal, axis=1)
        for i in np.flatnonzero((dist < 0.4) | (now > deadline)):
            if goal_rng.uniform() < (pause_p[i] if dist[i] < 0.4 else 0.5 * pause_p[i]):
                pause_until[i] = now + goal_rng.uniform(0.8, 3.5)
            goal[i] = new_goal(i, f)
            deadline[i] = max(now, pause_until[i]) + goal_rng.uniform(1.0, 3.0)  # re-plan every few seconds
        to_goal = goal - pos
        dist = np.maximum(np.linalg.norm(to_goal, axis=1), 1e-9)
        walking = now >= pause_until
        v_des = np.where(walking[:, None], to_goal / dist[:, None] * np.minimum(v_pref, 1.5 * dist)[:, None], 0.0)
        acc = (v_des - vel) / np.where(walking, 0.45, 0.15)[:, None]  # standing agents brace themselves
        # other agents
        diff = pos[:, None, :] - pos[None, :, :]
        dd = np.where(eye, np.inf, np.linalg.norm(diff, axis=2))
        gap = dd - radius[:, None] - radius[None, :]
        v_eff = np.where(walking, v_pref, 0.1 * v_pref)  # the faster gives way more; standing agents hardly
        yield_w = 2 * v_eff[:, None] / (v_eff[:, None] + v_eff[None, :])
        mag = np.minimum(5.0 * np.exp(-gap / 0.08), 40.0) * yield_w
        push = np.sum((mag / np.maximum(dd, 1e-9))[..., None] * diff, axis=1)
        side = np.where(walking, 0.6, 0.0)[:, None]  # walkers also sidestep (to the left), so they pass
        acc += push + side * np.stack([-push[:, 1], push[:, 0]], -1)
        # hub: radial push plus a tangential one towards the goal's side, so agents walk around it
        r = np.maximum(np.linalg.norm(pos, axis=1), 1e-9)
        nrm = pos / r[:, None]
        tang = np.stack([-nrm[:, 1], nrm[:, 0]], -1) * np.sign(pos[:, 0] * to_goal[:, 1] - pos[:, 1] * to_goal[:, 0]
                                                               + 1e-12)[:, None]
        mag = np.minimum(6.0 * np.exp(-(r - HUB_RADIUS - radius) / 0.07), 40.0)
        acc += mag[:, None] * (nrm + 0.7 * tang)
        # camera
        dc = pos - cam_sub[step]
        dcn = np.maximum(np.linalg.norm(dc, axis=1), 1e-9)
        mag = np.minimum(8.0 * np.exp(-(dcn - CAMERA_CLEARANCE - radius) / 0.2), 40.0)
        acc += (mag / dcn)[:, None] * dc
        # walkable ellipse border (clearance measured radially, to the ellipse that bounds the agent's centre)
        inner = WALK_ELLIPSE - radius[:, None]
        rho = np.maximum(np.linalg.norm(pos / inner, axis=1), 1e-9)
        grad = pos / inner**2
        grad /= np.maximum(np.linalg.norm(grad, axis=1), 1e-9)[:, None]
        mag = np.minimum(6.0 * np.exp(-r * (1.0 / rho - 1.0) / 0.07), 40.0)
        acc -= mag[:, None] * grad
        vel += acc * h
        speed = np.linalg.norm(vel, axis=1)
        vel *= (np.minimum(speed, v_max) / np.maximum(speed, 1e-9))[:, None]
        before = pos
        pos = pos + vel * h
        # hard limits: no overlaps, bodies inside the ellipse and off the hub, never closer than 0.9 m to the camera
        diff = pos[:, None, :] - pos[None, :, :]
        dd = np.where(eye, np.inf, np.linalg.norm(diff, axis=2))
        over = np.maximum(radius[:, None] + radius[None, :] - dd, 0.0)
        pos = pos + np.sum((0.5 * yield_w * over / np.maximum(dd, 1e-9))[..., None] * diff, axis=1)
        rho = np.linalg.norm(pos / (WALK_ELLIPSE - radius[:, None]), axis=1)
        pos /= np.maximum(rho, 1.0)[:, None]
        r = np.maximum(np.linalg.norm(pos, axis=1), 1e-9)
        pos *= np.maximum(1.0, (HUB_RADIUS + radius) / r)[:, None]
        dc = pos - cam_sub[step]
        dcn = np.maximum(np.linalg.norm(dc, axis=1), 1e-9)
        pos = cam_sub[step] + dc * np.maximum(1.0, (0.9 + radius) / dcn)[:, None]
        vel = (pos - before) / h
        # heading follows the walking direction (or turns towards the goal while standing), at most 3.5 rad/s
        speed = np.linalg.norm(vel, axis=1)
        want = np.where(speed > 0.15, np.arctan2(vel[:, 1], vel[:, 0]), np.arctan2(to_goal[:, 1], to_goal[:, 0]))
        turn = np.mod(want - heading + np.pi, 2 * np.pi) - np.pi
        heading = heading + np.clip(turn, -3.5 * h, 3.5 * h)
    return out_pos, out_head, out_speed
