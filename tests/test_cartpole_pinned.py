"""The cart-pole's condensed pinned solver (a QP in the cart forces) against the full standard
form's pinned problem, the physics oracle and itself: the same statuses and optima, points the
verifier accepts, and compiled and numpy condensing that build bit-identical arrays."""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np
import pytest

from coco_core import native
from coco_core.generic.pinned import PinnedProblem
from coco_core.online.solver import OnlineSolver, settings_for
from coco_core.systems.cartpole import CartPole
from coco_core.systems.cartpole.pinned import CondensedPinned
from tests.system_oracles import CartpoleModeQp, cartpole_pairs

ROOT = Path(__file__).resolve().parents[1]
COCO_PLUS = ROOT / "models/cartpole/coco_plus.npz"
TEST_DATA = ROOT / "data/cartpole"
NATIVE = native.compiler() is not None and os.environ.get("COCO_NATIVE", "1") != "0"


def _pairs(system: CartPole, n_theta: int, seed: int):
    return cartpole_pairs(system, n_theta, seed, flips=2, sparse=True)


@pytest.mark.parametrize("certify", [False, True])
def test_condensed_solves_the_full_forms_pinned_problem(certify):
    system = CartPole()
    full, cond = PinnedProblem(system, certify=certify), CondensedPinned(system, certify=certify)
    n = {"optimal": 0, "infeasible": 0, "verified": 0, "clarabel infeasible": 0}
    worst = 0.0
    for theta, y in _pairs(system, 240, seed=61):
        full.load(theta)
        cond.load(theta)
        a, b = full.solve(y), cond.solve(y)
        assert b.status == a.status, (a.info, b.info)
        assert ("screened" in b.info) == ("screened" in a.info) or not certify
        n[a.status] = n.get(a.status, 0) + 1
        if a.status == "optimal":
            worst = max(worst, abs(b.cost - a.cost) / max(1.0, abs(a.cost)))
            assert b.z.shape == (system.form.n_z,)
            ok_a, ok_b = system.verify(theta, a.z, y).ok, system.verify(theta, b.z, y).ok
            assert ok_b == ok_a
            n["verified"] += ok_b
            assert b.cost == pytest.approx(system.cost(theta, b.z, y), rel=1e-12)
        elif "screened" not in b.info:
            n["clarabel infeasible"] += b.status == "infeasible"
    assert worst < 1e-6
    assert n["optimal"] > 50 and n["verified"] > 40 and n["infeasible"] > 100, n
    if not certify:
        assert n["clarabel infeasible"] > 50, n  # Clarabel proves the condensed QP infeasible


def test_condensed_agrees_with_the_physics_oracle():
    system = CartPole()
    cond, oracle = CondensedPinned(system, certify=False), CartpoleModeQp(system.config)
    full = PinnedProblem(system, certify=False)
    picked = {"optimal": [], "infeasible": []}  # six of each, as the full form says
    for theta, y in _pairs(system, 120, seed=67):
        full.load(theta)
        got = picked.get(full.solve(y).status)
        if got is not None and len(got) < 6:
            got.append((theta, y))
    n_opt = n_inf = 0
    for theta, y in picked["optimal"] + picked["infeasible"]:
        cond.load(theta)
        r, want = cond.solve(y), oracle(theta["x0"], theta["xg"], y)
        if np.isfinite(want):
            assert r.status == "optimal"
            assert r.cost == pytest.approx(want, rel=1e-5)
            n_opt += 1
        else:
            assert r.status == "infeasible"
            n_inf += 1
    assert n_opt == 6 and n_inf == 6


def test_step_zero_modes_are_checked_on_the_start():
    system = CartPole()
    cond, full = CondensedPinned(system, certify=False), PinnedProblem(system, certify=False)
    theta = {"x0": np.array([0.0, 0.0, 0.0, 0.0]), "xg": np.zeros(4)}  # no wall touched
    y = np.zeros(system.form.n_y)
    y[2] = 1  # step 0 penetrates the right wall: δ_0 = -d < 0 says it does not
    cond.load(theta)
    full.load(theta)
    r = cond.solve(y)
    assert r.status == "infeasible" and "right wall" in r.info["screened"]
    assert full.solve(y).status != "optimal"
    assert cond.solve(np.zeros(system.form.n_y)).status == "optimal"


def test_the_cart_pole_declares_the_condensed_solver():
    system = CartPole()
    assert isinstance(system.pinned_solver(), CondensedPinned)


@pytest.mark.skipif(not NATIVE, reason="numpy path only")
def test_native_and_numpy_condensing_are_bit_identical():
    system = CartPole()
    fast, slow = CondensedPinned(system), CondensedPinned(system, use_native=False)
    assert fast._condense is not None and slow._condense is None
    rng = np.random.default_rng(71)
    codes, kept = set(), set()
    for i in range(300):
        theta = system.check_theta(system.sample(73, i))
        y = rng.integers(0, 2, system.form.n_y).astype(np.int8)
        if i % 2:
            y[rng.random(y.size) < 0.8] = 0
        if i % 3 == 0:  # step 0's bits the start's own: the condensing runs to the end
            y[:4] = system.rounding(theta, np.zeros(system.form.n_z))[:4]
        fast.load(theta)
        slow.load(theta)
        fast._work[:] = slow._work[:] = np.nan  # nothing left over from an earlier call
        code = fast.condense(y)
        assert code == slow.condense_reference(y)
        codes.add(code)
        if code < 0:
            assert np.array_equal(fast.info, slow.info), i  # the rows kept, the pool index
            kept.add(int(fast.info[0]))
            for name in ("L", "h", "Pd", "qv", "rows", "rhs", "Aq", "b"):
                a, b = getattr(fast, name), getattr(slow, name)
                assert a.tobytes() == b.tobytes(), (i, name)
        uc = rng.uniform(-2.0, 2.0, system.config.n_steps)
        (za, ca), (zb, cb) = fast.expand(y, uc), slow.expand_reference(y, uc)
        assert za.tobytes() == zb.tobytes() and ca == cb, i
    assert -1 in codes and len(codes) > 2  # both the full condensing and start rejections ran
    assert len(kept) > 5  # problems of several sizes


@pytest.mark.skipif(not NATIVE, reason="numpy path only")
def test_native_and_numpy_solvers_answer_identically():
    system = CartPole()
    fast, slow = CondensedPinned(system), CondensedPinned(system, use_native=False)
    n_opt = 0
    for theta, y in _pairs(system, 60, seed=79):
        fast.load(theta)
        slow.load(theta)
        a, b = fast.solve(y), slow.solve(y)
        assert a.status == b.status and a.info == b.info
        if a.status == "optimal":
            assert a.cost == b.cost and a.z.tobytes() == b.z.tobytes()
            n_opt += 1
    assert n_opt > 5


@pytest.mark.skipif(not NATIVE, reason="numpy path only")
def test_native_condensing_has_no_horizon_cap():
    """Beyond 64 steps the compiled condensing once returned without writing anything, and
    the stale QP (no rows, P = 0) came back as an "optimal" point: the zero-force trajectory."""
    from coco_core.systems.cartpole import CartPoleConfig

    system = CartPole(CartPoleConfig(n_steps=65))
    fast = CondensedPinned(system, certify=False)
    slow = CondensedPinned(system, certify=False, use_native=False)
    theta = {"x0": np.array([0.1, 0.0, 0.0, 0.0]), "xg": np.zeros(4)}
    y = np.zeros(system.form.n_y)
    fast.load(theta)
    slow.load(theta)
    a, b = fast.solve(y), slow.solve(y)
    assert a.status == b.status == "optimal" and a.info == b.info and a.info["rows"] > 0
    assert a.cost == b.cost and a.z.tobytes() == b.z.tobytes()


@pytest.mark.skipif(not (COCO_PLUS.exists() and (TEST_DATA / "manifest.json").exists()), reason="no CoCo+")
def test_coco_plus_answers_are_the_same_with_either_pinned_solver():
    from coco_core.generic.dataset import load_problems
    from coco_core.generic.predictors import load_ranker

    test, system = load_problems(TEST_DATA, "test")
    ranker = load_ranker(COCO_PLUS)
    settings = settings_for(ranker, system, time_budget=np.inf)
    condensed = OnlineSolver(system, ranker, settings)
    full = OnlineSolver(system, ranker, settings, pinned=PinnedProblem(system))
    assert isinstance(condensed.pinned(), CondensedPinned) and isinstance(full.pinned(), PinnedProblem)
    for i in range(150):
        theta = test.theta_at(i)
        a, b = condensed.solve(theta), full.solve(theta)
        assert (a.status, a.n_solves) == (b.status, b.n_solves), i
        if a.feasible:
            assert a.cost == pytest.approx(b.cost, rel=1e-6) and np.array_equal(a.y, b.y), i
