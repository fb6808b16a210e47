import itertools
import json

import numpy as np
import pytest

from coco_core.learn.protocols import AssignmentRanker, GroupRanker, Ranker, ranking_protocol
from coco_core.online.candidates import best_first, compatible_first, screen_classes
from coco_core.online.search import OnlineSettings
from coco_core.systems.free_flyer.config import FreeFlyerConfig
from coco_core.systems.free_flyer.data import load_dataset
from coco_core.systems.free_flyer.evaluate import ScipCapped, run_method, summarize
from coco_core.systems.free_flyer.lines import solve_lines
from coco_core.systems.free_flyer.strategies import StrategyDictionary, strategy_masks
from coco_core.systems.free_flyer.system import online_solver
from coco_core.systems.free_flyer.verify import verify


def test_best_first_is_exact_order():
    rng = np.random.default_rng(0)
    lp = np.log(rng.dirichlet(np.ones(5), size=3))
    got = [tuple(c) for c in itertools.islice(best_first(lp, top_k=3), 27)]
    top = np.argsort(-lp, axis=1)[:, :3]
    combos = [
        tuple(top[j, r] for j, r in enumerate(ranks)) for ranks in itertools.product(range(3), repeat=3)
    ]
    want = sorted(combos, key=lambda c: -sum(lp[j, k] for j, k in enumerate(c)))
    assert len(got) == len(set(got)) == 27
    scores = [sum(lp[j, k] for j, k in enumerate(c)) for c in got]
    assert np.all(np.diff(scores) <= 1e-12) and set(got) == set(want)
    assert list(best_first(np.zeros((0, 4)), 2))[0].size == 0


@pytest.mark.parametrize("native", [True, False])
def test_compatible_first_is_exact_order_without_clashes(native):
    """Against brute force: every clash-free combination of usable ranks, none other, in
    decreasing joint score (the compiled search and the Python one)."""
    rng = np.random.default_rng(1)
    for _ in range(100):
        n, k = int(rng.integers(1, 6)), int(rng.integers(1, 5))
        ranked = -np.sort(rng.exponential(size=(n, k)), axis=1)
        ranked[:, 1:][rng.random((n, k - 1)) < 0.1] = -np.inf
        ranked = -np.sort(-ranked, axis=1)
        clash = rng.random((n, k, n, k)) < 0.15
        clash |= clash.transpose(2, 3, 0, 1)
        clash[np.arange(n), :, np.arange(n), :] = False
        got = list(compatible_first(ranked, clash, native=native))
        want = {
            r
            for r in itertools.product(range(k), repeat=n)
            if np.isfinite(ranked[np.arange(n), r]).all()
            and not any(clash[i, r[i], j, r[j]] for i in range(n) for j in range(n))
        }
        scores = [ranked[np.arange(n), r].sum() for r in got]
        assert len(got) == len(set(got)) and set(got) == want
        assert np.all(np.diff(scores) <= 1e-12)
    assert list(compatible_first(np.zeros((0, 3)), np.zeros((0, 3, 0, 3), bool))) == [()]


def test_compatible_first_native_equals_python():
    """The compiled search yields the Python search's rank vectors in the same order, ties
    (integer scores) and node limits included, on instances with and without solutions."""
    from coco_core import native

    if native.library() is None:
        pytest.skip("no native library: the Python search only")
    rng = np.random.default_rng(5)
    lengths = set()
    for trial in range(300):
        n, k = int(rng.integers(1, 9)), int(rng.integers(1, 9))
        ties = -rng.integers(0, 4, size=(n, k)).astype(float)  # integer scores: many ties
        ranked = ties if trial % 2 else -rng.exponential(size=(n, k))
        ranked[rng.random((n, k)) < 0.1] = -np.inf
        clash = rng.random((n, k, n, k)) < rng.uniform(0.0, 0.4)
        clash |= clash.transpose(2, 3, 0, 1)
        clash[np.arange(n), :, np.arange(n), :] = False
        nodes = int(rng.choice([3, 20, 100_000]))
        fast = list(compatible_first(ranked, clash, max_nodes=nodes))
        slow = list(compatible_first(ranked, clash, max_nodes=nodes, native=False))
        assert fast == slow
        lengths.add(min(len(fast), 2))
    assert lengths == {0, 1, 2}
    gen = compatible_first(-np.ones((3, 2)), np.zeros((3, 2, 3, 2), bool), deadline=0.0)
    assert list(gen) == []  # past the deadline: nothing
    one = (-np.ones((1, 2)), np.zeros((1, 2, 1, 2), bool))
    assert list(compatible_first(*one, max_nodes=2**64)) == [(0,), (1,)]  # no wrap-around
    with pytest.raises(ValueError, match="k <= 62"):
        native.BestFirstSearch(native.library(), np.zeros((1, 63)), np.zeros(63, np.int64), [1], 9, np.inf)


def test_compatible_first_wide_and_unsorted():
    """More than 62 choices per obstacle (the masks are then Python big ints) and scores not
    sorted by rank: still every clash-free combination, best first; a pair with no compatible
    choices at all yields nothing."""
    rng = np.random.default_rng(2)
    n, k = 2, 70
    ranked = -rng.exponential(size=(n, k))
    clash = rng.random((n, k, n, k)) < 0.5
    clash |= clash.transpose(2, 3, 0, 1)
    clash[np.arange(n), :, np.arange(n), :] = False
    got = list(compatible_first(ranked, clash, max_nodes=10**6))
    want = {(a, b) for a in range(k) for b in range(k) if not clash[0, a, 1, b]}
    scores = [ranked[0, a] + ranked[1, b] for a, b in got]
    assert len(got) == len(set(got)) and set(got) == want
    assert np.all(np.diff(scores) <= 1e-12)
    clash[0, :, 1, :] = clash[1, :, 0, :] = True
    assert list(compatible_first(ranked, clash)) == []


class Oracle(GroupRanker):
    """Puts a problem's true class first and the classes of other problems after it."""

    def __init__(self, data, dictionary, flip=False):
        self.data, self.dictionary, self.flip = data, dictionary, flip
        self.labels = dictionary.labels(strategy_masks(data.x, data.obstacles))

    def group_log_probs(self, scene, timings=None):
        i = int(np.flatnonzero((self.data.x0 == scene.x0).all(axis=1))[0])
        lp = np.full((scene.n_obstacles, len(self.dictionary)), -10.0)
        true = self.labels[i][: scene.n_obstacles]
        if self.flip:  # the truth is second choice for obstacle 0
            lp[0, (true[0] + 1) % len(self.dictionary)] = -0.1
            lp[np.arange(scene.n_obstacles), true] = -0.5
        else:
            lp[np.arange(scene.n_obstacles), true] = -0.1
        return lp


@pytest.fixture(scope="module")
def data(online_root):
    train = load_dataset(online_root, "train")
    return train, StrategyDictionary.fit(strategy_masks(train.x, train.obstacles), train.y)


def test_online_solver_with_oracle_finds_the_optimum(data):
    train, sd = data
    solver = online_solver(Oracle(train, sd), train.config, OnlineSettings(time_budget=1.0))
    for i in range(30):
        r = solver.solve(train.scene(i))
        assert r.feasible and r.n_solves == 1
        assert abs(r.cost - train.cost[i]) <= 1e-5 * max(1, train.cost[i])
        assert verify(train.config, train.scene(i), r.x, r.u) == []
        assert r.time_total >= r.time_solves + r.time_network
    screened = {}
    for depth in (0, 32):  # without and with the per-obstacle screen
        settings = OnlineSettings(time_budget=1.0, screen_depth=depth)
        flipped = online_solver(Oracle(train, sd, flip=True), train.config, settings)
        results = [flipped.solve(train.scene(i)) for i in range(30)]
        for i, r in enumerate(results):  # the truth is among the first two: feasible, never better
            assert r.feasible and r.cost >= train.cost[i] * (1 - 1e-5) - 1e-7
        screened[depth] = [r.n_screened for r in results]
        if depth == 0:  # when the first guess fails (in a solve or in the screen), the next is tried
            assert max(r.n_solves + r.n_screened for r in results) >= 2
    # only the first candidate goes out unscreened (the solve's screen rejects it without a
    # solve); the rest come from the screened pairwise stream, which the screen never rejects
    assert all(max(v) <= 1 for v in screened.values()) and sum(screened[32]) > 0


def test_the_solver_dispatches_on_the_declared_ranking_protocol(data):
    """A predictor says what it is (subclass or register with a protocol ABC); having the
    methods (or only the Ranker base) is not enough."""
    train, sd = data

    class Undeclared:
        dictionary = sd

        def group_log_probs(self, scene, timings=None):
            return Oracle(train, sd).group_log_probs(scene)

    with pytest.raises(TypeError, match="declares no ranking protocol"):
        online_solver(Undeclared(), train.config)

    class Registered(Undeclared):
        pass

    GroupRanker.register(Registered)
    solver = online_solver(Registered(), train.config, OnlineSettings(time_budget=1.0))
    assert solver.by_group and solver.solve(train.scene(0)).feasible

    class Both(Oracle, AssignmentRanker):  # the ways nest: the richest declared one is used
        def candidates(self, scene, k=1):
            return []

    assert ranking_protocol(Both(train, sd)) is GroupRanker
    assert online_solver(Both(train, sd), train.config).by_group

    class NoWay(Ranker):  # the base alone declares no way of ranking
        dictionary = sd

        def group_log_probs(self, scene, timings=None):
            return Oracle(train, sd).group_log_probs(scene)

    with pytest.raises(TypeError, match="declares no ranking protocol: subclass"):
        online_solver(NoWay(), train.config)


def test_a_group_rankers_scored_stream_is_best_first_over_its_groups(data):
    """The free-flyer's per-obstacle rankers get the interface's scored stream: the truth (all
    top-1) first, probabilities decreasing, ruled-out classes (-inf) never used."""
    train, sd = data
    oracle, scene = Oracle(train, sd), train.scene(0)
    true = oracle.labels[0][: scene.n_obstacles]
    scored = list(oracle.iter_scored(scene, 5))
    assert len(scored) == 5 and np.array_equal(scored[0][0], sd.pins[true])
    assert scored[0][1] == pytest.approx(np.exp(-0.1 * scene.n_obstacles))
    assert np.all(np.diff([p for _, p in scored]) <= 1e-12)
    assert np.array_equal(oracle.candidates(scene, 5), np.stack([y for y, _ in scored]))

    class TwoClassesLeft(Oracle):  # obstacle 0 may take its true class only, the others two
        def group_log_probs(self, scene, timings=None):
            lp = super().group_log_probs(scene)
            second = np.argsort(-lp, axis=1, kind="stable")[:, 1]
            out = np.full_like(lp, -np.inf)
            rows = np.arange(len(lp))
            out[rows, true], out[rows[1:], second[1:]] = lp[rows, true], lp[rows[1:], second[1:]]
            return out

    ys = [y for y, _ in TwoClassesLeft(train, sd).iter_scored(scene, 10**6)]
    assert len(ys) == 2 ** (scene.n_obstacles - 1) and all(np.array_equal(y[0], sd.pins[true[0]]) for y in ys)


def test_screen_keeps_the_truth_and_drops_impossible_classes(data):
    """The per-obstacle screen never drops a problem's own class (it is feasible), and on other
    problems' classes it drops some: otherwise it would be doing nothing."""
    from coco_core.systems.free_flyer.pinned import PositionScreen

    train, sd = data
    screen, oracle = PositionScreen(train.config), Oracle(train, sd)
    dropped = 0
    for i in range(30):
        scene = train.scene(i)
        screen.load(scene)
        lp = np.zeros((scene.n_obstacles, len(sd)))
        kept = np.isfinite(screen_classes(lp, sd.pins, scene.boxes, screen, depth=len(sd)))
        true = oracle.labels[i][: scene.n_obstacles]
        assert kept[np.arange(scene.n_obstacles), true].all()
        dropped += (~kept).sum()
    assert dropped > 0


class Noisy(GroupRanker):
    """A predictor with tie-free scores: enumeration order is then unique."""

    def __init__(self, data, dictionary, seed):
        self.oracle, self.dictionary, self.seed = Oracle(data, dictionary, flip=True), dictionary, seed

    def group_log_probs(self, scene, timings=None):
        lp = self.oracle.group_log_probs(scene)
        rng = np.random.default_rng([self.seed, int(1e6 * scene.x0[0])])
        return lp + rng.uniform(0, 10, size=lp.shape)  # the truth is often not first


def test_pair_screen_solves_what_screening_each_combination_solves(data):
    """Skipping clashing combinations only skips candidates the screen would reject: the solved
    candidates, and so the answers, are the same, with far fewer candidates looked at."""
    train, sd = data
    on, off = (
        online_solver(
            Noisy(train, sd, 3),
            train.config,
            OnlineSettings(time_budget=1.0, screen_depth=0, pair_screen=p, widen_to=0),
        )
        for p in (True, False)
    )
    screened = {True: 0, False: 0}
    for i in range(40):
        a, b = on.solve(train.scene(i)), off.solve(train.scene(i))
        assert (a.status, a.n_solves) == (b.status, b.n_solves)
        assert a.cost == b.cost or a.status != "feasible"
        screened[True] += a.n_screened
        screened[False] += b.n_screened
    assert screened[True] < screened[False]


def test_early_first_candidate_keeps_the_screened_stream(data):
    """The first candidate is the all-top-1 combination, sent before any screening (the solve
    screens it); what follows is the stream of the full per-obstacle screen then the pairwise
    search."""
    train, sd = data
    solver = online_solver(Noisy(train, sd, 5), train.config, OnlineSettings(time_budget=1.0))
    early = 0
    for i in range(30):
        scene = train.scene(i)
        pinned = solver.pinned(scene.n_obstacles)
        screen = pinned.screen
        screen.load(scene)
        lp = solver.ranker.group_log_probs(scene)
        full = screen_classes(lp, sd.pins, scene.boxes, screen, 32, solver.candidates.masks(screen, sd.pins))
        want = [
            sd.pins[c].tobytes()
            for c, _ in itertools.islice(
                solver.candidates._compatible(full, sd.pins, screen, scene.boxes, solver.settings, np.inf), 12
            )
        ]
        first = sd.pins[lp.argmax(axis=1)].tobytes()
        want = list(dict.fromkeys([first, *want]))  # the caller drops repeats
        got = [y.tobytes() for y, *_ in itertools.islice(solver.stream(scene, pinned), len(want))]
        assert got == want
        early += np.isfinite(full[np.arange(len(lp)), lp.argmax(axis=1)]).all()
    assert early > 0  # scenes whose first candidate passes the per-obstacle screen occur


def test_widening_goes_on_where_the_top_k_ran_out(data):
    """With top_k = 1 the search has one combination; widening to 4 classes per obstacle keeps
    that one first, then finds feasible answers where it had failed."""
    train, sd = data
    narrow, wide = (
        online_solver(
            Noisy(train, sd, 4),
            train.config,
            OnlineSettings(time_budget=1.0, top_k=1, screen_depth=0, widen_to=w),
        )
        for w in (1, 4)
    )
    rescued = 0
    for i in range(40):
        a, b = narrow.solve(train.scene(i)), wide.solve(train.scene(i))
        assert a.n_solves + a.n_screened <= 1
        if a.feasible:
            assert b.feasible and b.cost == a.cost
        rescued += b.feasible and not a.feasible
    assert rescued > 0


def test_scene_without_boxes(data):
    train, sd = data
    solver = online_solver(Oracle(train, sd), train.config, OnlineSettings(time_budget=1.0))
    empty = train.scene(0).with_boxes(np.zeros((0, 4)))
    r = solver.solve(empty)
    assert r.feasible and r.n_solves == 1 and r.cost <= train.cost[0] * (1 + 1e-5)


def test_bad_settings_raise():
    for kw in ({"max_solves": 0}, {"top_k": 0}, {"time_budget": -1.0}, {"widen_to": -1}):
        with pytest.raises(ValueError, match=next(iter(kw))):
            OnlineSettings(**kw)


def test_budgets_are_respected(data):
    train, sd = data
    one = online_solver(
        Oracle(train, sd, flip=True), train.config, OnlineSettings(max_solves=1, time_budget=1.0)
    )
    results = [one.solve(train.scene(i)) for i in range(30)]
    assert all(r.n_solves <= 1 for r in results)
    zero = online_solver(Oracle(train, sd), train.config, OnlineSettings(time_budget=0.0))
    assert zero.solve(train.scene(0)).status == "time_limit"


def test_scip_capped_and_summary(data):
    train, sd = data
    df = run_method("scip", ScipCapped(train.config, 1.0), train, n=10, progress=False)
    df2 = run_method(
        "oracle",
        online_solver(Oracle(train, sd), train.config, OnlineSettings(time_budget=1.0)),
        train,
        n=10,
        progress=False,
    )
    s = summarize(__import__("pandas").concat([df, df2]), cap=1.0).set_index("method")
    assert s.loc["scip", "feasible"] == 1.0 and s.loc["oracle", "optimal_share_of_feasible"] == 1.0
    tiny = run_method("scip", ScipCapped(train.config, 1e-5), train, n=5, progress=False)
    assert set(tiny["status"]) <= {"time_limit", "optimal", "feasible"}


def test_cli_lines_report_bad_input_and_keep_going(data):
    train, sd = data
    solver = online_solver(Oracle(train, sd), train.config, OnlineSettings(time_budget=1.0))
    good = json.dumps({"x0": train.x0[0].tolist(), "obstacles": train.obstacles[0].tolist()})
    lines = [
        good,
        "{not json",
        json.dumps({"x0": [1, 2, 3], "obstacles": []}),
        json.dumps({"x0": [0.1, 0.1, 0, 0], "obstacles": [[0, 1, 0, 1]]}),
        good,
    ]
    out = list(solve_lines(lines, solver, FreeFlyerConfig()))
    assert [o["status"] for o in out] == ["feasible", "error", "error", "error", "feasible"]
    assert "line 3" in out[2]["error"] and "x0" in out[2]["error"] and "inside" in out[3]["error"]
    assert len(out[0]["x"]) == 6 and len(out[0]["u"]) == 5


def test_extra_solves_never_worse_than_first_feasible(data):
    train, sd = data
    first = online_solver(Oracle(train, sd, flip=True), train.config, OnlineSettings(time_budget=1.0))
    more = online_solver(
        Oracle(train, sd, flip=True), train.config, OnlineSettings(time_budget=1.0, extra_solves=3)
    )
    extra_used = 0
    for i in range(30):
        a, b = first.solve(train.scene(i)), more.solve(train.scene(i))
        assert a.feasible and b.feasible and b.cost <= a.cost * (1 + 1e-9)
        assert b.n_solves <= a.n_solves + 3
        assert b.cost >= train.cost[i] * (1 - 1e-5) - 1e-7
        extra_used += b.n_solves > a.n_solves
    assert extra_used >= 1


def test_solve_command_with_the_committed_model(tmp_path):
    """The user-facing command: JSON lines in, verified trajectories out, bad lines reported."""
    import subprocess
    import sys

    from coco_core.__main__ import DEFAULT_MODEL
    from coco_core.systems.free_flyer.problem import Scene
    from coco_core.systems.free_flyer.sampler import sample_scene

    if not DEFAULT_MODEL.exists():
        pytest.skip("no committed paper model")
    cfg = FreeFlyerConfig()
    scenes = [sample_scene(i, 99, cfg, n_obstacles=n) for i, n in enumerate((8, 8, 6, 11, 0))]
    lines = [
        json.dumps({"x0": s.x0.tolist(), "xg": s.xg.tolist(), "obstacles": s.boxes.tolist()}) for s in scenes
    ]
    lines.insert(2, '{"x0": [1, 1, 0, 0], "obstacles": [[1, 0, 0, 1]]}')
    (tmp_path / "in.jsonl").write_text("\n".join(lines) + "\n")
    cmd = [
        sys.executable,
        "-m",
        "coco_core",
        "solve",
        "--scenes",
        str(tmp_path / "in.jsonl"),
        "--out",
        str(tmp_path / "out.jsonl"),
        "--budget-ms",
        "200",  # a loaded CI machine must not turn this into a timing test
    ]
    subprocess.run(cmd, check=True, capture_output=True)
    out = [json.loads(line) for line in (tmp_path / "out.jsonl").read_text().splitlines()]
    assert len(out) == len(lines) and out[2]["status"] == "error" and "x_min" in out[2]["error"]
    solved = [o for i, o in enumerate(out) if i != 2]
    for scene, o in zip(scenes, solved):
        if o["status"] == "feasible":
            assert verify(cfg, Scene(scene.x0, scene.xg, scene.boxes), o["x"], o["u"]) == []
            assert o["time_s"] > 0 and o["n_solves"] >= 1
    assert sum(o["status"] == "feasible" for o in solved) >= 3


def test_statuses_say_what_they_know(data):
    """The online answer is "feasible" (verified, not certified optimal); "optimal" is kept for
    certified answers (SCIP's); an answer that came after the budget is flagged late."""
    import time

    train, sd = data
    solver = online_solver(Oracle(train, sd), train.config, OnlineSettings(time_budget=1.0))
    r = solver.solve(train.scene(0))
    assert r.status == "feasible" and r.feasible and not r.late
    assert r.to_json()["status"] == "feasible" and r.to_json()["late"] is False
    scip = ScipCapped(train.config, 5.0).solve(train.scene(0))
    assert scip.status == "optimal" and scip.feasible and scip.info["scip"] == "optimal"
    slow = online_solver(Oracle(train, sd), train.config, OnlineSettings(time_budget=0.05))
    pinned = slow.pinned(train.scene(0).n_obstacles)
    solve = pinned.solve
    pinned.solve = lambda y, *a: (time.sleep(0.1), solve(y, *a))[1]
    r = slow.solve(train.scene(0))
    assert r.status == "feasible" and r.late and r.time_total > 0.05 and r.to_json()["late"] is True


def test_one_solver_shared_by_threads(data):
    """Two threads on one OnlineSolver get the answers one thread gets, with no errors."""
    from concurrent.futures import ThreadPoolExecutor

    train, sd = data
    solver = online_solver(Oracle(train, sd, flip=True), train.config, OnlineSettings(time_budget=5.0))
    idx = list(range(20)) * 2
    alone = {i: solver.solve(train.scene(i)) for i in range(20)}
    with ThreadPoolExecutor(4) as pool:
        shared = list(pool.map(lambda i: (i, solver.solve(train.scene(i))), idx))
    for i, r in shared:
        assert r.status == alone[i].status, (i, r.status, r.info)
        assert r.cost == alone[i].cost or not r.feasible


def test_no_candidate_unless_infeasibility_is_proved(data):
    """Every candidate failing proves nothing about the MICP (no_candidate); infeasible is kept
    for a proof: path-safe, a start that breaks every face of a box rules out every strategy."""
    from coco_core.systems.free_flyer.micp import solve_micp
    from coco_core.systems.free_flyer.problem import Scene

    train, _ = data

    class AllFacesHeld(AssignmentRanker):  # opposite faces enforced: always screened out
        def candidates(self, scene, k=1):
            return [np.zeros((scene.n_obstacles, train.config.n_steps, 4), dtype=np.int8)]

    r = online_solver(AllFacesHeld(), train.config).solve(train.scene(0))
    assert r.status == "no_candidate" and not r.feasible and r.n_screened == 1
    path = train.config.replace(collision="path", terminal="rest")
    solver = online_solver(AllFacesHeld(), path)
    x0 = np.array([0.997, 0.5, 0.0, 0.0])  # outside the box, inside its path-safe push-out
    inside = Scene(x0=x0, xg=path.goal, boxes=[[1.0, 1.5, 0.2, 0.9]], config=path)
    outside = Scene(x0=x0, xg=path.goal, boxes=[[2.0, 2.5, 0.2, 0.9]], config=path)
    assert solver.solve(inside).status == "infeasible"
    assert solve_micp(path, inside).status == "infeasible"  # SCIP agrees: a proof, not a guess
    assert solver.solve(outside).status == "no_candidate"
    assert solve_micp(path, outside).status == "optimal"


def test_a_pinned_solver_given_to_the_solver_is_the_one_it_uses(data):
    """``OnlineSolver(pinned=...)`` solves every problem with the given pinned solver, also on
    a system whose pinned solvers are per problem size (the free-flyer's, per box count)."""
    from coco_core.online.solver import OnlineSolver
    from coco_core.systems.free_flyer.pinned import PinnedProblem
    from coco_core.systems.free_flyer.system import FreeFlyer

    train, sd = data
    scene = train.scene(0)
    given = PinnedProblem(train.config, scene.n_obstacles)
    calls = []
    solve = given.solve
    given.solve = lambda y, *a: (calls.append(1), solve(y, *a))[1]
    solver = OnlineSolver(
        FreeFlyer(train.config), Oracle(train, sd), OnlineSettings(time_budget=1.0), pinned=given
    )
    assert solver.pinned(scene.n_obstacles) is given
    r = solver.solve(scene)
    assert r.feasible and len(calls) == r.n_solves >= 1
