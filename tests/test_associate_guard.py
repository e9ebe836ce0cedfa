"""The refinement's static guard: a refined transform that pulls the shared frame's still pixels off is refused."""

from __future__ import annotations

import numpy as np

from stages.associate import AssociateStage
from stages.geometry.refine import Refinement
from stages.geometry.sim3 import Sim3


def test_static_guard_refuses_a_refinement_that_moves_the_still_world():
    rng = np.random.default_rng(0)
    still = rng.uniform(-2, 2, (500, 3)) + [0, 0, 6]
    S_static = Sim3.identity()
    noisy_b = still + 0.001 * rng.normal(size=still.shape)
    off = Sim3.from_quat(1.0, np.array([0, 0, 0, 1.0]), np.array([0.2, 0.0, 0.0]))  # 20 cm off
    r = Refinement(off, True, "refined", 100, 2, 0.1, 0.05)
    kept = AssociateStage._static_guard(r, S_static, still, noisy_b, np.zeros(0, int), 6.0, 0.2)
    assert not kept.used and kept.S_a_b.allclose(S_static) and "still pixels moved" in kept.reason
    near = Refinement(Sim3.from_quat(1.0, np.array([0, 0, 0, 1.0]), np.array([1e-4, 0, 0])), True, "refined",
                      100, 2, 0.1, 0.05)
    assert AssociateStage._static_guard(near, S_static, still, noisy_b, np.zeros(0, int), 6.0, 0.2).used
    # moving pixels are not still: excluding the displaced ones lets the same transform pass
    moved_b = noisy_b.copy()
    moved_b[:400] += 0.5
    assert AssociateStage._static_guard(near, S_static, still, moved_b, np.arange(400), 6.0, 0.2).used


def test_fingerprint_hashes_only_what_changes_results():
    from stages.associate import ICP_PARAMS, SHARED_FRAME_ONLY, TRACKLETS_ONLY, AssociateParams

    fields = set(AssociateParams.model_fields)
    assert set(ICP_PARAMS) | set(SHARED_FRAME_ONLY) | set(TRACKLETS_ONLY) <= fields
    base = AssociateParams()                                                       # method shared-frame
    assert AssociateParams(gate_rel=0.05, compensate=True).hashed() == base.hashed()  # the other method's
    assert AssociateParams(shared_gate_rel=0.05).hashed() != base.hashed()
    assert AssociateParams(max_dir_deg=20.0).hashed() != base.hashed()             # both methods read it
    old = AssociateParams(method="tracklets")
    assert AssociateParams(method="tracklets", shared_gate_rel=0.05).hashed() == old.hashed()
    assert AssociateParams(method="tracklets", search_rel=0.3).hashed() == old.hashed()  # ICP off: not hashed
    on = AssociateParams(method="tracklets", compensate=True)
    assert AssociateParams(method="tracklets", compensate=True, search_rel=0.3).hashed() != on.hashed()
    assert AssociateParams(method="tracklets", gate_rel=0.05).hashed() != old.hashed()
    assert AssociateParams(enabled=False, gate_rel=0.05).hashed() == AssociateParams(enabled=False).hashed()
