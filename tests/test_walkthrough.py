"""Notebook 00's walkthrough: the unrolled online loop gives the solver's answer, and the
strategy it reads off SCIP's optimum is consistent (an enforced face is never crossed)."""

from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import numpy as np  # noqa: E402
import pytest  # noqa: E402

from coco_core.systems.free_flyer import walkthrough  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]


@pytest.fixture(scope="module")
def committed():
    from coco_core.learn.checkpoint import load_predictor
    from coco_core.systems.free_flyer.data import load_dataset

    return load_predictor(ROOT / "models/paper/coco.pt"), load_dataset(ROOT / "data/paper", "test")


def test_the_trace_is_the_solvers_answer_and_the_strategy_is_consistent(committed):
    predictor, test = committed
    i = walkthrough.pick(predictor, test)
    t = walkthrough.trace(predictor, test, i)
    assert len(t.candidates) >= 2 and t.candidates[0] is not t.answer  # the rule of pick
    assert t.answer is t.candidates[-1] and t.answer.verdict == "feasible"
    assert np.isclose(t.answer.cost, t.solver_cost, rtol=1e-9)
    assert abs(t.answer.cost - t.scip_cost) <= 1e-6 * t.scip_cost
    assert not (t.held & t.violated).any()  # SCIP's enforced faces hold at its optimum
    assert (t.tight <= t.held).all() and t.tight.any()
    assert np.allclose(t.probs.sum(axis=1), 1.0, atol=1e-4)
    for c in t.candidates:
        assert len(c.ranks) == t.scene.n_obstacles and min(c.ranks) >= 0
    for fig, alt in (walkthrough.figure_strategy(t), walkthrough.figure_ranked(t)):
        assert len(alt.split()) > 10
        fig.clf()


def test_the_trace_refuses_a_problem_scip_cannot_solve(committed, monkeypatch):
    predictor, test = committed
    from coco_core.solvers import Solution

    monkeypatch.setattr(walkthrough, "solve_micp", lambda config, scene: Solution("infeasible"))
    with pytest.raises(ValueError, match="infeasible"):
        walkthrough.trace(predictor, test, 0)
