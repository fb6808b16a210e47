"""The cvxpy front door: compiling a problem into the standard form (checked against cvxpy's own
SCIP), the independent evaluator (checked against cvxpy's ``violation()``), the errors, and
train / solve / save / load end to end on a small problem."""

from __future__ import annotations

import json

import numpy as np
import pytest

cp = pytest.importorskip("cvxpy")

from coco_core import CoCo  # noqa: E402
from coco_core.cvx.compile import compile_problem  # noqa: E402
from coco_core.cvx.evaluate import Evaluator  # noqa: E402
from coco_core.cvx.system import CvxpySystem  # noqa: E402
from coco_core.generic.micp import solve_micp  # noqa: E402
from coco_core.solvers import ScipSettings  # noqa: E402

TIGHT = ScipSettings(gap=1e-9, time_limit=30.0)


def hybrid(n: int = 5, maximize: bool = False):
    """A double integrator with an on/off thruster: quadratic cost on an expression of a
    Parameter (an auxiliary column cvxpy adds), |x| bounds (more), a norm cone, nonneg and
    bounded Variables."""
    x0 = cp.Parameter(2, name="x0")
    ref = cp.Parameter(name="ref")
    x = cp.Variable((2, n + 1), name="x")
    u = cp.Variable(n, name="u")
    d = cp.Variable(n, boolean=True, name="d")
    s = cp.Variable(n, nonneg=True, name="slack")
    w = cp.Variable(2, bounds=[-3, 3], name="w")
    A = np.array([[1.0, 0.1], [0.0, 1.0]])
    Bu = np.array([[0.0], [0.1]])
    cons = [
        x[:, 0] == x0,
        x[:, 1:] == A @ x[:, :-1] + Bu @ cp.reshape(u, (1, n), order="F"),
        cp.abs(u) <= 2 * d,
        cp.abs(x) <= 4,
        x[0, 1:] - ref <= s,
        cp.norm(x[:, -1] - w) <= 1.5,
    ]
    cost = cp.sum_squares(x[0] - ref) + 0.1 * cp.sum_squares(u) + 0.5 * cp.sum(d) + 2 * cp.sum(s)
    obj = cp.Maximize(-cost) if maximize else cp.Minimize(cost)
    return cp.Problem(obj, cons), (x0, ref)


def cvxpy_optimum(problem, values: dict) -> float:
    for p in problem.parameters():
        p.value = np.asarray(values[p.name()], float)
    problem.solve(solver=cp.SCIP, scip_params={"limits/gap": 1e-9})
    return problem.value


@pytest.mark.parametrize("maximize", [False, True])
def test_the_standard_form_has_cvxpys_optimum(maximize):
    problem, _ = hybrid(maximize=maximize)
    system = CvxpySystem(problem)
    rng = np.random.default_rng(4)
    solved = 0
    for _ in range(6):
        theta = {"x0": rng.uniform(-1.5, 1.5, 2), "ref": np.array(rng.uniform(-1, 1))}
        th = system.check_theta(theta)
        ours = solve_micp(system, th, TIGHT)
        theirs = cvxpy_optimum(problem, theta)
        if ours.status == "infeasible":
            assert problem.status == "infeasible"
            continue
        assert ours.status == "optimal"
        solved += 1
        v = system.verify(th, ours.z, ours.y)
        assert v.ok, v.reason
        value = system.cost(th, ours.z, ours.y)
        assert value == pytest.approx(theirs, rel=1e-6, abs=1e-7)
        # the standard form's own objective is the user's (up to the sign of a Maximize)
        assert (-1 if maximize else 1) * ours.cost == pytest.approx(value, rel=1e-7, abs=1e-7)
    assert solved >= 3


def test_the_presolve_removes_cvxpys_auxiliary_columns():
    from coco_core.systems.cartpole.cvxpy_model import cartpole_problem
    from coco_core.systems.cartpole.system import CartPole

    mine, hand = CvxpySystem(cartpole_problem()).form, CartPole().form
    assert (mine.n_z, mine.n_y, mine.n_eq, mine.n_in) == (hand.n_z, hand.n_y, hand.n_eq, hand.n_in)


def test_the_cartpole_restated_has_the_hand_written_optimum():
    from coco_core.systems.cartpole.cvxpy_model import cartpole_problem
    from coco_core.systems.cartpole.system import CartPole

    hand, mine = CartPole(), CvxpySystem(cartpole_problem())
    x0s = [np.array([0.1, 0.05, 0.3, -0.2]), np.array([-0.3, -0.1, 0.5, 0.4]), np.zeros(4)]
    for x0 in x0s:
        a = solve_micp(hand, hand.check_theta({"x0": x0}), ScipSettings(gap=1e-5, time_limit=20.0))
        b = solve_micp(mine, mine.check_theta({"x0": x0}), ScipSettings(gap=1e-5, time_limit=20.0))
        assert a.status == b.status == "optimal"
        assert b.cost == pytest.approx(a.cost, rel=2e-5)  # both within SCIP's gap of the optimum
        assert mine.verify({"x0": x0}, b.z, b.y).ok
        assert hand.verify(hand.check_theta({"x0": x0}), b.z, b.y).ok  # the same point, the same physics


def test_the_evaluator_agrees_with_cvxpys_violation():
    problem, (x0, ref) = hybrid()
    ev = Evaluator(problem)
    rng = np.random.default_rng(0)
    for _ in range(5):
        values = {v.name(): rng.normal(size=v.shape) for v in problem.variables()}
        values["d"] = rng.integers(0, 2, size=5).astype(float)
        values["slack"] = np.abs(values["slack"])
        values["w"] = np.clip(values["w"], -3, 3)
        params = {"x0": rng.normal(size=2), "ref": np.array(rng.normal())}
        for v in problem.variables():
            v.value = values[v.name()]
        x0.value, ref.value = params["x0"], params["ref"]
        vals = ev.run(values, params)
        want = np.array([float(np.max(c.violation())) for c in problem.constraints])
        np.testing.assert_allclose(ev.violations(vals), want, rtol=1e-12, atol=1e-12)
        assert ev.objective(vals) == pytest.approx(problem.objective.value, rel=1e-12)


def test_the_verifier_rejects_a_perturbed_point():
    problem, _ = hybrid()
    system = CvxpySystem(problem)
    th = system.check_theta({"x0": [0.5, -0.2], "ref": 0.3})
    r = solve_micp(system, th, TIGHT)
    assert system.verify(th, r.z, r.y).ok
    z = r.z.copy()
    z[0] += 1e-3  # the start state, held by an equality
    v = system.verify(th, z, r.y)
    assert not v.ok and "constraint" in v.reason
    y = r.y.astype(float).copy()
    y[0] = 0.5
    assert not system.verify(th, r.z, y).ok


def _bad(make, match):
    with pytest.raises(ValueError, match=match):
        CoCo(make())


def test_what_the_standard_form_cannot_take_is_a_clear_error():
    x = cp.Variable(3, name="x")
    b = cp.Variable(3, boolean=True, name="b")
    p = cp.Parameter(3, name="p")
    q = cp.Parameter(name="q")
    _bad(lambda: cp.Problem(cp.Minimize(cp.sum(x)), [x >= cp.Parameter(3), x <= b]), "no name")
    _bad(lambda: cp.Problem(cp.Minimize(cp.sum(x) + cp.sum(b)), [cp.multiply(p, x) <= 1, x >= -1]), "multiplies a variable")
    _bad(lambda: cp.Problem(cp.Minimize(cp.sum(b)), [x == q * p, x <= b]), "not DPP")
    _bad(lambda: cp.Problem(cp.Minimize(cp.sum(x)), [x >= p, x <= cp.Variable(3, integer=True)]), "integer")
    _bad(lambda: cp.Problem(cp.Minimize(cp.sum(b)), [cp.square(x) >= p, x <= b]), "not convex")
    _bad(lambda: cp.Problem(cp.Minimize(cp.sum(x)), [x >= p]), "no boolean")
    _bad(lambda: cp.Problem(cp.Minimize(p @ b + cp.sum(x)), [x >= -1, x <= b]), "cost of a binary depends")
    _bad(lambda: cp.Problem(cp.Minimize(cp.sum(x)), [x >= p, x <= b, x >= cp.Parameter(3, name="p")]), "unique")
    with pytest.raises(ValueError, match="cvxpy.Problem"):
        CoCo("minimise x")
    # a parameter in a matrix entry is named with its constraint
    with pytest.raises(ValueError, match=r"'p'.*constraint"):
        CoCo(cp.Problem(cp.Minimize(cp.sum(b)), [cp.multiply(p, x) <= 1, x >= 0, x <= b]))


@pytest.fixture(scope="module")
def trained(tmp_path_factory):
    problem, _ = hybrid(n=4)
    coco = CoCo(problem)
    rng = np.random.default_rng(1)
    thetas = [{"x0": rng.uniform(-1.5, 1.5, 2), "ref": float(rng.uniform(-1, 1))} for _ in range(60)]
    thetas.append({"x0": [30.0, 0.0], "ref": 0.0})  # infeasible: |x| <= 4
    data = tmp_path_factory.mktemp("cvx") / "data"
    report = coco.train(thetas, data=data, minutes=0.05, progress=False)
    return coco, problem, thetas, data, report


def test_train_labels_skips_and_reports(trained):
    coco, problem, thetas, data, report = trained
    assert report["n_thetas"] == len(thetas)
    assert report["n_infeasible"] >= 1
    assert report["n_optimal"] + report["n_skipped"] == len(thetas)
    assert report["n_strategies"] >= 1
    manifest = json.loads((data / "manifest.json").read_text())
    assert manifest["splits"]["train"]["complete"] is False or manifest["splits"]["train"]["n_optimal"] >= 1
    # a rerun with the same θ resumes from the store: nothing is solved again
    before = (data / "manifest.json").read_text()
    again = CoCo(problem).train(thetas, data=data, minutes=0.05, progress=False)
    assert again["n_optimal"] == report["n_optimal"]
    assert (data / "manifest.json").read_text() == before


def test_solve_returns_a_verified_point_and_cvxpys_value(trained):
    coco, problem, thetas, _, _ = trained
    res = coco.solve(thetas[0])
    assert res.status == "feasible"
    assert set(res.variables) == {v.name() for v in problem.variables()}
    for v in problem.variables():  # the answer is left in the Variables
        np.testing.assert_array_equal(v.value, res.variables[v.name()])
    assert res.value == pytest.approx(problem.objective.value, rel=1e-12)
    assert max(float(np.max(c.violation())) for c in problem.constraints) <= 1e-5
    assert res.time_s > 0 and res.n_solves >= 1
    opt = cvxpy_optimum(problem, thetas[0])
    assert res.value >= opt - 1e-6 * max(1.0, abs(opt))


def test_solve_refuses_bad_theta(trained):
    coco = trained[0]
    for bad, match in (
        ({"x0": [0.1, 0.2]}, "missing parameter 'ref'"),
        ({"x0": [0.1], "ref": 0.0}, "shape"),
        ({"x0": [np.nan, 0.0], "ref": 0.0}, "NaN"),
        ({"x0": [0.1, 0.2], "ref": 0.0, "zz": 1}, "unknown"),
        ([0.1, 0.2], "dict"),
    ):
        with pytest.raises(ValueError, match=match):
            coco.solve(bad)
    with pytest.raises(ValueError, match="budget"):
        coco.solve({"x0": [0.1, 0.2], "ref": 0.0}, budget=-1)


def test_save_load_and_a_dataframe(trained, tmp_path):
    import pandas as pd

    coco, problem, thetas, _, _ = trained
    coco.save(tmp_path / "m")
    again = CoCo.load(tmp_path / "m", problem)
    a, b = coco.solve(thetas[3]), again.solve(thetas[3])
    assert a.status == b.status and a.value == b.value
    other, _ = hybrid(n=5)
    with pytest.raises(ValueError, match="another problem"):
        CoCo.load(tmp_path / "m", other)
    with pytest.raises(ValueError, match="no CoCo model"):
        CoCo.load(tmp_path / "nothing", problem)
    df = pd.DataFrame({"x0": [np.array([0.1, 0.2]), np.array([0.0, -0.3])], "ref": [0.0, 0.1]})
    assert len(CoCo(problem)._thetas(df)) == 2
    with pytest.raises(ValueError, match="one column per Parameter"):
        CoCo(problem)._thetas(df.rename(columns={"ref": "r"}))
    with pytest.raises(ValueError, match="θ number 1"):
        CoCo(problem)._thetas([thetas[0], {"x0": [1, 2, 3], "ref": 0.0}])
    with pytest.raises(ValueError, match="train"):
        CoCo(problem).solve(thetas[0])


def test_the_cli_solves_a_problem_from_a_file(trained, tmp_path):
    from coco_core.__main__ import main

    coco, problem, thetas, _, _ = trained
    coco.save(tmp_path / "model")
    mod = tmp_path / "mine.py"
    mod.write_text("from tests.test_cvx import hybrid\nproblem, _ = hybrid(n=4)\n")
    lines = [json.dumps({"x0": list(map(float, thetas[i]["x0"])), "ref": thetas[i]["ref"]}) for i in (0, 1)]
    lines.insert(1, json.dumps({"x0": [0.1], "ref": 0.0}))
    (tmp_path / "in.jsonl").write_text("\n".join(lines) + "\n")
    args = ["solve", "--scenes", str(tmp_path / "in.jsonl"), "--out", str(tmp_path / "out.jsonl")]
    assert main(args + ["--system", f"{mod}:problem", "--model", str(tmp_path / "model")]) == 0
    out = [json.loads(x) for x in (tmp_path / "out.jsonl").read_text().splitlines()]
    assert [o["status"] for o in out] == ["feasible", "error", "feasible"]
    assert "x0" in out[1]["error"] and set(out[0]) >= {"cost", "x", "u", "d", "slack", "w", "time_s", "n_solves"}
    assert out[0]["cost"] == pytest.approx(coco.solve(thetas[0]).value, rel=1e-9)
    # the errors name what to fix, before anything is solved
    assert main(args + ["--system", f"{mod}:problem"]) == 2  # no --model
    assert main(args + ["--system", f"{mod}:nothing", "--model", str(tmp_path / "model")]) == 2
    assert main(args + ["--system", "nofile.py:problem"]) == 2


def test_a_dask_cluster_labels_what_one_process_labels(tmp_path):
    import pandas as pd
    from distributed import LocalCluster

    problem, _ = hybrid(n=3)
    rng = np.random.default_rng(7)
    thetas = [{"x0": rng.uniform(-1.5, 1.5, 2), "ref": float(rng.uniform(-1, 1))} for _ in range(12)]
    CoCo(problem).train(thetas, data=tmp_path / "one", minutes=0.02, progress=False)
    with LocalCluster(n_workers=1, threads_per_worker=1, processes=True, dashboard_address=None) as cluster:
        CoCo(problem).train(
            thetas, data=tmp_path / "dask", scheduler=cluster.scheduler_address, minutes=0.02, progress=False
        )
    a, b = (pd.read_parquet(tmp_path / d / "train-0000.parquet") for d in ("one", "dask"))
    assert (a.status == b.status).all() and np.allclose(a.cost.fillna(0), b.cost.fillna(0), rtol=1e-12)


def test_a_parameters_attributes_are_checked():
    x = cp.Variable(2, name="x")
    b = cp.Variable(2, boolean=True, name="b")
    cap = cp.Parameter(2, nonneg=True, name="cap")
    coco = CoCo(cp.Problem(cp.Minimize(cp.sum(x) - cp.sum(b)), [x >= -cap, x <= 3 * b]))
    assert coco.check_theta({"cap": [1.0, 2.0]})["cap"].tolist() == [1.0, 2.0]
    with pytest.raises(ValueError, match="cap.*attributes"):
        coco.check_theta({"cap": [-1.0, 2.0]})
