"""Params and per-chunk state of the ``rgbd-flow`` predictor (:mod:`stages.predictors.rgbd_flow`, which
describes the method and its steps; its ego-motion is :mod:`stages.predictors.rgbd_motion`)."""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Literal

import numpy as np
from pydantic import Field, model_validator

from pipeline.params import StageParams


class RgbdFlowParams(StageParams):
    """Params of the ``rgbd-flow`` predictor (the method: :mod:`stages.predictors.rgbd_flow`)."""

    work_max_side: int | None = Field(320, ge=16)
    """Working resolution: the longest image side (px) flow, window solve and tracks run at; None: the log's.
    A larger log is downsampled to it (area-averaged images, block-averaged depth, scaled intrinsics) while the
    point maps and confidences stay at the log's resolution, lifted from its depth with its intrinsics
    (:mod:`stages.predictors.rgbd_flow`, step 0); the pixel-valued params below (thresholds, blur, normal
    stencil) are working pixels.
    320 is the size the method was tuned at: on 640x480 7-Scenes frames it predicts ~2.6x faster than None
    (benchmarks/bench_rgbd_flow.py --log) at the same ATE; smaller sizes save little more there, as the
    log-resolution maps then dominate."""
    dis_preset: Literal["ultrafast", "fast", "medium"] = "medium"
    """OpenCV DIS optical-flow preset (per 320x240 flow on 2 cores: medium ~5 ms, fast ~1.5 ms; fast loses
    accuracy on small images and large motions)."""
    fb_threshold_px: float = Field(1.0, gt=0)
    """Forward-backward consistency threshold in pixels: a flow vector is kept when |F(x) + B(x + F(x))| <
    fb_threshold_px + fb_threshold_rel |F(x)| (per step)."""
    fb_threshold_rel: float = Field(0.05, ge=0)
    """Part of the forward-backward threshold proportional to the flow magnitude (large motions are less exact)."""
    min_depth_m: float = Field(0.1, ge=0)
    """Depth below this (metres) is treated as invalid (sensor noise / no return) and filled."""
    max_depth_m: float = Field(80.0, gt=0)
    """Depth beyond this (metres) is unreliable: not used for ego-motion, clamped here, low confidence."""
    edge_threshold_rel: float = Field(0.05, gt=0)
    """Relative depth jump to a 4-neighbour that marks a depth discontinuity (mixed / flying pixels)."""
    ransac_samples: int = Field(2000, ge=10)
    """Matches subsampled per consecutive frame pair for the ego-motion RANSAC and its Kabsch re-solve.
    The window solve's static test runs the same RANSAC on its window_samples tracks."""
    ransac_iterations: int = Field(128, ge=1)
    """3-point rigid-motion hypotheses per consecutive frame pair."""
    ransac_threshold_rel: float = Field(0.01, gt=0)
    """RANSAC inlier threshold on the 3D residual after the camera motion, relative to the point's depth."""
    ransac_score_points: int = Field(500, ge=10)
    """Matches each RANSAC hypothesis is scored on (a fixed random subset of the subsample; speed)."""
    refine_iterations: int = Field(3, ge=1)
    """Depth-weighted Kabsch re-solves on the RANSAC inliers (re-selecting the inliers after each)."""
    icp_iterations: int = Field(3, ge=0)
    """Gauss-Newton iterations of the ICP + flow (+ photometric) refinement per window edge or frame pair.
    0: flow only, possible only without a window solve."""
    icp_samples: int = Field(3000, ge=10)
    """Static (RANSAC-consistent) pixels subsampled per frame pair for the refinement without a window solve.
    Only with window_gaps=(); the window solve refines its edges on window_samples pixels."""
    icp_sigma_rel: float = Field(0.002, gt=0)
    """Expected point-to-plane residual of the depth, relative to depth (sensor noise)."""
    icp_assoc_rel: float = Field(0.05, gt=0)
    """Projective ICP associations farther than this (relative to depth) from the target plane are dropped."""
    flow_sigma_px: float = Field(3.0, gt=0)
    """Expected flow error in pixels: weight of the flow matches against the geometric term."""
    flow_sigma_rel: float = Field(0.2, ge=0)
    """Part of the expected flow error proportional to the flow magnitude (large flows are less exact)."""
    normal_step_px: int = Field(2, ge=1)
    """Half-width in pixels of the central differences that give the ICP target normals (wider = less noisy)."""
    huber_k: float = Field(2.0, gt=0)
    """Huber kernel threshold of the refinement, in sigmas."""
    min_matches: int = Field(30, ge=3)
    """Fewer valid matches (or RANSAC inliers) than this: keep the previous step's motion (or identity).
    In the window solve: drop the edge (or leave the frame's samples untested)."""
    window_gaps: tuple[int, ...] = (1, 4, 8)
    """Frame gaps g of the window solve's pose-graph edges (a, a + g); (): chained frame-to-frame motion only.
    Each edge is measured on static tracked pixels and refined like a consecutive pair, then all are solved
    jointly. Must contain 1 when not empty."""
    static_baseline: int = Field(8, ge=1)
    """Longest baseline (frames) of the window solve's static test (RANSAC on each frame's tracked samples).
    Tracked forward, or backward where the chunk ends sooner. Moving objects drift ~ baseline x their per-frame
    motion away from the rigid motion, so a longer baseline separates slow movers better; tracks must survive
    it (static_min_tracked)."""
    static_min_tracked: float = Field(0.5, ge=0, le=1)
    """Fraction of a frame's samples still tracked that the static test's baseline must keep (else shorter).
    The test uses the longest baseline (up to static_baseline) at which at least this fraction is tracked with
    valid depth (fast forward motion loses long tracks); none: the samples stay untested (only the edges' own
    inlier test)."""
    window_samples: int = Field(2000, ge=10, le=32000)
    """Pixels per frame sampled and tracked (sparse) for the window solve's static test and edges (at most
    32000: OpenCV's remap takes maps narrower than 32767)."""
    window_iterations: int = Field(3, ge=1)
    """Gauss-Newton iterations of the window solve's pose graph."""
    photo_sigma: float = Field(2.0, ge=0)
    """Expected photometric residual (grey levels of the blurred images) in the window edges; 0: no such term."""
    photo_blur_px: float = Field(1.0, ge=0)
    """Gaussian blur (sigma, px) of the grey images of the photometric term.
    Less aliasing, and bilinear sampling of a blurred image no longer pulls sub-pixel motions towards whole
    pixels."""
    track_jump_rel: float = Field(0.1, gt=0)
    """A track dies when the depth at its new position differs from its previous point's depth in the new
    camera by more than this (relative; occlusion boundaries). Must exceed a moving object's per-frame motion."""
    dynamic_baseline: int = Field(3, ge=1)
    """Frames between a source frame and the target its 3D residual (dynamic test) is measured at."""
    dynamic_threshold_rel: float = Field(0.02, gt=0)
    """3D residual after the ego-motion, relative to depth, above which a pixel is flagged dynamic."""
    static_snap_rel: float = Field(0.02, ge=0)
    """A tracked point P_i(t) whose 3D residual after the ego-motion at t (measured as the dynamic test's) is
    below this, relative to depth, and whose pixel is not flagged dynamic, is consistent with a static point: it
    stays at P_i(i), free of the flow and depth noise at t and of camera t's pose error. The default is the
    same value as dynamic_threshold_rel's; 0: off."""
    static_hold_tested: bool = True
    """A pixel that the dynamic test measured as static is held at any residual within the baseline it was
    measured at (dynamic_baseline frames, or one where its longer track was lost): the test measured it there, and
    a fixed limit on a residual near it would hold the pixel at some targets and not at others, a track that
    flickers between P_i(i) and a noisy point. false: the residual limit alone at every baseline."""
    untested_fallback: bool = True
    """A tracked point that is not held, on a pixel the dynamic test could not measure (a depth edge at the source
    or at the test's end, no usable source depth), is treated as lost: P_i(t) = P_i(i) at conf_lost. Its motion
    was never checked against the ego-motion, and on a depth edge its tracked depth is a mixed or another
    surface's. false: its tracked point."""
    seed: int = 0
    """Seed of the RANSAC subsample and hypotheses (combined with the chunk index)."""
    conf_base: float = 3.0
    """Log-confidence x of a well-measured static point (C = 1 + exp(x))."""
    conf_fb_scale: float = Field(1.0, ge=0)
    """Log-confidence lost per unit of forward-backward error (in threshold units) accumulated along the track."""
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
    def _consistent(self) -> "RgbdFlowParams":
        if not self.min_depth_m < self.max_depth_m:
            raise ValueError(f"min_depth_m ({self.min_depth_m}) must be < max_depth_m ({self.max_depth_m})")
        if self.window_gaps and (1 not in self.window_gaps or min(self.window_gaps) < 1):
            raise ValueError(f"window_gaps {self.window_gaps} must be positive and contain 1 (or be empty)")
        if self.window_gaps and self.icp_iterations < 1:
            raise ValueError("the window solve (window_gaps) needs icp_iterations >= 1 (its edges' information)")
        return self


@dataclass
class RgbdFlowState:
    """Per-chunk intermediate results of :meth:`RgbdFlowPredictor.analyse` (local frame indices j = 0..S-1).

    Maps are at the working resolution (h, w) (``work_max_side``; the log's when it is no larger), in the
    pixels of ``K``; the predicted point maps and confidences are at the log's."""

    T_chunk_cam: np.ndarray                  # (S, 4, 4) camera-to-chunk, metric
    grey: np.ndarray                         # (S, H, W) uint8 grey images
    depth: np.ndarray                        # (S, H, W) float32 depth used for lifting (filled / clamped)
    depth_ok: np.ndarray                     # (S, H, W) bool: measured depth inside [min_depth_m, max_depth_m]
    edge: np.ndarray                         # (S, H, W) bool: depth discontinuity
    cams: np.ndarray                         # (S, 3, H, W) float32 camera-frame points of ``depth`` (planes)
    normals: np.ndarray                      # (S, 3, H, W) float32 unit normals facing the camera (0: undefined)
    K: np.ndarray                            # (S, 3, 3) intrinsics of these maps' pixels
    fwd: list[np.ndarray] = field(default_factory=list)  # S-1 (H, W, 3): [dx, dy, fb error / threshold] of F_j
    bwd: list[np.ndarray] = field(default_factory=list)  # S-1 (H, W, 3): the same for B_j (j+1 -> j)
    matches: np.ndarray | None = None        # (S-1,) consistent 3D-3D matches per step
    inliers: np.ndarray | None = None        # (S-1,) RANSAC inliers per step (0: motion not estimated)
    dynamic: np.ndarray | None = None        # (S, H, W) bool: dynamic flag per source frame
    residual: np.ndarray | None = None       # (S, H, W) float32 relative 3D residual (0 where unknown)
    testable: np.ndarray | None = None       # (S, H, W) bool: usable, and off depth edges at the dynamic test's
    #                                          end where its track survived
    test_baseline: np.ndarray | None = None  # (S, H, W) int16 frames the dynamic test measured the pixel over (0: not)
    chained: np.ndarray | None = None        # (S, 4, 4) the frame-to-frame chain before the window solve
    static_pixels: list[np.ndarray] = field(default_factory=list)  # S (m,) flat indices of the window solve's
    #                                                                 samples that passed its static test
    #                                                                 (all samples where it could not run)
    window_edges: list[tuple[int, int]] = field(default_factory=list)  # measured window-solve edges (a, b)
