"""The cart-pole's reach screen (a pinned problem proved infeasible without Clarabel) and the
fast rounding: the screen never rejects a candidate whose pinned solve verifies, the compiled
and numpy screens agree, and CoCo+'s answers are the same with and without it."""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np
import pytest

from coco_core import native
from coco_core.generic.pinned import PinnedProblem, Relaxation
from coco_core.online.solver import OnlineSolver, settings_for
from coco_core.systems.cartpole import CartPole
from coco_core.systems.cartpole.screen import ReachScreen
from coco_core.systems.cartpole.verify import penetration
from tests.system_oracles import cartpole_pairs

ROOT = Path(__file__).resolve().parents[1]
COCO_PLUS = ROOT / "models/cartpole/coco_plus.npz"
TEST_DATA = ROOT / "data/cartpole"


def _candidates(system: CartPole, n_theta: int, seed: int):
    return cartpole_pairs(system, n_theta, seed, flips=6, sparse=False)


def test_reach_screen_never_rejects_a_verified_candidate():
    system = CartPole()
    plain = PinnedProblem(system, certify=False)
    screen = ReachScreen(system.config)
    n_ok = n_infeasible = n_rejected = 0
    for theta, y in _candidates(system, 160, seed=41):
        code = screen(theta["x0"], y)
        assert code == screen.reference(theta["x0"], y)
        plain.load(theta)
        r = plain.solve(y)
        ok = r.status == "optimal" and system.verify(theta, r.z, y).ok
        n_ok += ok
        n_infeasible += r.status == "infeasible"
        if code >= 0:
            n_rejected += 1
            assert not ok, f"the screen rejected a verified candidate: {screen.reason(code)}"
            assert r.status != "optimal", screen.reason(code)
    assert n_ok > 30 and n_infeasible > 100
    assert n_rejected > 0.7 * n_infeasible  # it proves most infeasible candidates


def test_pinned_problem_answers_infeasible_for_a_screened_candidate():
    system = CartPole()
    screen = ReachScreen(system.config)
    pinned, plain = PinnedProblem(system), PinnedProblem(system, certify=False)
    seen = 0
    for theta, y in _candidates(system, 40, seed=43):
        for p in (pinned, plain):
            p.load(theta)
        a, b = pinned.solve(y), plain.solve(y)
        if screen(theta["x0"], y) >= 0:
            seen += 1
            assert a.status == "infeasible" and "screened" in a.info and b.status != "optimal"
        else:
            assert a.status == b.status and "screened" not in a.info
            if a.status == "optimal":
                assert a.cost == b.cost and np.array_equal(a.z, b.z)
    assert seen > 20


@pytest.mark.skipif(
    native.compiler() is None or os.environ.get("COCO_NATIVE", "1") == "0", reason="numpy path only"
)
def test_native_and_numpy_screens_agree_on_uniform_candidates():
    system = CartPole()
    screen, rng = ReachScreen(system.config), np.random.default_rng(7)
    assert screen._fn is not None
    for i in range(400):
        theta = system.check_theta(system.sample(47, i))
        y = rng.integers(0, 2, system.form.n_y).astype(np.int8)
        if i % 2:  # mostly no contact: the rows deep in the horizon get checked too
            y[rng.random(y.size) < 0.8] = 0
        assert screen(theta["x0"], y) == screen.reference(theta["x0"], y)


def _rounding_reference(system: CartPole, theta, z) -> np.ndarray:
    """The rounding as first written (verify.penetration per knot)."""
    c = system.config
    A, B = c.continuous()
    Ad, Bd = np.eye(4) + c.dt * A, c.dt * B
    _, u = system.split(z)
    x = np.asarray(theta["x0"], float)
    y = np.zeros((c.n_steps, 4), np.int8)
    for k in range(c.n_steps):
        delta, ddelta = penetration(c, x[None])
        phi = c.stiffness * delta[0] + c.damping * ddelta[0]
        pen, push = delta[0] > 0, phi > 0
        y[k, 0::2], y[k, 1::2] = pen, push
        x = Ad @ x + Bd @ np.r_[u[k, 0], np.where(pen & push, phi, 0.0)]
    return y.ravel()


def test_rounding_equals_the_reference_simulation():
    system, rng = CartPole(), np.random.default_rng(3)
    relax = Relaxation(system)
    n = 0
    for i in range(120):
        theta = system.check_theta(system.sample(53, i))
        z = relax.z if relax.solve(theta) == "optimal" else rng.normal(size=system.form.n_z)
        assert np.array_equal(system.rounding(theta, z), _rounding_reference(system, theta, z))
        n += np.any(system.rounding(theta, z))
    assert n > 10  # some simulations touch a wall


@pytest.mark.skipif(not (COCO_PLUS.exists() and (TEST_DATA / "manifest.json").exists()), reason="no CoCo+")
def test_coco_plus_answers_are_the_same_with_and_without_the_screen():
    from coco_core.generic.dataset import load_problems
    from coco_core.generic.predictors import load_ranker

    test, system = load_problems(TEST_DATA, "test")
    ranker = load_ranker(COCO_PLUS)
    inf = settings_for(ranker, system, time_budget=np.inf)
    # the full form's pinned problem (the cart-pole's own is condensed), with and without the screen
    with_screen = OnlineSolver(system, ranker, inf, pinned=PinnedProblem(system))
    without = OnlineSolver(system, ranker, inf, pinned=PinnedProblem(system, certify=False))
    # the first 150 test problems hold ones that go to the rounding (three failed solves)
    for i in range(150):
        theta = test.theta_at(i)
        a, b = with_screen.solve(theta), without.solve(theta)
        assert (a.status, a.n_solves) == (b.status, b.n_solves), i
        if a.feasible:
            assert a.cost == pytest.approx(b.cost, rel=1e-9) and np.array_equal(a.y, b.y), i
