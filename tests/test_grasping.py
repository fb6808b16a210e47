"""Grasping MI-SOCP: geometry, SCIP against brute force on a tiny instance, the pinned SOCP,
the verifier (each check must be able to fail), the standard form, the sampler."""

from __future__ import annotations

import collections

import numpy as np
import pytest

from coco_core.systems import get_system
from coco_core.systems.grasping import model as M
from coco_core.systems.grasping.config import REFERENCE, TINY, GraspConfig
from coco_core.systems.grasping.geometry import build_geometry, radical_inverse
from coco_core.systems.grasping.system import sample_w


def test_geometry_matches_the_authors_construction():
    g = build_geometry(REFERENCE)
    assert collections.Counter(g.face) == {"side": 18, "top": 6, "bottom": 6}
    assert [radical_inverse(i, 2) for i in (1, 2, 3)] == [0.5, 0.25, 0.75]
    for R in g.R:
        assert np.allclose(R.T @ R, np.eye(3)) and np.isclose(np.linalg.det(R), 1.0)
    side = np.array([f != "top" for f in g.face])
    assert np.allclose(g.R[side, :, 2], g.normals[side])  # frame z = inward normal
    top = ~side
    assert np.allclose(g.R[top, :, 2], [0, 0, 1])  # the authors' top frame points out
    gi = build_geometry(REFERENCE.replace(top_frame="inward"))
    assert np.allclose(gi.R[:, :, 2], gi.normals)
    on_side = np.isclose(np.hypot(g.points[:, 0], g.points[:, 1]), 1.0)
    on_disk = np.isclose(np.abs(g.points[:, 2]), 1.0)
    assert np.all(on_side | on_disk)


@pytest.mark.parametrize(
    "bad", [{"n_heights": 0}, {"mu": -0.1}, {"directions": (0, 0)}, {"directions": (12,)}, {"top_frame": "x"}]
)
def test_config_rejects_bad_values(bad):
    with pytest.raises(ValueError, match="GraspConfig"):
        GraspConfig(**bad)


def _ws(cfg, n=2):
    return [sample_w(dist, cfg.n_dir, 7, i) for dist in ("rand", "randn") for i in range(n)]


def test_scip_agrees_with_brute_force_on_a_tiny_instance():
    g = build_geometry(TINY)
    for w in _ws(TINY):
        bf = M.brute_force(TINY, w)
        sc = M.solve_scip(TINY, w, geom=g)
        assert sc.status == M.OPTIMAL
        chk = M.verify(TINY, w, sc.y, sc.a, sc.forces, geom=g)
        assert chk.ok, chk.reasons
        assert bf.quality > 0.05
        assert abs(sc.quality - bf.quality) <= 1e-5 * bf.quality


def test_reach_table_gives_the_brute_force_optimum():
    """a*(S) is w-independent and the K-sets dominate: max_S w'a*(S) is the optimum."""
    sets, A = M.reach_table(TINY)
    assert all(len(s) == TINY.max_contacts for s in sets)
    for w in _ws(TINY):
        bf = M.brute_force(TINY, w)
        assert abs((A @ w).max() - bf.quality) <= 1e-6 * bf.quality


def test_pinned_in_place_matches_a_fresh_build():
    cfg = REFERENCE
    w = sample_w("randn", cfg.n_dir, 3, 0)
    p = M.PinnedGrasp(cfg, (0, 5, 19, 25))
    p.solve(w)
    p.set_contacts((2, 7, 17, 22))
    a, b = p.solve(w), M.PinnedGrasp(cfg, (2, 7, 17, 22)).solve(w)
    assert a.status == M.OPTIMAL and abs(a.quality - b.quality) < 1e-7
    assert M.verify(cfg, w, a.y, a.a, a.forces).ok
    with pytest.raises(ValueError, match="contact slots"):
        p.set_contacts((1, 2))
    with pytest.raises(ValueError, match="at most 4"):
        M.PinnedGrasp(cfg, (1, 2, 3, 4, 5))


def test_verifier_catches_each_violation():
    cfg = TINY
    w = sample_w("rand", cfg.n_dir, 1, 0)
    ok = M.brute_force(cfg, w)
    assert ok.quality > 0.05 and M.verify(cfg, w, ok.y, ok.a, ok.forces).ok
    zero = M.no_grasp(cfg)
    assert M.verify(cfg, w, zero.y, zero.a, zero.forces).ok

    def bad(y=None, a=None, f=None):
        return M.verify(
            cfg, w, ok.y if y is None else y, ok.a if a is None else a, ok.forces if f is None else f
        )

    y = ok.y.copy()
    y[[1, 2]] = 1
    assert "at most" in " ".join(bad(y=y).reasons)
    y = ok.y.copy()
    y[0] = 0.5
    assert "binary" in " ".join(bad(y=y).reasons)
    y = ok.y.copy()
    y[np.flatnonzero(ok.y)[0]] = 0
    assert "unselected" in " ".join(bad(y=y).reasons)
    a = ok.a * 1.01
    assert "wrench" in " ".join(bad(a=a).reasons)
    f = ok.forces.copy()
    f[0, :, 0] += 0.2
    r = " ".join(bad(f=f).reasons)
    assert "cone" in r and "wrench" in r


def test_standard_form_encodes_the_same_problem():
    """A verified pinned answer satisfies the interface's matrices; a perturbed one does not."""
    sysm = get_system("grasping", config=TINY.to_dict(), w_dist="randn")
    th = sysm.check_theta(sysm.sample(0, 3))
    ans = M.PinnedGrasp(TINY, (1, 4, 6)).solve(th["w"])
    z, y = sysm.encode(ans.a, ans.forces), ans.y
    f, v = sysm.form, sysm.vectors(th)
    assert np.abs(f.A_eq @ z + f.B_eq @ y - v.b_eq).max() < 1e-6
    assert (f.A_in @ z + f.B_in @ y - v.b_in).max() < 1e-6
    assert np.all(z >= f.lb - 1e-9)
    for c, g in zip(f.socs, v.soc_g):
        s = c.F @ z + g
        assert s[0] >= np.linalg.norm(s[1:]) - 1e-6
    assert abs(sysm.cost(th, z, y) + ans.quality) < 1e-12
    assert sysm.verify(th, z, y).ok
    z2 = z.copy()
    z2[0] += 0.1
    assert np.abs(f.A_eq @ z2 - v.b_eq).max() > 1e-3 and not sysm.verify(th, z2, y).ok
    with pytest.raises(ValueError, match="mu is fixed"):
        sysm.check_theta({"w": th["w"], "mu": 0.2})


def test_sampler_is_index_deterministic():
    a = sample_w("randn", 12, 5, 17)
    assert np.array_equal(a, sample_w("randn", 12, 5, 17))
    assert not np.array_equal(a, sample_w("randn", 12, 5, 18))
    assert np.isclose(a.sum(), 1.0) and a.min() > 0
    r = np.array([sample_w("rand", 12, 0, i) for i in range(200)])
    assert r.max() < np.e / 11  # softmax(rand) weights are within a factor e of each other


def _tiny_ranker(net=None):
    """CoCo over three hand-picked strategies with a random network, ranked by a*(S)."""
    from coco_core.learn.numpy_engine import Mlp
    from coco_core.systems.grasping import learn
    from coco_core.systems.grasping.system import GraspingSystem

    rng = np.random.default_rng(0)
    sets = np.array([(0, 5, 19, 25), (2, 7, 17, 22), (11, 16, 17, 21)])
    reach = np.array([M.PinnedGrasp(REFERENCE, s).solve(np.ones(12)).a for s in sets])
    net = net or Mlp(
        [rng.standard_normal((24, 8)), rng.standard_normal((8, 3))],
        [np.zeros(8), np.zeros(3)],
        np.zeros(24),
        np.ones(24),
    )
    return learn.coco(GraspingSystem(), net, sets, reach, np.zeros(3), {}), sets, reach


def _tiny_solver(**settings):
    from coco_core.online.solver import OnlineSolver, settings_for
    from coco_core.systems.grasping.system import GraspingSystem

    ranker, sets, reach = _tiny_ranker()
    return OnlineSolver(GraspingSystem(), ranker, settings_for(ranker, **settings)), sets, reach


def test_cli_lines_are_verified_and_errors_say_what_to_fix():
    """Grasping's lines go through the generic CLI path: {"w", "mu"} in, quality/y/a out (the
    forces with ``detail``), every answer verified; late is a flag beside the status."""
    import json

    from coco_core.generic.lines import solve_system_line

    solver, sets, reach = _tiny_solver()

    def solve_line(n, line, forces=False):
        return solve_system_line(n, line, solver, None, [], forces)

    w = sample_w("randn", 12, 9, 0)
    out = solve_line(1, json.dumps({"w": w.tolist(), "mu": 0.1}), forces=True)
    assert out["status"] == "feasible" and len(out["y"]) == 30 and len(out["a"]) == 12
    assert abs(out["quality"] - (reach @ w).max()) < 1e-6  # the ranked best of its three sets
    assert out["n_solves"] == 1 and "late" not in out
    f = np.array(out["forces"])
    assert M.verify(REFERENCE, w, np.array(out["y"], float), np.array(out["a"]), f).ok
    assert "forces" not in solve_line(1, json.dumps({"w": w.tolist()}))
    late, _, _ = _tiny_solver(time_budget=2e-3)
    assert solve_system_line(1, json.dumps({"w": w.tolist()}), late, None, [])["status"] == "feasible"
    late.pinned().solve = _slow(late.pinned().solve, 5e-3)  # the solve outlasts the budget
    r = solve_system_line(1, json.dumps({"w": w.tolist()}), late, None, [True])
    assert r["status"] == "feasible" and r["late"] is True and "budget" in r["reason"]
    for line, msg in [
        ('{"w": [1, 2]}', "12 numbers"),
        ('{"w": ' + json.dumps([1.0] * 11 + [-1.0]) + "}", "non-negative"),
        ('{"w": ' + json.dumps([1.0] * 11 + [2e6]) + "}", "|value| <= 1e+06"),
        ('{"w": ' + json.dumps([1.0] * 12) + ', "mu": 0.3}', "mu is fixed"),
        ('{"w": ' + json.dumps([1.0] * 11 + ["a"]) + "}", "JSON number"),
        ('{"x": 1}', "unknown fields"),
        ("[1]", "JSON object"),
        ("{", "not valid JSON"),
        ("", "empty line"),
    ]:
        r = solve_line(4, line)
        assert r["status"] == "error" and r["error"].startswith("line 4:") and msg in r["error"], (line, r)


def _slow(f, seconds):
    import time

    def g(*a):
        t = time.perf_counter() + seconds
        out = f(*a)
        while time.perf_counter() < t:
            pass
        return out

    return g


def test_reduced_pinned_solve_agrees_with_the_generic_one():
    """The system's pinned-solve reduction (selected contacts only) and the generic problem on
    the full standard form reach the same optimum for each y, the reduction answering in the
    standard form's z; y = 0 is the no-grasp answer, more than K contacts infeasible."""
    from coco_core.generic.pinned import PinnedProblem

    sysm = get_system("grasping")
    full, red = PinnedProblem(sysm), sysm.pinned_solver()
    th = sysm.check_theta(sysm.sample(5, 0))
    full.load(th)
    red.load(th)
    for S in [(0, 5, 19, 25), (2, 7, 17, 22), (3, 9), ()]:
        y = np.zeros(30)
        y[list(S)] = 1
        a, b = full.solve(y), red.solve(y)
        assert a.status == b.status == "optimal" and abs(a.cost - b.cost) < 1e-6 * (1 + abs(a.cost))
        assert b.z.shape == (sysm.form.n_z,) and sysm.verify(th, b.z, y).ok
        assert abs(sysm.cost(th, b.z, y) - b.cost) < 1e-12
    y = np.zeros(30)
    y[:5] = 1
    assert red.solve(y).status == "infeasible"


def test_generic_pinned_problem_agrees_with_the_grasping_one():
    """The issue-14 generic layer, handed the grasping standard form, reaches the same optimum
    for a pinned y as the system's own reduced SOCP (and its answer passes the verifier)."""
    from coco_core.generic.pinned import PinnedProblem

    sysm = get_system("grasping", config=TINY.to_dict())
    pp = PinnedProblem(sysm)
    for i in range(2):
        th = sysm.check_theta(sysm.sample(5, i))
        bf = M.brute_force(TINY, th["w"])
        pp.load(th)
        r = pp.solve(bf.y)
        assert r.status == "optimal" and abs(-r.cost - bf.quality) < 1e-6
        assert sysm.verify(th, r.z, bf.y).ok


def test_labels_and_resumed_scip_rows(tmp_path):
    """Chunked labelling equals the direct argmax; a SCIP CSV with an older header is upgraded
    in place (rows kept, new columns blank) so appended rows line up."""
    import csv

    from coco_core.systems.grasping import pipeline as P

    rng = np.random.default_rng(1)
    reach, W = rng.random((50, 12)), rng.random((1203, 12))
    opt, best = P.label(W, np.zeros((50, 4), int), reach)
    assert np.array_equal(best, (W @ reach.T).argmax(1)) and np.allclose(opt, (W @ reach.T).max(1))
    path = tmp_path / "scip_randn.csv"
    path.write_text("i,status,time_s\n0,optimal,1.5\n3,optimal,2.5\n")
    assert sorted(P._done_rows(path)) == [0, 3]
    with path.open() as fh:
        rd = csv.DictReader(fh)
        rows = list(rd)
    assert (
        rd.fieldnames == P.SCIP_FIELDS and rows[1]["time_s"] == "2.5" and rows[1]["coco_ranked_time_s"] == ""
    )


def test_cli_entry_point_with_the_committed_model():
    """`python -m coco_core solve --system grasping` end to end: one verified line, one error."""
    import json
    import subprocess
    import sys
    from pathlib import Path

    from coco_core.__main__ import default_model

    DEFAULT_MODEL = default_model("grasping")
    if not DEFAULT_MODEL.exists():
        pytest.skip("models/grasping/coco_randn.npz not trained yet (make grasping)")
    w = sample_w("randn", 12, 4, 2).tolist()
    lines = json.dumps({"w": w, "mu": 0.1}) + "\n" + '{"w": [1]}\n'
    root = Path(__file__).resolve().parents[1]
    out = subprocess.run(
        [sys.executable, "-m", "coco_core", "solve", "--system", "grasping", "--scenes", "-", "--out", "-"],
        input=lines,
        capture_output=True,
        text=True,
        cwd=root,
        timeout=120,
        check=True,
    )
    recs = [json.loads(r) for r in out.stdout.splitlines()]
    assert [r["status"] for r in recs] == ["feasible", "error"]
    assert set(recs[0]) == {"status", "quality", "y", "a", "time_s", "n_solves"} and sum(recs[0]["y"]) <= 4
    assert recs[1]["error"].startswith("line 2:")
    assert "1/2 problems solved feasibly" in out.stderr


def test_former_checkpoints_convert_to_generic_files(tmp_path):
    """A checkpoint of the former format (W (out, in), b, mean, std, the strategy table; no
    metadata) is rewritten once as a generic file whose network gives the former outputs bit
    for bit; CoCo's ranked top 10 and top 1 pick what the former code picked."""
    import json

    from coco_core.files import write_sha256
    from coco_core.generic.predictors import load_ranker
    from coco_core.systems.grasping import learn
    from coco_core.systems.grasping.system import GraspingSystem

    rng = np.random.default_rng(2)
    Ws = [rng.standard_normal((16, 24)), rng.standard_normal((40, 16))]
    bs = [rng.standard_normal(16), rng.standard_normal(40)]
    mean, std = rng.standard_normal(24), rng.random(24) + 0.5
    sets = np.array([np.sort(rng.choice(30, 4, replace=False)) for _ in range(40)], dtype=np.int8)
    reach = rng.random((40, 12))
    path = tmp_path / "coco_randn.npz"
    arrays = {"W0": Ws[0], "W1": Ws[1], "b0": bs[0], "b1": bs[1], "mean": mean, "std": std}
    np.savez_compressed(path, **arrays, set_index=np.arange(40), sets=sets, reach=reach)
    write_sha256(path)
    path.with_suffix(".json").write_text(json.dumps({"dist": "randn", "seed": 11}))
    reg = tmp_path / "regression_randn.npz"
    np.savez_compressed(reg, **arrays | {"W1": Ws[1][:30], "b1": bs[1][:30]})
    write_sha256(reg)
    assert learn.convert(path) and learn.convert(reg) and not learn.convert(path)  # once
    system = GraspingSystem()
    ranked, regr = load_ranker(path), load_ranker(reg)
    assert ranked.meta["record"]["seed"] == 11 and ranked.meta["config"] == system.config_dict()

    def former(W, b, x):
        h = (x - mean) / std
        h = np.maximum(h @ W[0].T + b[0], 0.0)
        return h @ W[1].T + b[1]

    for i in range(20):
        w = sample_w("randn", 12, 8, i)
        x = system.features({"w": w})
        s = former(Ws, bs, x[None])[0]
        assert np.array_equal(ranked.net(x[None])[0], s)  # bit for bit
        cand = np.argpartition(-s, 9)[:10]
        want = sets[cand[np.argmax(reach[cand] @ w)]]
        assert np.flatnonzero(next(ranked.iter_scored(x, 10))[0]).tolist() == sorted(want.tolist())
        assert np.flatnonzero(learn.top1(ranked).candidates(x, 1)[0]).tolist() == sets[np.argmax(s)].tolist()
        r = former([Ws[0], Ws[1][:30]], [bs[0], bs[1][:30]], x[None])[0]
        top = [int(j) for j in np.argsort(-r)[:4] if r[j] > 0]
        assert np.flatnonzero(regr.candidates(x, 1)[0]).tolist() == sorted(top)


def test_committed_models_load_as_generic_predictors():
    from coco_core.__main__ import SYSTEM_MODELS
    from coco_core.generic.predictors import Regression, ValueRanked, load_ranker

    files = sorted((SYSTEM_MODELS / "grasping").glob("*.npz"))
    if not files:
        pytest.skip("no committed grasping models (make grasping)")
    for f in files:
        r = load_ranker(f)
        assert isinstance(r, ValueRanked if f.stem.startswith("coco") else Regression)
        assert r.meta["system"] == "grasping" and r.meta["config"]["w_dist"] == f.stem.rpartition("_")[2]
