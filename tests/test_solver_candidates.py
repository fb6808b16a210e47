"""The solvers measured against Clarabel (bench pinned-candidates) agree with the pinned solve
where they give a verdict: the same optimum on feasible candidates, never "solved" on an
infeasible one."""

import numpy as np
import pytest

from coco_core import native
from coco_core.systems.free_flyer import solver_candidates as sc
from coco_core.systems.free_flyer.config import FreeFlyerConfig
from coco_core.systems.free_flyer.pinned import PinnedProblem
from tests.oracles import tiny_scene


def _candidates(terminal):
    cfg = FreeFlyerConfig(n_steps=4, n_obstacles=3, terminal=terminal)
    ref = PinnedProblem(cfg, 3, screen=False)
    rng = np.random.default_rng(11)
    out = []
    for _ in range(40):
        scene = tiny_scene(rng, cfg, n_boxes=3)
        y = np.ones((3, cfg.n_steps, 4))
        y[rng.random(y.shape) < 0.15] = 0
        ref.load(scene)
        sol = ref.solve(y)
        if "screened" not in sol.info:
            out.append((sol, ref._cond.g.copy(), ref._cond.b.copy(), ref._cond.const))
    return ref, out


@pytest.mark.parametrize("terminal", ["free", "rest"])
@pytest.mark.parametrize("make", ["clarabel", "qoco", "qocogen"])
def test_candidate_agrees_with_pinned(make, terminal, tmp_path):
    if make == "qocogen" and native.compiler() is None:
        pytest.skip("no C compiler")
    ref, cases = _candidates(terminal)
    cand = {
        "clarabel": lambda: sc.ClarabelCandidate(ref),
        "qoco": lambda: sc.QocoCandidate(ref),
        "qocogen": lambda: sc.QocogenCandidate(ref, root=tmp_path),
    }[make]()
    H = ref._cond.H
    verdicts = set()
    for sol, g, h, const in cases:
        verdict, u = cand.solve(g, h)
        verdicts.add((sol.status, verdict))
        if sol.optimal and verdict == sc.SOLVED:
            cost = const + g @ u + 0.5 * u @ (H @ u)
            assert abs(cost - sol.cost) <= 1e-6 * max(1.0, abs(sol.cost))
        else:
            assert not (verdict == sc.SOLVED and not sol.optimal), "solved an infeasible candidate"
    assert ("optimal", sc.SOLVED) in verdicts and any(s == "infeasible" for s, _ in verdicts)
    if make == "clarabel":  # Clarabel certifies infeasibility; the QOCO solvers do not
        assert all((s == "optimal") == (v == sc.SOLVED) for s, v in verdicts)
