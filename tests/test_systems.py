"""The problem interface, the generic layer, the example system and the cart-pole."""

from __future__ import annotations

import json

import numpy as np
import pytest
import scipy.sparse as sp

from coco_core.generic.dataset import generate, load_problems
from coco_core.generic.micp import solve_micp
from coco_core.generic.pinned import PinnedProblem, Relaxation
from coco_core.generic.predictors import Knn, load_ranker, per_step_groups, train_kind
from coco_core.learn.protocols import AssignmentRanker, GroupRanker, Ranker, ranking_protocol
from coco_core.learn.train_loop import MlpTrainSettings
from coco_core.online.search import OnlineSettings
from coco_core.online.solver import OnlineSolver
from coco_core.systems import StandardForm, get_system, names, register
from coco_core.systems.cartpole import CartPoleConfig
from coco_core.systems.free_flyer.micp import ScipSettings
from tests.system_oracles import CartpoleModeQp, cartpole_brute_force, example_brute_force, example_pinned

EXACT = ScipSettings(gap=1e-8)
#: SCIP closes a convex MIQP's gap by outer approximation: at 1e-6 even the 2-step cart-pole
#: (8 binaries) ran into a 20 s limit; 1e-4 is what the datasets use
GAP4 = ScipSettings(gap=1e-4, time_limit=20)


# ---- interface and registry


def test_registry_names_and_errors():
    assert {"free_flyer", "cartpole", "example"} <= set(names())
    with pytest.raises(ValueError, match="unknown system 'nope'"):
        get_system("nope")
    get_system("example")
    with pytest.raises(ValueError, match="already registered"):
        register("example", lambda: None)


def test_standard_form_validation():
    with pytest.raises(ValueError, match="P must be symmetric"):
        StandardForm(n_z=2, n_y=0, P=np.array([[1.0, 1.0], [0.0, 1.0]]))
    with pytest.raises(ValueError, match=r"A_in must have shape \(1, 3\)"):
        StandardForm(n_z=3, n_y=1, A_in=sp.csr_matrix((1, 2)), B_in=sp.csr_matrix((1, 1)))
    with pytest.raises(ValueError, match="lb\\[0\\] = 1.0 exceeds"):
        StandardForm(n_z=1, n_y=0, lb=[1.0], ub=[0.0])


def test_sampling_is_index_deterministic():
    s = get_system("cartpole")
    a, b = s.sample(3, 17), s.sample(3, 17)
    assert np.array_equal(a["x0"], b["x0"])
    assert not np.array_equal(s.sample(3, 18)["x0"], a["x0"])
    assert not np.array_equal(s.sample(4, 17)["x0"], a["x0"])


# ---- the example system: every part of the standard form against a closed form


def test_example_scip_pinned_relaxation_match_closed_form():
    s = get_system("example")
    c = s.config
    pinned, relax = PinnedProblem(s), Relaxation(s)
    for i in range(12):
        th = s.check_theta(s.sample(0, i))
        best = example_brute_force(th["p"], c.n, c.k, c.radius, c.price)
        r = solve_micp(s, th, EXACT)
        assert r.status == "optimal" and abs(r.cost - best) < 1e-6  # no quadratic epigraph gap here
        assert s.verify(th, r.z, r.y).ok
        pinned.load(th)
        for y in ([1, 1, 0, 0], [0, 1, 0, 1], [1, 0, 0, 0]):
            p = pinned.solve(np.array(y))
            assert p.status == "optimal"
            assert abs(p.cost - example_pinned(th["p"], np.array(y), c.radius, c.price)) < 1e-6
        # three coordinates on breaks the binaries-only row: rejected without a solve
        assert pinned.solve(np.array([1, 1, 1, 0])).status == "infeasible"
        assert relax.solve(th) == "optimal"


def test_example_end_to_end(tmp_path):
    """sample -> SCIP -> dataset -> train a tiny classifier -> online solve -> verify."""
    s = get_system("example")
    generate(s, tmp_path / "d", "train", 80, seed=1, shard_size=50, progress=False)
    generate(s, tmp_path / "d", "test", 20, seed=2, shard_size=50, progress=False)
    again = generate(s, tmp_path / "d", "test", 20, seed=2, shard_size=50, progress=False)  # resumed: no-op
    assert again["complete"] and again["n_optimal"] == 20
    train_kind("coco", tmp_path / "d", tmp_path / "coco.npz", MlpTrainSettings(hidden=(16,), minutes=0.05))
    solver = OnlineSolver(s, load_ranker(tmp_path / "coco.npz"), OnlineSettings(time_budget=np.inf))
    test, _ = load_problems(tmp_path / "d", "test")
    found = found_first10 = 0
    for i in range(len(test)):
        th = test.theta_at(i)
        a = solver.solve(th)
        if a.feasible:
            found += 1
            found_first10 += i < 10
            assert s.verify(th, a.z, a.y).ok and a.cost >= test.cost[i] - 1e-6
    assert found >= 15  # 10 candidates over at most 11 assignments: nearly always one holds
    from concurrent.futures import ThreadPoolExecutor  # one solver shared by threads: same answers

    alone = [solver.solve(test.theta_at(i)) for i in range(len(test))]
    with ThreadPoolExecutor(4) as pool:
        shared = list(pool.map(lambda i: solver.solve(test.theta_at(i)), list(range(len(test))) * 2))
    for i, a in enumerate(shared):
        b = alone[i % len(test)]
        assert a.status == b.status and (a.cost == b.cost or not a.feasible)
    from coco_core.generic.tune import main as tune_main
    from coco_core.generic.tune import tune

    generate(s, tmp_path / "dev", "dev", 12, seed=3, shard_size=50, progress=False)
    grid = tune(tmp_path / "dev", "dev", tmp_path / "coco.npz", [1, 2], [None, 0.9], 1.0, 50.0, 1e3)
    assert len(grid) == 4 and grid["chosen"].sum() == 1 and (grid["n"] == 12).all()
    best = grid[grid["chosen"]].iloc[0]
    ok = grid[grid["feasible_pct"] >= 50.0]
    assert best["optimal_pct_of_feasible"] == ok["optimal_pct_of_feasible"].max()
    with pytest.raises(SystemExit):  # never on the test split
        tune_main(["--data", str(tmp_path / "d"), "--split", "test", "--chain", "x", "--out", "y"])
    from coco_core.generic.evaluate import evaluate

    summary = evaluate(
        tmp_path / "d", tmp_path, tmp_path / "ev", 10, 1.0, ("coco",), scip_caps=(0.5,), n_scip=3
    ).set_index("method")
    assert list(summary.index) == ["coco", "scip_capped", "scip_capped_500ms", "scip_uncapped", "scip"]
    assert summary.loc["scip_uncapped", "n"] == 3 and summary.loc["scip", "feasible_pct"] == 100
    assert summary.loc["scip_uncapped", "optimal_pct_of_feasible"] == 100  # the same optima again
    assert summary.loc["coco", "feasible_pct"] == 100 * found_first10 / 10
    with pytest.raises(ValueError, match="caps must be finite"):
        evaluate(tmp_path / "d", tmp_path, tmp_path / "ev", 10, 1.0, ("coco",), scip_caps=(-1.0,))
    with pytest.raises(ValueError, match="--no-scip"):
        evaluate(tmp_path / "d", tmp_path, tmp_path / "ev", 10, 1.0, ("coco",), scip=False, scip_caps=(0.5,))


# ---- the cart-pole


def test_cartpole_scip_matches_brute_force_on_two_steps():
    """In contact with the right wall from the start, and approaching it fast."""
    cfg = CartPoleConfig(n_steps=2)
    s = get_system("cartpole", n_steps=2)
    xg, pen = np.zeros(4), 0
    for x0 in (np.array([0.45, -0.1, 0.0, 0.0]), np.array([0.3, 0.0, 1.5, -0.5])):
        best, best_y = cartpole_brute_force(cfg, x0, xg)
        r = solve_micp(s, s.check_theta({"x0": x0}), GAP4)
        assert np.isfinite(best) and r.z is not None
        assert abs(r.cost - best) <= 1e-4 * best
        assert s.verify({"x0": x0, "xg": xg}, r.z, r.y).ok
        pen += int(best_y[:, 0::2].sum())
    assert pen > 0  # a penetration mode was exercised


def test_cartpole_pinned_matches_mode_qp_and_verifier_catches_faults():
    s = get_system("cartpole")
    cfg = s.config
    pinned, mode_qp = PinnedProblem(s), CartpoleModeQp(cfg)
    checked = 0
    for i in range(40):
        th = s.check_theta(s.sample(5, i))
        r = solve_micp(s, th, GAP4)
        if r.status != "optimal":
            continue
        y = r.y.reshape(cfg.n_steps, 4)
        assert s.verify(th, r.z, r.y).ok
        assert s.screen(th, r.y) is None  # the screen never rejects a feasible assignment
        pinned.load(th)
        p = pinned.solve(r.y)
        assert p.status == "optimal" and s.verify(th, p.z, r.y).ok
        assert abs(p.cost - mode_qp(th["x0"], th["xg"], y)) <= 1e-5 * (1 + p.cost)
        assert abs(p.cost - s.cost(th, p.z, r.y)) <= 1e-6 * (1 + p.cost)
        x, u = s.split(p.z)
        bad = u.copy()
        bad[np.unravel_index(np.argmax(np.abs(bad[:, 0])), (cfg.n_steps,)), 0] += 1e-3
        assert not s.verify(th, np.r_[x.ravel(), bad.ravel()], r.y).ok  # dynamics
        bad = u.copy()
        bad[:, 1] += 0.5  # a left-wall force without contact (or wrong in contact)
        assert "contact force" in s.verify(th, np.r_[x.ravel(), bad.ravel()], r.y).reason
        flipped = r.y.copy()
        flipped[0] ^= 1  # step 0 penetration bit against the physics of x0
        assert not s.verify(th, p.z, flipped).ok
        assert s.screen(th, flipped) is not None
        checked += 1
        if checked == 3:
            break
    assert checked == 3


def _cartpole_optima(seed: int, n: int):
    s = get_system("cartpole")
    out = []
    for i in range(60):
        th = s.check_theta(s.sample(seed, i))
        r = solve_micp(s, th, GAP4)
        if r.status == "optimal":
            out.append((th, r))
        if len(out) == n:
            break
    assert len(out) == n
    return s, out


class _Fixed(AssignmentRanker):
    """A ranker that returns given candidates, whatever θ."""

    kind, meta = "fixed", {}

    def __init__(self, ys, probs=None):
        self.ys = np.asarray(ys, np.int8)
        self.probs = [float("nan")] * len(self.ys) if probs is None else list(probs)

    def candidates(self, features, k):
        return self.ys[:k]

    def iter_scored(self, features, k):
        yield from zip(self.ys[:k], self.probs[:k])


def test_cartpole_rounding_relaxation_and_best_of():
    """rounding() of SCIP's optimum gives back its modes (the MLD is the contact law); an
    infeasible-only ranker is rescued by the rounding of the relaxation; best_of keeps the
    cheaper of two verified candidates."""
    s, opt = _cartpole_optima(11, 3)
    rescued = 0
    for th, r in opt:
        assert np.array_equal(s.rounding(th, r.z), r.y)
        hopeless = np.ones((1, s.form.n_y), np.int8)  # in contact with both walls at once
        inf = OnlineSettings(time_budget=np.inf)
        assert OnlineSolver(s, _Fixed(hopeless), inf).solve(th).status == "no_candidate"
        a = OnlineSolver(
            s, _Fixed(hopeless), OnlineSettings(time_budget=np.inf, round_relaxation=True)
        ).solve(th)
        if a.feasible:
            rescued += 1
            assert s.verify(th, a.z, a.y).ok and a.cost >= r.cost * (1 - 1e-4) - 1e-9
        # settings that round, given after construction, round too (the same answer)
        later = OnlineSolver(s, _Fixed(hopeless), inf)
        later.settings = OnlineSettings(time_budget=np.inf, round_relaxation=True)
        b = later.solve(th)
        assert b.status == a.status and (not a.feasible or np.array_equal(b.y, a.y))
    assert rescued >= 2
    # two feasible candidates: the optimum's modes and the rounding of a worse plan's forces
    th, r = opt[0]
    pinned = PinnedProblem(s)
    pinned.load(th)
    worse = None
    for scale in (0.0, 0.5, -1.0, 2.0):
        x, u = s.split(r.z)
        z = np.r_[x.ravel(), (u * [scale, 1, 1]).ravel()]
        y = s.rounding(th, z)
        p = pinned.solve(y)
        if p.status == "optimal" and s.verify(th, p.z, y).ok and p.cost > r.cost * (1 + 1e-3):
            worse = y
            break
    if worse is None:
        pytest.skip("no second strategy with a worse optimum near this start")
    inf = OnlineSettings(time_budget=np.inf)
    first = OnlineSolver(s, _Fixed([worse, r.y]), inf).solve(th)
    best = OnlineSolver(s, _Fixed([worse, r.y]), OnlineSettings(time_budget=np.inf, best_of=2)).solve(th)
    assert first.n_solves == 1 and np.array_equal(first.y, worse)
    assert best.n_solves == 2 and np.array_equal(best.y, r.y) and best.cost < first.cost
    # a confident first candidate that verifies ends the search; an unsure one does not
    confident = OnlineSettings(time_budget=np.inf, best_of=2, stop_confidence=0.9)
    a = OnlineSolver(s, _Fixed([worse, r.y], [0.95, 0.01]), confident).solve(th)
    assert a.n_solves == 1 and np.array_equal(a.y, worse)
    a = OnlineSolver(s, _Fixed([worse, r.y], [0.5, 0.3]), confident).solve(th)
    assert a.n_solves == 2 and np.array_equal(a.y, r.y)
    # the rounding goes in after round_after failed solves, before the rest of the ranking
    hopeless = np.ones((6, s.form.n_y), np.int8)
    hopeless[:, ::5] = 0  # six different assignments, all in contact with both walls somewhere
    early = OnlineSettings(time_budget=np.inf, round_relaxation=True, round_after=2)
    a = OnlineSolver(s, _Fixed([*hopeless, r.y]), early).solve(th)
    assert a.feasible and a.n_solves <= 3 and not any(np.array_equal(a.y, h) for h in hopeless)
    with pytest.raises(ValueError, match="stop_confidence"):
        OnlineSettings(stop_confidence=1.5)
    with pytest.raises(ValueError, match="round_after"):
        OnlineSettings(round_after=0)


class _Broken(_Fixed):
    def iter_scored(self, features, k):
        yield self.ys[0], 0.5
        raise RuntimeError("boom")


def test_the_generic_solver_refuses_a_ranker_that_declares_no_way():
    """Having the methods, or only the Ranker base, is not a declaration."""

    class Undeclared:
        meta: dict = {}

        def iter_scored(self, features, k):
            yield np.zeros(4, np.int8), 1.0

    class BaseOnly(Undeclared, Ranker):
        pass

    for ranker in (Undeclared(), BaseOnly()):
        with pytest.raises(TypeError, match="declares no ranking protocol: subclass"):
            OnlineSolver(get_system("example"), ranker)


def test_online_errors_say_whose_they_are():
    s, opt = _cartpole_optima(11, 1)
    th, r = opt[0]
    hopeless = np.ones((1, s.form.n_y), np.int8)
    a = OnlineSolver(s, _Broken([hopeless[0]]), OnlineSettings(time_budget=np.inf)).solve(th)
    assert a.status == "error" and "predictor failed" in a.reason
    solver = OnlineSolver(s, _Fixed([r.y]), OnlineSettings(time_budget=np.inf))
    solver.pinned().solve = lambda y: (_ for _ in ()).throw(RuntimeError("kkt"))
    a = solver.solve(th)
    assert a.status == "error" and "convex solve or verification failed" in a.reason
    # the rounding falls due after the budget: time_limit, not "every candidate was tried"
    late = OnlineSettings(time_budget=0.0, round_relaxation=True, round_after=1)
    assert OnlineSolver(s, _Fixed(hopeless), late).solve(th).status == "time_limit"


def test_chain_file_dedupes_and_carries_its_settings(tmp_path):
    rng = np.random.default_rng(1)
    y = (rng.random((40, 8)) < 0.3).astype(np.int8)
    X = rng.normal(size=(40, 3))
    meta = {"system": "cartpole", "config": {"a": 1}}
    k = Knn.train(X, y, meta)
    k.save(tmp_path / "knn.npz")
    from coco_core.__main__ import main
    from coco_core.generic.predictors import Chain
    from coco_core.online.solver import settings_for

    chain = ["train", "--system", "cartpole", "--kind", "chain"]
    rc = main(
        [*chain, "--parts", f"{tmp_path / 'knn.npz'}:3", f"{tmp_path / 'knn.npz'}:6"]
        + ["--best-of", "2", "--round-relaxation", "--out", str(tmp_path / "c.npz")]
    )
    assert rc == 0
    c = load_ranker(tmp_path / "c.npz")
    assert isinstance(c, Chain) and c.meta["system"] == "cartpole"
    got, want = c.candidates(X[5], 10), k.candidates(X[5], 6)
    assert np.array_equal(got, want)  # the second part adds only what the first did not give
    assert len(c.candidates(X[5], 4)) == 4
    st = settings_for(c, time_budget=0.5)
    assert st.best_of == 2 and st.round_relaxation and st.time_budget == 0.5 and st.max_solves == 9
    assert main([*chain, "--parts", "nope", "--out", str(tmp_path / "d.npz")]) == 2
    other = Knn.train(X, y, {"system": "cartpole", "config": {"a": 2}})
    with pytest.raises(ValueError, match="same system and config"):
        Chain.of([(k, 2), (other, 2)], {})
    with pytest.raises(ValueError, match="best_of"):
        OnlineSettings(best_of=0)


def test_cartpole_theta_errors():
    s = get_system("cartpole")
    with pytest.raises(ValueError, match="missing parameter 'x0'"):
        s.check_theta({})
    with pytest.raises(ValueError, match=r"x0\[2\] \(cart velocity\) = 3.0 is outside"):
        s.check_theta({"x0": [0, 0, 3.0, 0]})
    with pytest.raises(ValueError, match="unknown parameters"):
        s.check_theta({"x0": [0, 0, 0, 0], "u": 1})


def test_group_classifier_candidates_are_distinct_combinations():
    rng = np.random.default_rng(0)
    y = (rng.random((60, 8)) < 0.3).astype(np.int8)
    X = rng.normal(size=(60, 3))
    from coco_core.generic.predictors import GroupClassifier

    g = GroupClassifier.train(X, y, per_step_groups(2, 4), MlpTrainSettings(hidden=(8,), minutes=0.02), {})
    cands = g.candidates(X[0], 6)
    assert len({c.tobytes() for c in cands}) == len(cands) == 6
    # a group ranker: its scored stream is the best-first enumeration of the groups' classes
    assert ranking_protocol(g) is GroupRanker
    lps = g.group_log_probs(X[0])
    scored = list(g.iter_scored(X[0], 6))
    assert [c.tobytes() for c, _ in scored] == [c.tobytes() for c in cands]
    for c, p in scored:
        groups = enumerate(g.groups.index)
        classes = [int(np.flatnonzero((g.group_pins(j) == c[idx]).all(1))[0]) for j, idx in groups]
        assert p == pytest.approx(np.exp(sum(lp[cl] for lp, cl in zip(lps, classes))))
    assert np.all(np.diff([p for _, p in scored]) <= 1e-12)
    k = Knn.train(X, y, {})
    assert np.array_equal(k.candidates(X[3], 1)[0], y[3])  # its own strategy is nearest


def test_cli_cartpole_lines(tmp_path, capsys):
    from coco_core.__main__ import main

    s = get_system("cartpole")
    thetas, ys = [], []
    for i in range(30):
        th = s.check_theta(s.sample(7, i))
        r = solve_micp(s, th, GAP4)
        if r.status == "optimal":
            thetas.append(th)
            ys.append(r.y)
        if len(ys) == 4:
            break
    X = np.stack([s.features(t) for t in thetas])
    Knn.train(X, np.stack(ys), {"system": "cartpole", "config": s.config_dict()}).save(tmp_path / "knn.npz")
    lines = [
        json.dumps({"x0": thetas[0]["x0"].tolist()}),
        '{"x0": [0, 0, 0]}',
        '{"x0": [0, 0, 0, 0], "w": 1}',
        "",
    ]
    (tmp_path / "in.jsonl").write_text("\n".join(lines) + "\n")
    # in-process (the entry point a subprocess would run; test_cli covers the process itself)
    cmd = [
        "solve",
        "--system",
        "cartpole",
        "--scenes",
        str(tmp_path / "in.jsonl"),
        "--out",
        str(tmp_path / "out.jsonl"),
        "--model",
        str(tmp_path / "knn.npz"),
        "--budget-ms",
        "1000",
    ]
    assert main(cmd) == 0, capsys.readouterr().err
    out = [json.loads(x) for x in (tmp_path / "out.jsonl").read_text().splitlines()]
    assert len(out) == 4
    assert out[0]["status"] == "feasible"
    assert (
        np.shape(out[0]["x"]) == (11, 4)
        and np.shape(out[0]["u"]) == (10, 3)
        and np.shape(out[0]["y"]) == (10, 4)
    )
    z = np.r_[np.ravel(out[0]["x"]), np.ravel(out[0]["u"])]
    assert s.verify(thetas[0], z, np.ravel(out[0]["y"])).ok
    assert out[1]["status"] == "error" and "x0 must be a list of 4 numbers" in out[1]["error"]
    assert "unknown fields ['w']" in out[2]["error"]
    assert "empty line" in out[3]["error"]
    # an infeasible start: CoCo finds nothing, SCIP proves it (the answer says so, and no more)
    (tmp_path / "bad.jsonl").write_text('{"x0": [0.5, 0, 2, 0]}\n')
    fb = cmd[:3] + ["--scenes", str(tmp_path / "bad.jsonl"), "--out", str(tmp_path / "fb.jsonl")] + cmd[7:]
    main(fb + ["--fallback", "scip"])
    rec = json.loads((tmp_path / "fb.jsonl").read_text())
    assert rec["status"] == "infeasible" and "proved it infeasible" in rec["reason"], rec
    main(fb)
    rec = json.loads((tmp_path / "fb.jsonl").read_text())
    assert rec["status"] == "error" and "none of" in rec["error"], rec
    capsys.readouterr()
    same = main(cmd[:3] + ["--scenes", str(tmp_path / "in.jsonl"), "--out", str(tmp_path / "in.jsonl")])
    assert same == 2 and "is the input file" in capsys.readouterr().err


def test_free_flyer_on_the_interface_matches_its_own_scip():
    from coco_core.systems.free_flyer.micp import solve_micp as free_flyer_scip

    s = get_system("free_flyer", n_obstacles=2, n_steps=4)
    pinned = PinnedProblem(s)
    for i in range(2):
        th = s.check_theta(s.sample(0, i))
        r, ref = solve_micp(s, th), free_flyer_scip(s.config, s.scene(th))
        assert r.status == ref.status == "optimal" and abs(r.cost - ref.cost) <= 1e-6 * (1 + ref.cost)
        # one model (the structure's standard form, one builder): the same answer to the bit
        assert r.cost == ref.cost and r.nodes == ref.nodes and np.array_equal(r.y, ref.y.ravel())
        assert s.verify(th, r.z, r.y).ok
        pinned.load(th)
        assert abs(pinned.solve(r.y).cost - ref.cost) <= 1e-5 * (1 + ref.cost)
    assert len(s.groups().index) == 2


def test_scip_encodings_are_one_problem():
    """The free-flyer's encoding (squared cones, the cost as one constraint on an epigraph) and
    the default one (sqrt cones, one epigraph per square term) write the same problem: their
    optima agree; an unknown encoding is refused."""
    import dataclasses

    from coco_core.generic.micp import objective, objective_form, solve_form
    from coco_core.systems import ScipEncoding

    with pytest.raises(ValueError, match="cones must be 'sqrt' or 'squared'"):
        ScipEncoding(cones="cubed")
    with pytest.raises(ValueError, match="quadratic must be 'auto' or 'constraint'"):
        ScipEncoding(quadratic="epigraph")
    with pytest.raises(TypeError, match="scip must be a ScipEncoding"):
        StandardForm(n_z=1, n_y=0, scip="squared")
    s = get_system("free_flyer", n_obstacles=2, n_steps=4)
    ours = s.form
    assert ours.scip == ScipEncoding("squared", "constraint") and s.form is ours
    assert objective_form(ours.scip) == "one quadratic constraint; cones squared"
    default = dataclasses.replace(ours, scip=ScipEncoding())
    for i in range(3):
        th = s.check_theta(s.sample(1, i))
        v = s.vectors(th)

        def point(z, y, v=v):
            return dict(cost=objective(ours, v, z, y), z=z, y=y)

        got = [solve_form(f, v, EXACT, point, 0.0) for f in (ours, default)]
        assert got[0].status == got[1].status == "optimal", [g.status for g in got]
        assert abs(got[0].cost - got[1].cost) <= 1e-6 * (1 + abs(got[0].cost))
        assert s.verify(th, got[1].z, got[1].y).ok


def test_value_ranked_constant_and_capped_regression(tmp_path):
    """The kinds grasping runs on: strategies ranked by a cached linear value (over a
    classifier's top pool, or the whole dictionary), a constant candidate, and a regression
    capped at its most likely ones; each survives save and load."""
    from coco_core.generic.predictors import Constant, Regression, ValueRanked
    from coco_core.generic.strategies import StrategyDictionary
    from coco_core.learn.numpy_engine import Mlp

    rng = np.random.default_rng(3)
    pins = np.eye(5, dtype=np.int8)
    d = StrategyDictionary(pins, np.zeros(5, np.int64))
    values = rng.random((5, 2))
    net = Mlp([rng.standard_normal((3, 5))], [np.zeros(5)], np.zeros(3), np.ones(3))
    x = np.array([0.3, 0.7, -1.0])
    table = ValueRanked(d, values, {})
    order = np.argsort(-(values @ x[:2]))
    assert np.array_equal(table.candidates(x, 3), pins[order[:3]])
    assert np.array_equal(table.candidates(x, 1), pins[order[:1]])
    pooled = ValueRanked(d, values, {"pool": 2}, net)
    top2 = np.argsort(-net(x[None])[0])[:2]
    best = top2[np.argsort(-(values[top2] @ x[:2]))]
    got = list(pooled.iter_scored(x, 10))
    assert len(got) == 2 and all(np.array_equal(y, pins[c]) for (y, _), c in zip(got, best))
    assert 0 < got[0][1] < 1  # the classifier's probability goes with each candidate
    zero = Constant(np.zeros((1, 5)), {})
    assert np.array_equal(zero.candidates(x, 3), np.zeros((1, 5)))
    reg = Regression(Mlp([np.eye(3, 5)], [np.array([0, 0, 0, 1.0, 2.0])], np.zeros(3), np.ones(3)), {})
    capped = Regression(reg.net, {"max_ones": 2})
    assert reg.candidates(x, 1)[0].tolist() == [1, 1, 0, 1, 1]
    assert capped.candidates(x, 1)[0].tolist() == [0, 0, 0, 1, 1]  # the two most likely
    for r in (table, pooled, zero, capped):
        r.save(tmp_path / f"{r.kind}.npz")
        again = load_ranker(tmp_path / f"{r.kind}.npz")
        assert type(again) is type(r) and np.array_equal(again.candidates(x, 3), r.candidates(x, 3))


def test_trainer_recipes():
    """The trainer's options: val_share 0 trains on every row, select="last" keeps the final
    epoch, the cosine schedule and an own generator run; each recipe is deterministic."""
    import torch

    from coco_core.generic.predictors import _ce_fns
    from coco_core.learn.train_loop import fit_mlp

    rng = np.random.default_rng(0)
    X = rng.standard_normal((40, 3))
    lab = (X[:, 0] > 0).astype(int)
    loss, acc = _ce_fns(lab, 2)
    s = MlpTrainSettings(
        hidden=(8,),
        max_epochs=3,
        val_share=0.0,
        schedule="cosine",
        select="last",
        own_generator=True,
        patience=9,
    )
    a, log = fit_mlp(X, loss, 2, acc, s)
    b, _ = fit_mlp(X, loss, 2, acc, s)
    assert log["epochs"] == 3 and log["n_val"] == 0 and log["n_train"] == 40 and log["final_loss"] > 0
    assert all(np.array_equal(u, v) for u, v in zip(a.W, b.W))
    assert np.array_equal(a.mean, X.mean(0))
    torch.manual_seed(0)  # the own generator ignores torch's global stream
    c, _ = fit_mlp(X, loss, 2, acc, s)
    assert all(np.array_equal(u, v) for u, v in zip(a.W, c.W))
    for bad in ({"schedule": "step"}, {"select": "first"}, {"val_share": 1.0}):
        with pytest.raises(ValueError):
            MlpTrainSettings(**bad)
