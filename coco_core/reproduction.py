"""Reproduction on another machine: re-solve a seeded sample of a committed dataset and compare
it with the committed labels (``make check-reproduction``).

What a rerun on another CPU can and cannot change: the problems are drawn from seeds, so they
are the same everywhere; SCIP's statuses are proofs (optimal within its gap, or infeasible), so
they must be the same; an optimal cost may move within SCIP's relative gap and its numerical
tolerances (floating-point order differs between CPUs and libraries), and when two strategies
are optimal within that gap, either may come out. This module holds the comparison rules and the
machine description, for every system; the generic-system datasets (``manifest["system"]``)
are re-solved here through the registry, the free-flyer's by
:mod:`coco_core.systems.free_flyer.reproduce`, which writes the report.
"""

from __future__ import annotations

import os
import platform
import re
from importlib import metadata
from pathlib import Path

import numpy as np

#: a cost difference beyond SCIP's relative gap that numerical tolerances still explain:
#: SCIP accepts constraint violations up to its feasibility tolerance (1e-6), which moves an
#: optimal cost by about that times the constraints' multipliers; a difference above
#: ``gap + COST_RTOL`` (relative) is a finding, not noise
COST_RTOL = 1e-5
#: the libraries whose versions decide the labels and the models
LIBRARIES = ("numpy", "scipy", "pyscipopt", "clarabel", "torch", "cvxpy", "pandas", "pyarrow")


def relative_difference(a: float, b: float) -> float:
    """|a - b| relative to max(1, |a|, |b|) (costs near 0 are compared absolutely)."""
    return abs(a - b) / max(1.0, abs(a), abs(b))


def cpu_model() -> str:
    """The CPU's model name (from /proc/cpuinfo on Linux), else what platform says."""
    try:
        with open("/proc/cpuinfo") as f:
            for line in f:
                if line.startswith("model name"):
                    return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or platform.machine()


def machine_line() -> str:
    """The machine in one line, as the timing tables record it: CPU, cores, Python."""
    return f"{cpu_model()}, {os.cpu_count()} cores, Python {platform.python_version()}"


def machine() -> dict:
    """The CPU, core count, OS, Python and the library versions the labels depend on."""
    versions = {}
    for lib in LIBRARIES:
        try:
            versions[lib] = metadata.version(lib)
        except metadata.PackageNotFoundError:
            versions[lib] = None
    try:
        import pyscipopt

        versions["scip"] = str(pyscipopt.Model().version())
    except Exception:  # noqa: BLE001 - the version is a report field, not a requirement
        versions["scip"] = None
    return {
        "cpu": cpu_model(),
        "cores": os.cpu_count(),
        "machine": platform.machine(),
        "system": f"{platform.system()} {platform.release()}",
        "python": platform.python_version(),
        "libraries": versions,
    }


def machine_slug(cpu: str) -> str:
    """A file name for a machine: its CPU model, lower case, words joined by dashes."""
    words = re.sub(r"\((r|tm)\)|cpu|processor|@.*$", " ", cpu.lower())
    return "-".join(re.findall(r"[a-z0-9]+", words))[:60] or "unknown"


def compare_row(stored_status: str, stored_cost, new_status: str, new_cost, gap: float) -> dict:
    """The verdict on one re-solved row: same status (must hold), and for optimal rows the
    relative cost difference, within SCIP's gap, within gap + :data:`COST_RTOL` (must hold)."""
    out = {"stored": stored_status, "now": new_status, "status_same": stored_status == new_status}
    if not out["status_same"] and stored_status == "error":
        out["stale_error"] = True  # the committed row records a failure, not a proof (see summarize)
    if out["status_same"] and new_status == "optimal":
        d = relative_difference(float(stored_cost), float(new_cost))
        out |= {"cost_rel_diff": d, "within_gap": d <= gap, "within_tolerance": d <= gap + COST_RTOL}
    return out


def summarize(name: str, rows: list[dict], gap: float, extra: dict | None = None) -> dict:
    """One dataset's part of the report: counts, the worst cost difference, the rows that
    differ (status, cost beyond the tolerance, strategy with or without a tie), and ``ok``.
    A row committed as ``error`` carries no proof, so one that now solves is listed apart
    (``stale_errors``) and does not fail the check; a proof (optimal, infeasible) that changes
    does."""
    optimal = [r for r in rows if "cost_rel_diff" in r]
    strategies = [r for r in rows if "strategy_same" in r]
    differ = [r for r in strategies if not r["strategy_same"]]
    out = {
        "dataset": name,
        "sample": len(rows),
        "gap": gap,
        "tolerance": gap + COST_RTOL,
        "status_differences": [r for r in rows if not r["status_same"] and not r.get("stale_error")],
        # rows committed as an error (no verdict) that now solve: the labelling code changed
        # since, not the machine; reported, not failed (a proof status that changes fails)
        "stale_errors": [r for r in rows if r.get("stale_error")],
        "optimal_compared": len(optimal),
        "cost_rel_diff_max": max((r["cost_rel_diff"] for r in optimal), default=0.0),
        "cost_rel_diff_median": float(np.median([r["cost_rel_diff"] for r in optimal])) if optimal else 0.0,
        "costs_beyond_1e-9": sum(r["cost_rel_diff"] > 1e-9 for r in optimal),
        "costs_beyond_gap": sum(not r["within_gap"] for r in optimal),
        "costs_beyond_tolerance": [r for r in optimal if not r["within_tolerance"]],
        "strategies_compared": len(strategies),
        "strategies_differ": len(differ),
        "strategies_differ_not_tie": [r for r in differ if not r.get("tie")],
        **(extra or {}),
    }
    out["ok"] = not (
        out["status_differences"] or out["costs_beyond_tolerance"] or out["strategies_differ_not_tie"]
    )
    return out


def sample_positions(n_rows: int, sample: int, seed: int) -> np.ndarray:
    """``sample`` distinct row positions out of ``n_rows``, drawn from ``seed``, sorted."""
    rng = np.random.default_rng(seed)
    return np.sort(rng.choice(n_rows, size=min(sample, n_rows), replace=False))


def check_generic(root: Path, sample: int, seed: int) -> dict:
    """A generic-system dataset (``manifest["system"]``): each sampled row re-drawn from its
    split's seed and re-solved as the generator solves it (``generic.dataset.solve_row``),
    θ compared bit for bit, status, cost and binaries compared; where the binaries differ, both
    are pinned and solved, and a tie is two pinned optima within the tolerance."""
    from coco_core.generic.dataset import load_split, read_manifest, solve_row, system_of
    from coco_core.generic.pinned import PinnedProblem, Relaxation
    from coco_core.solvers import ScipSettings

    manifest = read_manifest(root)
    system = system_of(manifest)
    settings = ScipSettings(**manifest["solver"]["settings"])
    relax, pinned = Relaxation(system), PinnedProblem(system)
    rows, theta_same = [], 0
    for split, spec in manifest["splits"].items():
        df, _ = load_split(root, split)
        for k in sample_positions(len(df), sample, seed):
            r = df.iloc[int(k)]
            new = solve_row(system, relax, spec["seed"], int(r["index"]), settings)
            same_theta = all(
                np.array_equal(np.asarray(r[c], float), np.asarray(new[c], float))
                for c in new
                if c.startswith("theta_")
            )
            theta_same += same_theta
            row = {"split": split, "index": int(r["index"]), "theta_same": bool(same_theta)}
            row |= compare_row(r["status"], r["cost"], new["status"], new["cost"], settings.gap)
            if row["status_same"] and new["status"] == "optimal":
                y_old, y_new = np.asarray(r["y"], int), np.asarray(new["y"], int)
                row["strategy_same"] = bool(np.array_equal(y_old, y_new))
                if not row["strategy_same"]:
                    theta = system.check_theta(_theta_of(system, r))
                    pinned.load(theta)
                    a, b = pinned.solve(y_old), pinned.solve(y_new)
                    both = a.status == b.status == "optimal"
                    d = relative_difference(a.cost, b.cost) if both else float("inf")
                    row |= {"pinned_rel_diff": d, "tie": bool(both and d <= settings.gap + COST_RTOL)}
            rows.append(row)
    extra = {"system": manifest["system"], "problems_identical": theta_same, "problems_compared": len(rows)}
    out = summarize(str(root), rows, settings.gap, extra)
    out["ok"] = out["ok"] and theta_same == len(rows)
    return out


def _theta_of(system, row) -> dict:
    """A stored row's θ in the system's parameter shapes."""
    return {p.name: np.asarray(row[f"theta_{p.name}"], float).reshape(p.shape) for p in system.params}
