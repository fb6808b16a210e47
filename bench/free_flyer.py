"""Benchmarks behind the README's tables:
``python -m bench.free_flyer
{micp,online-solve,profile,pinned,pinned-candidates,online,agree,ab,engines,gurobi-tune,repair}``.

Timings are wall-clock, one thread, on whatever machine runs them; each CSV row carries the
machine description so tables from different machines are never mixed silently.
"""

from __future__ import annotations

import argparse
import os
import time
from pathlib import Path

import numpy as np
import pandas as pd

from coco_core.reproduction import machine_line as machine
from coco_core.status import INFEASIBLE, NO_CANDIDATE, near_optimal
from coco_core.systems.free_flyer.config import FreeFlyerConfig
from coco_core.systems.free_flyer.micp import ScipSettings, solve_micp
from coco_core.systems.free_flyer.pinned import PinnedProblem
from coco_core.systems.free_flyer.problem import Structure, cvxpy_pinned
from coco_core.systems.free_flyer.sampler import sample_scene


def _quantiles(ms: np.ndarray, prefix: str) -> dict:
    if not len(ms):
        return {f"{prefix}_{q}_ms": float("nan") for q in ("median", "p90", "p99", "max")}
    return {
        f"{prefix}_median_ms": float(np.median(ms)),
        f"{prefix}_p90_ms": float(np.percentile(ms, 90)),
        f"{prefix}_p99_ms": float(np.percentile(ms, 99)),
        f"{prefix}_max_ms": float(np.max(ms)),
    }


def _time_table(key: str, times: dict, extra) -> pd.DataFrame:
    """One row per entry of ``times`` (name -> seconds): count, quantiles in ms, ``extra(name,
    ms)``'s columns and the machine."""
    rows = []
    for name, values in times.items():
        ms = np.array(values) * 1e3
        rows.append(
            {key: name, "n": len(ms), **_quantiles(ms, "time"), **extra(name, ms), "machine": machine()}
        )
    return pd.DataFrame(rows)


def bench_micp(n: int, seed: int, config: FreeFlyerConfig, progress: bool = True) -> pd.DataFrame:
    """SCIP on n sampled scenes, tuned and default settings, with agreement between them."""
    from coco_core.progress import progress as show

    structure = Structure(config, config.n_obstacles)
    presets = {"tuned": ScipSettings(), "default": ScipSettings(preset="default", gap=1e-6)}
    per = {name: [] for name in presets}
    for i in show(range(n), desc="bench-micp", disable=not progress):
        scene = sample_scene(i, (seed, 99), config)
        for name, settings in presets.items():
            per[name].append(solve_micp(config, scene, settings, structure))
    rows = []
    for name, sols in per.items():
        feas = [s for s in sols if s.optimal]
        t = np.array([s.solve_time for s in sols]) * 1e3
        tb = np.array([s.solve_time + s.build_time for s in sols]) * 1e3
        nodes = np.array([s.nodes for s in feas])
        diffs = [
            abs(a.cost - b.cost) / max(1.0, abs(b.cost))
            for a, b in zip(per["tuned"], per["default"])
            if a.optimal and b.optimal
        ]
        rows.append(
            {
                "settings": name,
                "n": n,
                "infeasible_share": float(np.mean([s.status == "infeasible" for s in sols])),
                "other_status": int(sum(s.status not in ("optimal", "infeasible") for s in sols)),
                **_quantiles(t, "solve"),
                **_quantiles(tb, "build_and_solve"),
                "nodes_median": float(np.median(nodes)),
                "nodes_p90": float(np.percentile(nodes, 90)),
                "nodes_max": int(nodes.max()),
                "max_rel_cost_diff_vs_default": float(max(diffs)),
                "status_disagreements": int(sum(a.status != b.status for a, b in zip(*per.values()))),
                "seed": seed,
                "machine": machine(),
            }
        )
    return pd.DataFrame(rows)


def bench_online_solve(data_root: Path, n: int, progress: bool = True) -> pd.DataFrame:
    """Pinned solves of the problems' own strategies (feasible) and of other problems'
    strategies that turn out infeasible, timed directly and through cvxpy; and, for those
    infeasible ones, the position screen: how many it rejects without a solve, and how fast."""
    from coco_core.progress import progress as show
    from coco_core.systems.free_flyer.data import load_dataset

    test = load_dataset(data_root, "test")
    cfg, n_obs = test.config, test.obstacles.shape[1]
    n = min(n, len(test))
    pinned, raw = PinnedProblem(cfg, n_obs), PinnedProblem(cfg, n_obs, screen=False)
    cvx = cvxpy_pinned(pinned.structure)
    rng = np.random.default_rng(0)
    rec: dict[str, list] = {
        "direct_feasible": [],
        "direct_infeasible": [],
        "cvxpy_feasible": [],
        "screen_rejected": [],
        "screen_passed_infeasible": [],
    }
    worst = 0.0
    for i in show(range(n), desc="bench-online-solve", disable=not progress):
        scene = test.scene(i)
        pinned.load(scene)
        form = pinned.form
        raw.load(scene)
        t0 = time.perf_counter()
        sol = pinned.solve(test.y[i])
        rec["direct_feasible"].append(time.perf_counter() - t0)
        worst = max(worst, abs(sol.cost - test.cost[i]) / max(1.0, test.cost[i]))
        t0 = time.perf_counter()
        cvx(form, test.y[i])
        rec["cvxpy_feasible"].append(time.perf_counter() - t0)
        for _ in range(20):  # another problem's assignment, until one is infeasible here
            j = int(rng.integers(len(test)))
            t0 = time.perf_counter()
            other = raw.solve(test.y[j])
            dt = time.perf_counter() - t0
            if other.status == "infeasible" and "screened" not in other.info:
                rec["direct_infeasible"].append(dt)
                t0 = time.perf_counter()
                screened = "screened" in pinned.solve(test.y[j]).info
                rec["screen_rejected" if screened else "screen_passed_infeasible"].append(
                    time.perf_counter() - t0
                )
                break
    return _time_table(
        "solver",
        rec,
        lambda name, ms: {"max_rel_cost_diff_vs_micp": worst if name == "direct_feasible" else np.nan},
    )


STAGES = ("load", "render", "network", "solves", "verify")
#: bench-online: problems per block (CoCo on the block, then SCIP on the same block)
BLOCK = 50


def bench_profile(
    data_root: Path, model: Path, n: int, progress: bool = True, engine: str = "numpy"
) -> pd.DataFrame:
    """CoCo's answer split into stages, per problem, on the first n test problems: the scene
    load (pinned problem and screen), rendering, the forward pass with screening and
    enumeration, the convex solves, the verification (one row per stage and cache case,
    median and p99). Block by block (:data:`BLOCK` problems), as bench-online does: the
    block in a hot loop, then each of its problems again with cold caches (:class:`CacheFlush`
    just before it), so that a cold solve never follows a solve of the same scene (whose data
    a flush smaller than the last-level cache would leave there). ``engine``: the CNN's
    forward-pass engine (numpy, the default, or fused)."""
    from coco_core.learn.checkpoint import load_predictor
    from coco_core.progress import progress as show
    from coco_core.systems.free_flyer.data import load_dataset
    from coco_core.systems.free_flyer.predictors import set_engine
    from coco_core.systems.free_flyer.system import online_solver

    test = load_dataset(data_root, "test")
    predictor = set_engine(load_predictor(model), engine)
    solver = online_solver(predictor, test.config)
    solver.warm_up(test.scene(0))
    flush = CacheFlush()
    per = {(k, c): [] for c in ("hot", "cold") for k in ("total", *STAGES)}
    todo = min(n, len(test))
    starts = list(range(0, todo, BLOCK))
    if len(starts) > 1 and todo - starts[-1] == 1:
        starts.pop()  # a last block of one would run its cold solve right after its hot one
    bar = show(total=todo, desc="bench-profile", disable=not progress)
    for start, stop in zip(starts, [*starts[1:], todo]):
        scenes = [test.scene(i) for i in range(start, stop)]
        for cache in ("hot", "cold"):
            for scene in scenes:
                if cache == "cold":
                    flush()
                r = solver.solve(scene)
                parts = {
                    "render": r.time_render,
                    "network": r.time_network,
                    "solves": r.time_solves,
                    "verify": r.time_verify,
                }
                per["total", cache].append(r.time_total)
                per["load", cache].append(r.time_total - sum(parts.values()))
                for k, v in parts.items():
                    per[k, cache].append(v)
        bar.update(len(scenes))
    bar.close()
    env = os.environ.get("OMP_NUM_THREADS")
    table = _time_table(
        "stage",
        {f"{k} ({c})" if c == "cold" else k: v for (k, c), v in per.items()},
        lambda name, ms: {"mean_ms": float(ms.mean()), "omp_num_threads": env},
    )
    table.insert(1, "cache", ["cold" if s.endswith("(cold)") else "hot" for s in table["stage"]])
    table["stage"] = table["stage"].str.replace(" (cold)", "", regex=False)
    hot = table[table["cache"] == "hot"].set_index("stage")["time_median_ms"]
    table.insert(
        table.columns.get_loc("mean_ms"), "median_over_hot", table["time_median_ms"] / table["stage"].map(hot)
    )
    return table


def bench_pinned(data_root: Path, n: int, progress: bool = True) -> pd.DataFrame:
    """The pinned solve, condensed (the default) against the conic Clarabel form it replaced,
    side by side on the same n candidates: each test problem's own strategy and another
    problem's (often infeasible), neither screened, in alternating order. Agreement: the same
    verdict, and costs within 1e-6 relative; every condensed optimum is verified."""
    from coco_core.progress import progress as show
    from coco_core.systems.free_flyer.data import load_dataset
    from coco_core.systems.free_flyer.verify import verify
    from coco_core.threads import limit_threads

    limit_threads()
    test = load_dataset(data_root, "test")
    cfg, n_obs = test.config, test.obstacles.shape[1]
    solvers = {
        "condensed": PinnedProblem(cfg, n_obs, screen=False),
        "conic": PinnedProblem(cfg, n_obs, screen=False, condensed=False),
    }
    rng = np.random.default_rng(0)
    times: dict[str, list] = {k: [] for k in solvers}
    worst, disagree, unverified, feasible = 0.0, 0, 0, 0
    for i in show(range(n), desc="bench-pinned", disable=not progress):
        scene = test.scene(i // 2)
        y = test.y[i // 2] if i % 2 == 0 else test.y[int(rng.integers(len(test)))]
        sols = {}
        for name in sorted(solvers, reverse=bool(i % 4 >= 2)):
            solvers[name].load(scene)
            t0 = time.perf_counter()
            sols[name] = solvers[name].solve(y)
            times[name].append(time.perf_counter() - t0)
        a, b = sols["condensed"], sols["conic"]
        disagree += a.status != b.status
        if a.optimal and b.optimal:
            feasible += 1
            worst = max(worst, abs(a.cost - b.cost) / max(1.0, abs(b.cost)))
            unverified += bool(verify(cfg, scene, a.x, a.u))
    return _time_table(
        "solver",
        times,
        lambda name, ms: {
            "both_optimal": feasible,
            "status_disagreements": disagree,
            "max_rel_cost_diff": worst,
            "unverified": unverified if name == "condensed" else np.nan,
        },
    )


def bench_pinned_candidates(data_root: Path, n: int, progress: bool = True) -> pd.DataFrame:
    """Other solvers for the condensed pinned problem beside the current Clarabel path, on the
    same n candidates as ``bench pinned`` (each test problem's own strategy, then another
    problem's), none screened, in rotating order. The current path (``PinnedProblem.solve``,
    tuned Clarabel) is timed whole; each candidate solver is timed on the same cost and
    right-hand side. Agreement with the current path: the same verdict (a candidate's
    "failed" counts as a disagreement on a feasible candidate and as no verdict on an
    infeasible one), costs within 1e-6 relative, every optimum verified."""
    from coco_core.progress import progress as show
    from coco_core.systems.free_flyer import solver_candidates as sc
    from coco_core.systems.free_flyer.data import load_dataset
    from coco_core.systems.free_flyer.verify import verify
    from coco_core.threads import limit_threads

    limit_threads()
    test = load_dataset(data_root, "test")
    cfg, n_obs = test.config, test.obstacles.shape[1]
    ref = PinnedProblem(cfg, n_obs, screen=False)
    cond = ref._cond
    from coco_core.systems.free_flyer.pinned import CondensedSettings

    cands = [
        sc.ClarabelCandidate(ref, CondensedSettings().make(), name="clarabel (tuned, solver call only)"),
        sc.ClarabelCandidate(ref, name="clarabel (default settings)"),
    ]
    for make in (sc.QocoCandidate, sc.QocogenCandidate):
        try:
            cands.append(make(ref))
        except (ImportError, RuntimeError) as exc:
            print(f"bench pinned-candidates: {make.name} skipped ({exc})")
    names = ["clarabel (tuned, current path)"] + [c.name for c in cands]
    verdict_t = {(k, v): [] for k in names for v in ("feasible", "infeasible")}
    stats = {k: {"disagree": 0, "no_verdict": 0, "worst": 0.0, "unverified": 0, "solved": 0} for k in names}
    rng = np.random.default_rng(0)
    for i in show(range(n), desc="bench-pinned-candidates", disable=not progress):
        scene = test.scene(i // 2)
        y = test.y[i // 2] if i % 2 == 0 else test.y[int(rng.integers(len(test)))]
        ref.load(scene)
        t0 = time.perf_counter()
        base = ref.solve(y)
        t_ref = time.perf_counter() - t0
        if "screened" in base.info:
            continue  # both faces of an axis: no solve on any path
        kind = "feasible" if base.optimal else "infeasible"
        verdict_t[names[0], kind].append(t_ref)
        stats[names[0]]["solved"] += base.optimal
        g, h = cond.g.copy(), cond.b.copy()  # the data the current path just solved
        order = list(range(len(cands)))
        k = i % len(order)
        for j in order[k:] + order[:k]:
            cand = cands[j]
            t0 = time.perf_counter()
            verdict, u = cand.solve(g, h)
            dt = time.perf_counter() - t0
            verdict_t[cand.name, kind].append(dt)
            st = stats[cand.name]
            st["solved"] += verdict == sc.SOLVED
            if verdict == sc.FAILED and not base.optimal:
                st["no_verdict"] += 1
            elif (verdict == sc.SOLVED) != base.optimal:
                st["disagree"] += 1
            elif verdict == sc.SOLVED:
                x, cost = cond.finish(u)
                st["worst"] = max(st["worst"], abs(cost - base.cost) / max(1.0, abs(base.cost)))
                st["unverified"] += bool(verify(cfg, scene, x, u.reshape(-1, 2)))

    def extra(name, ms):
        st, ref_row = stats[name], name == names[0]  # the reference is not checked against itself
        return {
            "feasible_median_ms": float(np.median(verdict_t[name, "feasible"]) * 1e3),
            "infeasible_median_ms": float(np.median(verdict_t[name, "infeasible"]) * 1e3),
            "solved": st["solved"],
            "verdict_disagreements": np.nan if ref_row else st["disagree"],
            "infeasible_without_verdict": np.nan if ref_row else st["no_verdict"],
            "max_rel_cost_diff": np.nan if ref_row else st["worst"],
            "unverified": np.nan if ref_row else st["unverified"],
        }

    times = {k: verdict_t[k, "feasible"] + verdict_t[k, "infeasible"] for k in names}
    return _time_table("solver", times, extra)


#: the cold-cache case: this many bytes written between solves (a control loop's other work,
#: or the line I/O of ``python -m coco_core solve``, leaves the caches cold the same way)
COLD_BYTES = 16 * 2**20


class CacheFlush:
    """Writes :data:`COLD_BYTES` of its own memory on each call (every cache line, so the
    solver's working set is evicted from the caches that are smaller than it). The pages are
    mapped once, here: no call (and no timed region after one) takes their page faults."""

    def __init__(self, n_bytes: int = COLD_BYTES):
        self.buf = np.zeros(n_bytes // 8)
        self()

    def __call__(self) -> None:
        np.add(self.buf, 1.0, out=self.buf)


class SolveLines:
    """``python -m coco_core solve`` as a subprocess, one scene per line: :meth:`__call__`
    writes a block of scenes' lines and reads their records (``time_s``, ``status``,
    ``cost``), so the child solves them back to back with only its own line I/O between
    solves, while this process waits. The child inherits the environment (and this
    process's CPU affinity)."""

    def __init__(self, model: Path, engine: str = "numpy"):
        import subprocess
        import sys

        cmd = [
            sys.executable,
            "-m",
            "coco_core",
            "solve",
            "--scenes",
            "-",
            "--out",
            "-",
            "--model",
            str(model),
            "--engine",
            engine,
        ]
        self.proc = subprocess.Popen(cmd, stdin=subprocess.PIPE, stdout=subprocess.PIPE, text=True, bufsize=1)

    def __call__(self, scenes) -> list[dict]:
        import json

        # a block's lines fit in the pipe's buffer, so writing them all before reading the
        # records cannot deadlock
        self.proc.stdin.write("".join(json.dumps(sc.to_dict()) + "\n" for sc in scenes))
        self.proc.stdin.flush()
        out = []
        for _ in scenes:
            line = self.proc.stdout.readline()
            if not line:
                raise RuntimeError(f"python -m coco_core solve exited (status {self.proc.poll()})")
            out.append(json.loads(line))
        return out

    def close(self) -> None:
        self.proc.stdin.close()
        self.proc.stdout.read()
        self.proc.wait(timeout=60)


#: bench-online's per-problem columns (a journal with other columns is from an older version of
#: the benchmark: delete it for a fresh run)
ONLINE_COLUMNS = (
    "i",
    "coco_s",
    "coco_cpu_s",
    "coco_total_s",
    "coco_feasible",
    "coco_cost",
    "cold_s",
    "cold_cpu_s",
    "cold_total_s",
    "cold_cost",
    "cli_time_s",
    "cli_status",
    "cli_cost",
    "cli_each_time_s",
    "cli_each_status",
    "cli_each_cost",
    "gurobi_s",
    "gurobi_cpu_s",
    "gurobi_status",
    "gurobi_verified",
    "gurobi_cost",
    "label_cost",
    "scip_s",
    "scip_cpu_s",
    "scip_optimal",
    "scip_cost",
)


def bench_online(
    data_root: Path,
    model: Path,
    n: int,
    out: Path,
    progress: bool = True,
    gurobi: bool = True,
    engine: str = "numpy",
) -> pd.DataFrame:
    """CoCo, tuned Gurobi and tuned SCIP (both uncapped, one thread) on the same first n test
    problems in one run, block by block (:data:`BLOCK` problems): first CoCo on the block in
    a hot loop; then per problem, in rotating order, CoCo with cold caches
    (:class:`CacheFlush` just before the timed solve), one line sent to ``python -m coco_core
    solve`` and its answer awaited (its ``time_s``, :class:`SolveLines`: a controller's
    request, with this process's other work between requests), and Gurobi
    (:class:`.gurobi.GurobiMicp`, skipped with the reason printed when gurobipy is absent:
    ``make gurobi``); then the block's lines sent at once to another ``solve`` process (solved
    back to back, only its own line I/O between solves); then SCIP on the block. Every Gurobi
    solution is checked by the verifier and its cost compared with the SCIP label. Per method:
    time per answer (median, p99), feasible share, and its median and p99 over CoCo's hot
    loop's; beside the wall times, the process's CPU time of the same calls (what the solver
    itself costs, without other jobs' preemptions) where this process made them. Each block's
    rows are appended to ``<out stem>_per_problem.csv`` as it is done, so an interrupted run
    resumes there. ``engine``: the CNN's forward-pass engine, here and in the ``solve``
    processes."""
    from coco_core.learn.checkpoint import load_predictor
    from coco_core.progress import progress as show
    from coco_core.systems.free_flyer import gurobi as grb
    from coco_core.systems.free_flyer.data import load_dataset
    from coco_core.systems.free_flyer.predictors import set_engine
    from coco_core.systems.free_flyer.system import online_solver
    from coco_core.systems.free_flyer.verify import verify

    test = load_dataset(data_root, "test")
    # online_solver limits the threads to one
    solver = online_solver(set_engine(load_predictor(model), engine), test.config)
    solver.warm_up(test.scene(0))
    structure = Structure(test.config, test.obstacles.shape[1])
    scip = ScipSettings()
    gur = None
    if gurobi:
        ok, why = grb.available()
        if ok:
            gur = grb.GurobiMicp(test.config, test.obstacles.shape[1])
            gur.solve(test.scene(0))
        else:
            print(f"bench-online: the Gurobi row is skipped: {why}")
    flush = CacheFlush()
    cpu = time.process_time  # CPU time of every thread of this process: no preemption in it
    journal = out.with_name(out.stem + "_per_problem.csv")
    journal.parent.mkdir(parents=True, exist_ok=True)
    done = pd.read_csv(journal) if journal.exists() else pd.DataFrame(columns=list(ONLINE_COLUMNS))
    if tuple(done.columns) != ONLINE_COLUMNS:
        raise ValueError(
            f"{journal} holds other columns than this benchmark writes: delete it for a fresh run"
        )
    todo = [i for i in range(min(n, len(test))) if i not in set(done["i"])]
    # the CLI fed a block of lines at once (back to back), and one line per request
    cli, cli_each = (SolveLines(model, engine), SolveLines(model, engine)) if todo else (None, None)
    for child in (cli, cli_each) if todo else ():
        child([test.scene(0)])  # its first line warms it up (untimed in its time_s) and loads torch
    nan = float("nan")
    bar = show(total=len(todo), desc="bench-online", disable=not progress)
    for start in range(0, len(todo), BLOCK):
        # a block of CoCo answers in a hot loop, then the cold case, the CLI per request and
        # Gurobi per problem, the CLI on the block's lines and SCIP: all see the same drift,
        # and the hot loop does not run each time on caches another solver's last solve evicted
        block = todo[start : start + BLOCK]
        rows = []
        for i in block:
            scene = test.scene(i)
            c0, t0 = cpu(), time.perf_counter()
            r = solver.solve(scene)
            t, c = time.perf_counter() - t0, cpu() - c0
            rows.append(
                {
                    "i": i,
                    "coco_s": t,
                    "coco_cpu_s": c,
                    "coco_total_s": r.time_total,
                    "coco_feasible": r.feasible,
                    "coco_cost": r.cost,
                }
            )
        for k, (i, row) in enumerate(zip(block, rows)):
            scene = test.scene(i)
            steps = ["cold", "cli", "gurobi"]
            for step in steps[k % 3 :] + steps[: k % 3]:
                if step == "cold":
                    flush()
                    c0, t0 = cpu(), time.perf_counter()
                    r = solver.solve(scene)
                    row.update(cold_s=time.perf_counter() - t0, cold_cpu_s=cpu() - c0)
                    row.update(cold_total_s=r.time_total, cold_cost=r.cost)
                elif step == "cli":
                    (rec,) = cli_each([scene])
                    row.update(cli_each_time_s=rec.get("time_s", nan), cli_each_status=rec["status"])
                    row["cli_each_cost"] = nan if rec.get("cost") is None else rec["cost"]
                elif gur is not None:
                    c0, t0 = cpu(), time.perf_counter()
                    sol = gur.solve(scene)
                    row.update(gurobi_s=time.perf_counter() - t0, gurobi_cpu_s=cpu() - c0)
                    row["gurobi_status"] = sol.status
                    row["gurobi_verified"] = sol.has_point and not verify(test.config, scene, sol.x, sol.u)
                    row["gurobi_cost"] = sol.cost
                else:
                    row.update(gurobi_s=nan, gurobi_cpu_s=nan, gurobi_status="", gurobi_verified=False)
                    row["gurobi_cost"] = nan
        for row, rec in zip(rows, cli([test.scene(i) for i in block])):
            row.update(cli_time_s=rec.get("time_s", nan), cli_status=rec["status"])
            row["cli_cost"] = nan if rec.get("cost") is None else rec["cost"]
        for i, row in zip(block, rows):
            c0, t0 = cpu(), time.perf_counter()
            sol = solve_micp(test.config, test.scene(i), scip, structure)
            row.update(scip_s=time.perf_counter() - t0, scip_cpu_s=cpu() - c0)
            row.update(scip_optimal=sol.optimal, scip_cost=sol.cost)
            row["label_cost"] = float(test.cost[i])
        pd.DataFrame(rows, columns=list(ONLINE_COLUMNS)).to_csv(
            journal, mode="a", header=not journal.exists(), index=False
        )
        bar.update(len(block))
    bar.close()
    for child in (cli, cli_each) if todo else ():
        child.close()
    if gur is not None:
        gur.close()
    return online_table(pd.read_csv(journal), n)


def online_table(rows: pd.DataFrame, n: int) -> pd.DataFrame:
    """bench-online's table from its per-problem journal (the first n problems): one row per
    method, with its median and p99 over CoCo's hot loop's (wall time around
    ``OnlineSolver.solve``; the rows of ``time_total`` / ``time_s`` compare with the hot
    loop's ``time_total``), the feasible and optimal shares, and for Gurobi the solutions
    the verifier rejected and its cost against the SCIP labels."""
    rows = rows[rows["i"] < n]
    feas = rows["coco_feasible"].astype(bool)
    both = feas & rows["scip_optimal"].astype(bool)
    g_ok = rows["gurobi_status"].eq("optimal") & rows["gurobi_verified"].astype(bool)
    g_rel = (rows["gurobi_cost"] - rows["label_cost"]) / rows["label_cost"].abs().clip(lower=1.0)
    cli_ok = rows["cli_status"].isin(["feasible", "optimal"])
    same = lambda a, b: float(((a - b).abs() <= 1e-9 * b.abs().clip(lower=1.0)).mean())  # noqa: E731
    methods = {
        "CoCo (hot loop)": ("coco_s", feas, "hot"),
        "CoCo (hot loop, time_total)": ("coco_total_s", feas, "hot_total"),
        f"CoCo (cold cache: {COLD_BYTES >> 20} MiB written before each solve)": ("cold_s", feas, "hot"),
        "CoCo (cold cache, time_total)": ("cold_total_s", feas, "hot_total"),
        "CoCo via python -m coco_core solve, one line per request (time_s)": (
            "cli_each_time_s",
            rows["cli_each_status"].isin(["feasible", "optimal"]),
            "hot_total",
        ),
        "CoCo via python -m coco_core solve, lines back to back (time_s)": (
            "cli_time_s",
            cli_ok,
            "hot_total",
        ),
        "Gurobi (tuned, uncapped)": ("gurobi_s", g_ok, "hot"),
        "SCIP (tuned, uncapped)": ("scip_s", rows["scip_optimal"].astype(bool), "hot"),
    }
    if rows["gurobi_s"].isna().all():
        del methods["Gurobi (tuned, uncapped)"]
    base = {"hot": rows["coco_s"].to_numpy() * 1e3, "hot_total": rows["coco_total_s"].to_numpy() * 1e3}
    times = {k: rows[col].to_numpy() for k, (col, _, _) in methods.items()}

    def extra(name, ms):
        col, ok, against = methods[name]
        b = base[against]
        out = {
            "feasible_share": float(ok.mean()),
            "median_over_coco": float(np.median(ms) / np.median(b)),
            "p99_over_coco": float(np.percentile(ms, 99) / np.percentile(b, 99)),
            "against": "CoCo hot loop, " + ("wall time" if against == "hot" else "time_total"),
            "optimal_share_of_feasible": float(
                near_optimal(rows["coco_cost"], rows["scip_cost"])[both].mean()
            )
            if name.startswith("CoCo (hot")
            else np.nan,
            "same_answer_as_hot": np.nan,
            "unverified": np.nan,
            "max_rel_cost_above_label": np.nan,
            "min_rel_cost_above_label": np.nan,
            "omp_num_threads": os.environ.get("OMP_NUM_THREADS"),
        }
        cpu_col = {"coco_s": "coco_cpu_s", "cold_s": "cold_cpu_s", "gurobi_s": "gurobi_cpu_s"}
        cpu_col["scip_s"] = "scip_cpu_s"
        if col in cpu_col and cpu_col[col] in rows and rows[cpu_col[col]].notna().any():
            c, c_base = rows[cpu_col[col]].to_numpy() * 1e3, rows["coco_cpu_s"].to_numpy() * 1e3
            out["cpu_median_ms"], out["cpu_p99_ms"] = float(np.median(c)), float(np.percentile(c, 99))
            out["cpu_median_over_coco"] = float(np.median(c) / np.median(c_base))
            out["cpu_p99_over_coco"] = float(np.percentile(c, 99) / np.percentile(c_base, 99))
        if col.startswith("cold"):
            out["same_answer_as_hot"] = same(rows["cold_cost"], rows["coco_cost"])
        elif col.startswith("cli"):
            out["same_answer_as_hot"] = same(rows[col.replace("time_s", "cost")], rows["coco_cost"])
        elif col == "gurobi_s":
            has = rows["gurobi_status"].eq("optimal")
            out["unverified"] = int((has & ~rows["gurobi_verified"].astype(bool)).sum())
            out["max_rel_cost_above_label"] = float(g_rel[g_ok].max())
            out["min_rel_cost_above_label"] = float(g_rel[g_ok].min())
            out["gurobi_settings"] = repr(grb_settings())
        return out

    return _time_table("method", times, extra)


def grb_settings() -> dict:
    from coco_core.systems.free_flyer.gurobi import GurobiSettings

    return GurobiSettings().to_dict()


def online_answers(
    data_root: Path, model: Path, n: int, progress: bool = True, engine: str = "numpy"
) -> pd.DataFrame:
    """CoCo's answer on the first n test problems with no wall-clock budget (so the answers do
    not depend on the machine's speed): status, cost and counts per problem. Two runs of this
    (before and after a change to the online path) must agree: see :func:`compare_answers`.
    ``engine``: the CNN's forward-pass engine (numpy, the default, or fused)."""
    from coco_core.learn.checkpoint import load_predictor
    from coco_core.online.search import OnlineSettings
    from coco_core.progress import progress as show
    from coco_core.systems.free_flyer.data import load_dataset
    from coco_core.systems.free_flyer.predictors import set_engine
    from coco_core.systems.free_flyer.system import online_solver

    test = load_dataset(data_root, "test")
    predictor = set_engine(load_predictor(model), engine)
    solver = online_solver(predictor, test.config, OnlineSettings(time_budget=float("inf")))
    rows = []
    for i in show(range(min(n, len(test))), desc="agree", disable=not progress):
        r = solver.solve(test.scene(i))
        rows.append(
            {"i": i, "status": r.status, "cost": r.cost, "n_solves": r.n_solves, "n_screened": r.n_screened}
        )
    return pd.DataFrame(rows)


def compare_answers(new: pd.DataFrame, ref: pd.DataFrame, rtol: float = 1e-9) -> pd.DataFrame:
    """One summary row: problems compared, status and count mismatches, the costs that differ
    by more than ``rtol`` and the largest relative difference, and ``agree`` (same statuses,
    costs within ``rtol``). A reference ``infeasible`` answered ``no_candidate`` now is the
    status rename (every candidate failed, nothing proved), counted in ``renamed_no_candidate``
    and not as a mismatch."""
    both = new.merge(ref, on="i", suffixes=("", "_ref"))
    renamed = (both["status_ref"] == INFEASIBLE) & (both["status"] == NO_CANDIDATE)
    status = int(((both["status"] != both["status_ref"]) & ~renamed).sum())
    counts = both["n_solves"] != both["n_solves_ref"]
    counts = int((counts | (both["n_screened"] != both["n_screened_ref"])).sum())
    feas = both["cost"].notna() & both["cost_ref"].notna()
    rel = ((both["cost"] - both["cost_ref"]).abs() / both["cost_ref"].abs().clip(lower=1.0))[feas]
    worst = float(rel.max()) if len(rel) else 0.0
    cost_mismatches = int((rel > rtol).sum())
    nan_mismatch = int((both["cost"].isna() != both["cost_ref"].isna()).sum())
    return pd.DataFrame(
        [
            {
                "n": len(both),
                "status_mismatches": status,
                "renamed_no_candidate": int(renamed.sum()),
                "count_mismatches": counts,
                "cost_presence_mismatches": nan_mismatch,
                "cost_mismatches": cost_mismatches,
                "max_rel_cost_diff": worst,
                "feasible_share": float(both["status"].isin(["feasible", "optimal"]).mean()),
                "agree": bool(status == 0 and nan_mismatch == 0 and worst <= rtol),
            }
        ]
    )


#: the modules of the online path by role, each under the paths it has had (newest first), so
#: that bench-ab can import a tree from before or after a move
ONLINE_MODULES = {
    "data": ("coco_core.systems.free_flyer.data", "coco_core.data"),
    "models": ("coco_core.learn.checkpoint", "coco_core.models"),
    # imported for its registration of the predictor kinds in that tree's registry
    "predictors": ("coco_core.systems.free_flyer.predictors",),
    "online": ("coco_core.online.solver", "coco_core.systems.free_flyer.online", "coco_core.online"),
    "system": ("coco_core.systems.free_flyer.system",),
    "pinned": ("coco_core.systems.free_flyer.pinned", "coco_core.pinned"),
    "problem": ("coco_core.systems.free_flyer.problem", "coco_core.problem"),
    "verify": ("coco_core.systems.free_flyer.verify", "coco_core.verify"),
    "render": ("coco_core.systems.free_flyer.render", "coco_core.render"),
}


def _online_modules() -> dict:
    """Role -> module, for the tree that is ``coco_core`` now (the first path that imports)."""
    import importlib

    mods = {}
    for role, paths in ONLINE_MODULES.items():
        for path in paths:
            try:
                mods[role] = importlib.import_module(path)
                break
            except ModuleNotFoundError as exc:
                if not path.startswith(str(exc.name)):
                    raise
        else:
            raise ModuleNotFoundError(f"none of {paths} imports in this tree")
    return mods


def _tree_at(rev: str) -> dict:
    """The modules of ``coco_core`` as of git revision ``rev``, imported beside the current ones
    (extracted to build/ab/<rev>; every module the online path uses is imported while that tree
    is ``coco_core``, then renamed, so its functions keep their own tree's globals)."""
    import subprocess
    import sys

    sha = subprocess.run(["git", "rev-parse", rev], capture_output=True, text=True, check=True).stdout.strip()
    root = Path("build/ab") / sha[:12]
    if not (root / "coco_core").exists():
        root.mkdir(parents=True, exist_ok=True)
        archive = subprocess.run(["git", "archive", sha, "coco_core"], capture_output=True, check=True).stdout
        subprocess.run(["tar", "-x", "-C", str(root)], input=archive, check=True)
    mine = {k: v for k, v in sys.modules.items() if k == "coco_core" or k.startswith("coco_core.")}
    for k in mine:
        del sys.modules[k]
    sys.path.insert(0, str(root))
    try:
        mods = _online_modules()
        for mod in mods.values():  # a package's lazy attributes (``__getattr__``) resolved now,
            for name in dir(mod):  # in this tree, not later in the current one
                getattr(mod, name)
    finally:
        sys.path.remove(str(root))
        for k in [k for k in sys.modules if k == "coco_core" or k.startswith("coco_core.")]:
            sys.modules[f"_ab_{sha[:12]}.{k}"] = sys.modules.pop(k)
        sys.modules.update(mine)
    return mods


def _free_flyer_solver(m: dict, predictor, config):
    """The free-flyer's online solver of one tree: the one online solver since issue 25
    (``online_solver`` in the adapter), the free-flyer's own class before."""
    build = getattr(m["system"], "online_solver", None)
    return build(predictor, config) if build is not None else m["online"].OnlineSolver(predictor, config)


def _candidates(solver, scene, pinned):
    """The candidate stream of one tree's solver for a loaded scene."""
    stream = getattr(solver, "stream", None)  # since issue 25
    return stream(scene, pinned) if stream is not None else solver._assignments(scene, pinned.screen)


def bench_ab(data_root: Path, model: Path, n: int, ref: str, progress: bool = True) -> pd.DataFrame:
    """The online path's stages, the current tree against git revision ``ref`` in one process,
    interleaved per scene (the order alternating), in thread CPU time (``time.thread_time``:
    robust to other jobs on the machine): the scene load, the forward pass (render, network),
    the first candidate (forward pass, screen, enumeration), the first candidate's pinned
    solve, the verification of its answer, and the whole ``OnlineSolver.solve``. Medians
    and p99 in microseconds, one row per (stage, tree)."""

    from coco_core.progress import progress as show
    from coco_core.threads import limit_threads

    limit_threads()
    trees = {"ref": _tree_at(ref), "new": _online_modules()}
    sides = {}
    for name, m in trees.items():
        test = m["data"].load_dataset(data_root, "test")
        predictor = m["models"].load_predictor(model)
        solver = _free_flyer_solver(m, predictor, test.config)
        solver.warm_up(test.scene(0))
        sides[name] = (test, predictor, solver, m["verify"].verify)
    stages = ("load", "forward", "first_candidate", "solve", "verify", "total")
    times = {(st, name): [] for st in stages for name in sides}
    tt = time.thread_time
    for i in show(range(n), desc="bench-ab", disable=not progress):
        for name in sorted(sides, reverse=bool(i % 2)):
            test, predictor, solver, verify = sides[name]
            scene = test.scene(i)
            pinned = solver.pinned(scene.n_obstacles)
            t = tt()
            pinned.load(scene)
            times["load", name].append(tt() - t)
            t = tt()
            predictor.obstacle_log_probs(scene)
            times["forward", name].append(tt() - t)
            t = tt()
            first = next(_candidates(solver, scene, pinned))
            y, checked = first[0], first[-1]  # (y, checked), or (y, p, checked) since issue 25
            times["first_candidate", name].append(tt() - t)
            t = tt()
            sol = pinned.solve(y, None, checked)
            times["solve", name].append(tt() - t)
            if sol.optimal:
                t = tt()
                verify(test.config, scene, sol.x, sol.u)
                times["verify", name].append(tt() - t)
            t = tt()
            solver.solve(scene)
            times["total", name].append(tt() - t)
    rows = []
    for (stage, name), v in times.items():
        us = np.array(v) * 1e6
        rows.append(
            {
                "stage": stage,
                "tree": name if name == "new" else f"ref {ref}",
                "n": len(us),
                "median_us": float(np.median(us)),
                "p99_us": float(np.percentile(us, 99)),
                "machine": machine(),
            }
        )
    return pd.DataFrame(rows)


def _same_cost(a: float, b: float, rtol: float = 1e-9) -> bool:
    """Both absent (NaN: no answer), or both present and within ``rtol`` (relative to at
    least 1)."""
    if np.isnan(a) or np.isnan(b):
        return bool(np.isnan(a) and np.isnan(b))
    return abs(a - b) <= rtol * max(1.0, abs(b))


def bench_engines(data_root: Path, model: Path, n: int, progress: bool = True) -> pd.DataFrame:
    """The CNN's two forward-pass engines, numpy (the default) and fused, on the same first n
    test problems in one run, alternating: block by block (:data:`BLOCK` problems), each
    engine's hot loop over the block, then each engine's cold-cache pass over it
    (:class:`CacheFlush` just before each solve), the engines' order swapped every block, so
    no solve follows a solve of the same scene. Per engine and cache case, median and p99 of
    the wall time around ``OnlineSolver.solve``, of its thread CPU time and of the forward
    pass (``time_render + time_network``: inputs, net, screen and enumeration), the fused
    rows with their ratios over the numpy rows of the same case; the feasible answers, and how
    many answers' status or cost differ between the engines (under the default time budget,
    so a solve preempted past it differs too: ``make bench-engines`` compares the answers
    without a budget as well)."""
    from coco_core.learn.checkpoint import load_predictor
    from coco_core.progress import progress as show
    from coco_core.systems.free_flyer.data import load_dataset
    from coco_core.systems.free_flyer.predictors import set_engine
    from coco_core.systems.free_flyer.system import online_solver

    engines = ("numpy", "fused")
    test = load_dataset(data_root, "test")
    solvers = {}
    for e in engines:
        solvers[e] = online_solver(set_engine(load_predictor(model), e), test.config)
        solvers[e].warm_up(test.scene(0))
    flush = CacheFlush()
    cols = ("wall", "cpu", "forward")
    times = {(e, c, k): [] for e in engines for c in ("hot", "cold") for k in cols}
    answers = {(e, c): {} for e in engines for c in ("hot", "cold")}
    todo = min(n, len(test))
    starts = list(range(0, todo, BLOCK))
    if len(starts) > 1 and todo - starts[-1] == 1:
        starts.pop()  # a last block of one would solve its scene four times in a row
    bar = show(total=todo, desc="bench-engines", disable=not progress)
    for b, (start, stop) in enumerate(zip(starts, [*starts[1:], todo])):
        block = [test.scene(i) for i in range(start, stop)]
        order = engines if b % 2 == 0 else engines[::-1]
        for cache in ("hot", "cold"):
            for e in order:
                for i, scene in enumerate(block, start):
                    if cache == "cold":
                        flush()
                    c0, t0 = time.thread_time(), time.perf_counter()
                    r = solvers[e].solve(scene)
                    t, c = time.perf_counter() - t0, time.thread_time() - c0
                    for k, v in zip(cols, (t, c, r.time_render + r.time_network)):
                        times[e, cache, k].append(v)
                    answers[e, cache][i] = (r.status, r.cost)
        bar.update(len(block))
    bar.close()
    rows = []
    for cache in ("hot", "cold"):
        a, f = answers["numpy", cache], answers["fused", cache]
        status = sum(a[i][0] != f[i][0] for i in a)
        cost = sum(a[i][0] == f[i][0] and not _same_cost(a[i][1], f[i][1]) for i in a)
        for e in engines:
            row = {"engine": e, "cache": cache, "n": len(times[e, cache, "wall"])}
            for k in cols:
                ms = np.array(times[e, cache, k]) * 1e3
                ref = np.array(times["numpy", cache, k]) * 1e3
                row[f"{k}_median_ms"], row[f"{k}_p99_ms"] = float(np.median(ms)), float(np.percentile(ms, 99))
                row[f"{k}_median_over_numpy"] = float(np.median(ms) / np.median(ref))
                row[f"{k}_p99_over_numpy"] = float(np.percentile(ms, 99) / np.percentile(ref, 99))
            ok = sum(st in ("feasible", "optimal") for st, _ in answers[e, cache].values())
            row.update(feasible=ok, status_differs=status, cost_differs=cost, machine=machine())
            rows.append(row)
    return pd.DataFrame(rows)


REPAIR_CELLS = ("5x8", "7x8", "7x12", "9x8", "9x12", "11x8", "11x10", "11x12")


def bench_repair(
    gen_root: Path, cells, n: int, clock: str = "wall", budget: float = 0.010, progress: bool = True
) -> pd.DataFrame:
    """CoCo (CNN) and CoCo (CNN + repair) on the first n problems of Figure-3 cells
    (``<steps>x<obstacles>``: ``<gen_root>/steps<S>_obs<N>``, the model of that horizon), the
    two alternating per problem, with the Figure-3 budget: feasible within it, optimal share of
    those, median and p90 time. Every feasible answer is checked by the verifier (a rejected
    one stops the run). ``clock="cpu"`` runs every budget and timing on this thread's CPU time
    (``time.thread_time``), a proxy on a shared machine for what an idle one would see; the
    compiled clash search then keeps its node cap but not its deadline."""
    import coco_core.native as native_lib
    from coco_core.learn.checkpoint import load_predictor
    from coco_core.online.search import OnlineSettings
    from coco_core.progress import progress as bar
    from coco_core.systems.free_flyer.data import load_dataset
    from coco_core.systems.free_flyer.evaluate import REPAIR_LABEL
    from coco_core.systems.free_flyer.repair import RepairSettings, repair_solver
    from coco_core.systems.free_flyer.system import online_solver
    from coco_core.systems.free_flyer.verify import verify

    if clock not in ("wall", "cpu"):
        raise ValueError(f"clock must be 'wall' or 'cpu', got {clock!r}")
    wall, search = time.perf_counter, native_lib.best_first_search
    if clock == "cpu":
        time.perf_counter = time.thread_time
        native_lib.best_first_search = lambda s, b, u, m, d: search(s, b, u, m, float("inf"))
    rows = []
    try:
        for cell in cells:
            steps, n_obs = (int(v) for v in cell.split("x"))
            test = load_dataset(Path(gen_root) / f"steps{steps}_obs{n_obs}", "test")
            model_dir = "paper" if steps == FreeFlyerConfig().n_steps else f"steps{steps}"
            model = load_predictor(Path("models") / model_dir / "coco.pt")
            settings = OnlineSettings(time_budget=budget)
            methods = {
                "CoCo (CNN)": online_solver(model, test.config, settings),
                REPAIR_LABEL: repair_solver(model, test.config, settings, RepairSettings()),
            }
            for m in methods.values():
                m.warm_up(test.scene(0))
            got: dict = {k: [] for k in methods}
            for i in bar(range(min(n, len(test))), desc=cell, disable=not progress, mininterval=1.0):
                scene = test.scene(i)
                names = list(methods) if i % 2 == 0 else list(methods)[::-1]
                for name in names:
                    r = methods[name].solve(scene)
                    if r.feasible and verify(test.config, scene, r.x, r.u):
                        raise RuntimeError(
                            f"{name}: {cell} problem {i} answered with a point the verifier rejects"
                        )
                    got[name].append(
                        (r.feasible and r.time_total <= budget, r.cost, r.time_total, r.n_solves)
                    )
            for name, v in got.items():
                ok = np.array([x[0] for x in v])
                cost = np.array([x[1] for x in v])
                ms = np.array([x[2] for x in v]) * 1e3
                optimal = near_optimal(cost, test.cost[: len(v)])
                rows.append(
                    {
                        "steps": steps,
                        "obstacles": n_obs,
                        "method": name,
                        "n": len(v),
                        "feasible_within_cap": ok.mean(),
                        "optimal_share_of_feasible": optimal[ok].mean() if ok.any() else np.nan,
                        "time_median_ms": float(np.median(ms)),
                        "time_p90_ms": float(np.quantile(ms, 0.9)),
                        "solves_mean": float(np.mean([x[3] for x in v])),
                        "clock": clock,
                        "machine": machine(),
                    }
                )
    finally:
        time.perf_counter, native_lib.best_first_search = wall, search
    return pd.DataFrame(rows)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m bench.free_flyer")
    ap.add_argument(
        "which",
        choices=[
            "micp",
            "online-solve",
            "profile",
            "pinned",
            "pinned-candidates",
            "online",
            "agree",
            "ab",
            "engines",
            "gurobi-tune",
            "repair",
        ],
    )
    ap.add_argument("--cells", nargs="+", default=list(REPAIR_CELLS), help="repair: <steps>x<obstacles>")
    ap.add_argument(
        "--clock", choices=["wall", "cpu"], default="wall", help="repair: wall or thread CPU time"
    )
    ap.add_argument("--no-gurobi", action="store_true", help="online: leave the optional Gurobi row out")
    ap.add_argument("--model", type=Path, default=Path("models/paper/coco.pt"))
    ap.add_argument("--n", type=int, default=200)
    ap.add_argument("--seed", type=int, default=2024)
    ap.add_argument("--data", type=Path, default=Path("data/paper"))
    ap.add_argument("--out", type=Path, required=True)
    ap.add_argument("--ref", default="main", help="ab: the git revision to compare with")
    ap.add_argument("--against", type=Path, help="agree: a reference answers CSV to compare with")
    ap.add_argument(
        "--counts", action="store_true", help="agree: n_solves and n_screened must match the reference too"
    )
    ap.add_argument(
        "--engine",
        choices=["numpy", "fused"],
        default="numpy",
        help="profile, online, agree: the CNN's forward-pass engine (default numpy; engines compares both)",
    )
    args = ap.parse_args(argv)
    if args.which == "micp":
        df = bench_micp(args.n, args.seed, FreeFlyerConfig())
    elif args.which == "profile":
        df = bench_profile(args.data, args.model, args.n, engine=args.engine)
    elif args.which == "pinned":
        df = bench_pinned(args.data, args.n)
    elif args.which == "pinned-candidates":
        df = bench_pinned_candidates(args.data, args.n)
    elif args.which == "online":
        df = bench_online(
            args.data, args.model, args.n, args.out, gurobi=not args.no_gurobi, engine=args.engine
        )
    elif args.which == "gurobi-tune":
        from coco_core.systems.free_flyer import gurobi

        ok, why = gurobi.available()
        if not ok:
            print(f"gurobi-tune skipped: {why}")
            return 0
        df = gurobi.tune(args.data, args.n)
    elif args.which == "repair":
        df = bench_repair(Path("data/gen"), args.cells, args.n, args.clock)
    elif args.which == "ab":
        df = bench_ab(args.data, args.model, args.n, args.ref)
    elif args.which == "engines":
        df = bench_engines(args.data, args.model, args.n)
    elif args.which == "agree":
        df = online_answers(args.data, args.model, args.n, engine=args.engine)
        args.out.parent.mkdir(parents=True, exist_ok=True)
        df.to_csv(args.out, index=False)
        if args.against is None:
            print(f"{len(df)} answers -> {args.out}")
            return 0
        df = compare_answers(df, pd.read_csv(args.against))
        args.out = args.out.with_name(args.out.stem + "_vs_reference.csv")
        if not df["agree"].all() or (args.counts and df["count_mismatches"].any()):
            print(df.T.to_string())
            return 1
    else:
        df = bench_online_solve(args.data, args.n)
    args.out.parent.mkdir(parents=True, exist_ok=True)
    df.to_csv(args.out, index=False)
    with pd.option_context("display.width", 200, "display.max_columns", 30):
        ab = args.which in ("ab", "engines", "repair")
        print(df.drop(columns="machine").to_string() if ab else df.T.to_string())
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
