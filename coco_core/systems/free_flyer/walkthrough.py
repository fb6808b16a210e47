"""CoCo on one free-flyer problem, stage by stage: what ``notebooks/00_coco_on_one_problem``
shows and plots.

:func:`trace` takes one scene through every stage of the online solver and keeps what each
stage produced: SCIP's optimum and its logical strategy (the faces held per obstacle and step,
and which of them are tight), the CNN's input images and ranked classes, the position screen's
verdict on each obstacle's classes, and every candidate the candidate stream handed to the
pinned convex solver, in order, with its verdict. It is the online solver's own loop
(:class:`coco_core.online.solver.OnlineSolver`) unrolled, on the same objects, without a time budget so that
the story is the same on every run; :func:`trace` checks that the solver itself gives the same
answer. Timings are measured apart (:func:`stage_times`, many repeats) and written by
``python -m coco_core.systems.free_flyer.walkthrough`` (``make walkthrough``), because a
notebook that timed itself would change on every run.
"""

from __future__ import annotations

import dataclasses
import json
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from coco_core.online.candidates import GroupCandidates, screen_classes
from coco_core.online.search import OnlineSettings
from coco_core.status import OPTIMAL
from coco_core.systems.free_flyer.micp import solve_micp
from coco_core.systems.free_flyer.pinned import PinnedProblem
from coco_core.systems.free_flyer.problem import FACE_AXIS, FACE_SIGN, Scene
from coco_core.systems.free_flyer.render import render_queries
from coco_core.systems.free_flyer.strategies import strategy_masks
from coco_core.systems.free_flyer.system import online_solver
from coco_core.systems.free_flyer.verify import verify

#: the four faces of a box in the formulation's order: the knot left of x_min, right of
#: x_max, below y_min, above y_max
FACE_NAMES = ("left", "right", "below", "above")
#: an enforced face counts as tight when the knot lies within this distance (m) of it
TIGHT_TOL = 1e-5
#: the settings of the trace: the solver's defaults without the wall-clock budget
TRACE_SETTINGS = dataclasses.replace(OnlineSettings(), time_budget=float("inf"))


@dataclass
class Candidate:
    """One candidate of the stream, in the order it was tried: ``classes`` and ``ranks`` per
    obstacle (the dictionary class whose pin it uses, and that class's rank in the network's
    ordering for the obstacle, 0 = best), ``verdict`` (screened, infeasible, error, rejected by
    the verifier, or feasible), ``reason`` (why it was screened or rejected), its cost and
    trajectory when solved."""

    classes: list[int]
    ranks: list[int]
    verdict: str
    reason: str = ""
    cost: float = float("nan")
    x: np.ndarray | None = None
    pre_checked: bool = False  # it came out of the pairwise screen's enumeration


@dataclass
class Trace:
    """Everything :func:`trace` found for one scene (see the module docstring)."""

    index: int
    scene: Scene
    scip_status: str
    scip_cost: float
    scip_x: np.ndarray
    label_cost: float  # the committed label's optimum
    held: np.ndarray  # (n_obs, N, 4) the faces SCIP's binaries enforce (y = 0)
    tight: np.ndarray  # (n_obs, N, 4) held faces the optimum touches
    violated: np.ndarray  # (n_obs, N, 4) faces the optimum lies beyond (its strategy)
    true_class: np.ndarray  # (n_obs,) the dictionary class of the optimum's strategy (-1: unseen)
    images: np.ndarray  # (n_obs, 3, H, W) the network's input per obstacle
    probs: np.ndarray  # (n_obs, n_classes) the network's class probabilities
    screened_alone: np.ndarray  # (n_obs, n_classes) True where the class fails the screen alone
    candidates: list[Candidate] = field(default_factory=list)
    answer: Candidate | None = None
    solver_cost: float = float("nan")  # the OnlineSolver's own answer, same settings

    @property
    def n_solved(self) -> int:
        return sum(c.verdict != "screened" for c in self.candidates)


def face_margins(x: np.ndarray, boxes: np.ndarray) -> np.ndarray:
    """(n_obs, N, 4): how far knot t + 1 lies on the allowed side of each face of each box (m;
    negative: beyond it, so that face must be relaxed)."""
    p = x[1:, :2][:, FACE_AXIS]  # (N, 4)
    return FACE_SIGN * (boxes[:, None, :] - p[None, :, :])


def _class_of(block: np.ndarray, pins: np.ndarray, order: np.ndarray) -> tuple[int, int]:
    """The best-ranked class whose pin is ``block`` (one obstacle's binaries), and its rank."""
    same = np.flatnonzero((pins.reshape(len(pins), -1) == block.ravel()).all(axis=1))
    rank = np.argsort(order)  # class -> rank
    best = same[np.argmin(rank[same])]
    return int(best), int(rank[best])


def trace(predictor, dataset, i: int, settings: OnlineSettings = TRACE_SETTINGS) -> Trace:
    """Problem ``i`` of ``dataset`` (a test split) through every stage (module docstring)."""
    config, scene = dataset.config, dataset.scene(i)
    scip = solve_micp(config, scene)
    if scip.status != OPTIMAL:
        raise ValueError(f"problem {i}: SCIP says {scip.status}; the walkthrough needs a feasible one")
    boxes = scene.boxes
    margins = face_margins(scip.x, boxes)
    held = np.asarray(scip.y) == 0
    dictionary = predictor.dictionary
    pins = dictionary.pins
    true_class = dictionary.labels(strategy_masks(scip.x, boxes, config=config))
    lp = predictor.obstacle_log_probs(scene)
    order = np.argsort(-lp, axis=1, kind="stable")
    pinned = PinnedProblem(config, scene.n_obstacles)
    pinned.load(scene)
    kept = screen_classes(lp, pins, boxes, pinned.screen, lp.shape[1])
    out = Trace(
        index=int(dataset.index[i]),
        scene=scene,
        scip_status=scip.status,
        scip_cost=float(scip.cost),
        scip_x=scip.x,
        label_cost=float(dataset.cost[i]),
        held=held,
        tight=held & (np.abs(margins) <= TIGHT_TOL),
        violated=margins < -TIGHT_TOL,
        true_class=np.asarray(true_class),
        images=render_queries(boxes[None], config.pos_max)[0],
        probs=np.exp(lp.astype(np.float64)),
        screened_alone=~np.isfinite(kept),
    )
    stream = GroupCandidates().stream(lp, pins, pinned.screen, boxes, settings)
    solved = 0
    for y, _, checked in stream:
        if solved == settings.max_solves or len(out.candidates) == settings.max_candidates:
            break
        picks = [_class_of(y[j], pins, order[j]) for j in range(scene.n_obstacles)]
        cand = Candidate([c for c, _ in picks], [r for _, r in picks], "", pre_checked=checked)
        sol = pinned.solve(y, None, checked)
        if "screened" in sol.info:
            cand.verdict, cand.reason = "screened", sol.info["screened"]
        elif sol.status != OPTIMAL:
            cand.verdict, cand.reason = sol.status, f"Clarabel: {sol.info.get('clarabel_status', '')}"
        else:
            problems = verify(config, scene, sol.x, sol.u)
            cand.cost, cand.x = float(sol.cost), sol.x
            cand.verdict = "rejected" if problems else "feasible"
            cand.reason = "; ".join(map(str, problems[:2])) if problems else "verifier accepts"
        out.candidates.append(cand)
        solved += cand.verdict != "screened"
        if cand.verdict == "feasible":
            out.answer = cand
            break
    res = online_solver(predictor, config, settings).solve(scene)
    out.solver_cost = float(res.cost) if res.feasible else float("nan")
    if out.answer is not None and not np.isclose(out.solver_cost, out.answer.cost, rtol=1e-9, atol=0):
        raise RuntimeError(
            f"problem {i}: the unrolled loop found cost {out.answer.cost}, the solver {out.solver_cost}"
        )
    return out


def pick(predictor, dataset, limit: int = 2000) -> int:
    """The first problem (position in ``dataset``) whose story shows every stage: the network's
    first candidate is not the answer (so the screen or a failed solve shows), and the answer
    found is SCIP's optimum (within 1e-6 relative); 0 if none of the first ``limit`` is."""
    config = dataset.config
    solver = online_solver(predictor, config, TRACE_SETTINGS)
    for i in range(min(limit, len(dataset))):
        scene = dataset.scene(i)
        res = solver.solve(scene)
        if not res.feasible or res.n_solves + res.n_screened < 2:
            continue
        if abs(res.cost - dataset.cost[i]) <= 1e-6 * abs(dataset.cost[i]):
            return i
    return 0


def stage_times(predictor, dataset, i: int, repeats: int) -> dict:
    """Median seconds of each stage of the online solve of problem ``i`` (the solver's defaults:
    10 ms budget), over ``repeats`` calls after a warm-up, and of SCIP (model build and solve)
    over ``max(3, repeats // 20)`` calls."""
    config, scene = dataset.config, dataset.scene(i)
    solver = online_solver(predictor, config)
    solver.warm_up(scene)
    fields = ("time_render", "time_network", "time_solves", "time_verify", "time_total")
    rows = {f: [] for f in fields}
    for _ in range(repeats):
        r = solver.solve(scene)
        for f in fields:
            rows[f].append(getattr(r, f))
    scip_build, scip_solve = [], []
    for _ in range(max(3, repeats // 20)):
        s = solve_micp(config, scene)
        scip_build.append(s.build_time)
        scip_solve.append(s.solve_time)
    out = {f.removeprefix("time_"): float(np.median(v)) for f, v in rows.items()}
    out["other"] = out["total"] - sum(out[k] for k in ("render", "network", "solves", "verify"))
    out |= {"scip_build": float(np.median(scip_build)), "scip_solve": float(np.median(scip_solve))}
    return out


def _face_text(held: np.ndarray, tight: np.ndarray) -> str:
    """One (obstacle, step) cell: the held faces' initials, a star on the tight ones."""
    return " ".join(FACE_NAMES[f][0].upper() + ("*" if tight[f] else "") for f in range(4) if held[f])


def strategy_table(t: Trace):
    """Per obstacle: SCIP's binaries read as faces held per step (initials, ``*`` tight), the
    faces its optimum must relax (its logical strategy), and its dictionary class."""
    import pandas as pd

    n_obs, n_steps = t.held.shape[:2]
    rows = {}
    for j in range(n_obs):
        cells = {f"knot {k + 1}": _face_text(t.held[j, k], t.tight[j, k]) for k in range(n_steps)}
        cells["faces relaxed"] = int(t.violated[j].sum())
        cells["tight rows"] = int(t.tight[j].sum())
        cells["class"] = int(t.true_class[j])
        rows[f"obstacle {j}"] = cells
    return pd.DataFrame(rows).T


def figure_problem(t: Trace, config):
    """The scene and SCIP's optimal trajectory; returns (figure, alternative text)."""
    import matplotlib.pyplot as plt

    from coco_core.systems.free_flyer.figures import plot_scene

    fig, ax = plt.subplots(figsize=(6.5, 5))
    plot_scene(
        ax, t.scene, t.scip_x, config, title=f"test problem {t.index}: SCIP's optimum, J* = {t.scip_cost:.4f}"
    )
    ax.legend(loc="lower right", fontsize=8)
    alt = (
        f"Test problem {t.index} on the {config.pos_max[0]:.2f} by {config.pos_max[1]:.2f} m table: "
        f"{t.scene.n_obstacles} numbered blue boxes, the start as a green dot, the goal as a red star, "
        f"and SCIP's globally optimal {config.n_steps}-step trajectory as black dots joined by lines "
        f"(cost {t.scip_cost:.4f})."
    )
    return fig, alt


def figure_strategy(t: Trace):
    """The logical strategy as a grid: obstacles as rows, steps as columns, each cell the faces
    SCIP's binaries hold (initials, ``*`` on a tight one), shaded by how many of that obstacle's
    faces the optimum lies beyond."""
    import matplotlib.pyplot as plt

    n_obs, n_steps = t.held.shape[:2]
    relaxed = t.violated.sum(axis=2)  # (obs, step): faces the knot lies beyond
    fig, ax = plt.subplots(figsize=(1.3 * n_steps + 2, 0.42 * n_obs + 1))
    ax.imshow(relaxed, cmap="Blues", vmin=0, vmax=8, aspect="auto")
    for j in range(n_obs):
        for k in range(n_steps):
            tight = t.tight[j, k].any()
            ax.text(
                k,
                j,
                _face_text(t.held[j, k], t.tight[j, k]) or "-",
                ha="center",
                va="center",
                fontsize=9,
                color="tab:red" if tight else "k",
                weight="bold" if tight else "normal",
            )
    ax.set_xticks(range(n_steps), [f"knot {k + 1}" for k in range(n_steps)])
    ax.set_yticks(range(n_obs), [f"box {j} (class {c})" for j, c in enumerate(t.true_class)])
    ax.set_title(
        "faces held per box and knot (L left, R right, B below, A above; * tight);\n"
        "shade: faces the optimum lies beyond (0-4), which the strategy relaxes",
        fontsize=9,
    )
    tight_at = [(j, k) for j, k in zip(*np.nonzero(t.tight.any(axis=2)))]
    alt = (
        f"A grid of {n_obs} boxes by {n_steps} knots. Each cell lists the faces SCIP's binaries hold "
        "for that box at that knot (L, R, B, A for left, right, below, above), shaded by how many faces "
        f"the optimal knot lies beyond. {int(t.held.sum())} faces are held in all and "
        f"{int(t.tight.sum())} of them are tight"
        + (": " + ", ".join(f"box {j} at knot {k + 1}" for j, k in tight_at) if tight_at else "")
        + "."
    )
    return fig, alt


def figure_images(t: Trace):
    """The network's input image of each obstacle (the queried box red, the others blue)."""
    import matplotlib.pyplot as plt

    n = len(t.images)
    fig, axes = plt.subplots(1, n, figsize=(1.7 * n, 2.0), squeeze=False)
    for j, (ax, im) in enumerate(zip(axes[0], t.images)):
        ax.imshow(im.transpose(1, 2, 0), origin="lower")
        ax.set(title=f"box {j}", xticks=[], yticks=[])
    h, w = t.images.shape[2:]
    alt = (
        f"{n} small images, one per box: the CNN's {w} by {h} pixel input for that box, a white "
        "table with every other box drawn blue and the queried box drawn red, rows from y and "
        "columns from x."
    )
    return fig, alt


def figure_ranked(t: Trace, k: int = 5):
    """Each obstacle's ``k`` best classes by the network's probability: green the class of
    SCIP's optimum, grey hatched a class the position screen rejects alone."""
    import matplotlib.pyplot as plt

    n = len(t.probs)
    cols = min(n, 4)
    rows = -(-n // cols)
    fig, axes = plt.subplots(rows, cols, figsize=(3.2 * cols, 2.1 * rows), squeeze=False)
    ranks_of_truth = []
    for j, ax in enumerate(axes.ravel()):
        if j >= n:
            ax.axis("off")
            continue
        top = np.argsort(-t.probs[j], kind="stable")[:k]
        truth = int(t.true_class[j])
        ranks_of_truth.append(
            int(np.flatnonzero(np.argsort(-t.probs[j], kind="stable") == truth)[0]) if truth >= 0 else -1
        )
        colors = ["tab:green" if c == truth else "0.7" if t.screened_alone[j, c] else "tab:blue" for c in top]
        hatch = ["//" if t.screened_alone[j, c] else "" for c in top]
        bars = ax.bar(range(len(top)), t.probs[j, top], color=colors)
        for b, h in zip(bars, hatch):
            b.set_hatch(h)
        ax.set_xticks(range(len(top)), [str(c) for c in top], fontsize=7)
        ax.set(ylim=(0, 1), title=f"box {j}", xlabel="class" if j >= n - cols else "")
        if j % cols == 0:
            ax.set_ylabel("probability")
    fig.tight_layout()
    first = sum(r == 0 for r in ranks_of_truth)
    alt = (
        f"{n} small bar charts, one per box, of the network's probability for its {k} best classes "
        f"(class ids under the bars). The class of SCIP's optimum is green: it is the network's first "
        f"choice for {first} of the {n} boxes; classes the position screen rules out on their own are "
        "grey and hatched."
    )
    return fig, alt


def figure_candidates(t: Trace, config, at_most: int = 6):
    """The candidates in the order they were tried: each over the scene, its trajectory when it
    was solved, titled with its verdict and why."""
    import matplotlib.pyplot as plt

    from coco_core.systems.free_flyer.figures import plot_scene

    shown = t.candidates[:at_most]
    fig, axes = plt.subplots(1, len(shown), figsize=(4.6 * len(shown), 3.9), squeeze=False)
    for n, (ax, c) in enumerate(zip(axes[0], shown)):
        off = [f"box {j}: choice {r + 1}" for j, r in enumerate(c.ranks) if r]
        plot_scene(ax, t.scene, c.x, config)
        cost = f", J = {c.cost:.4f}" if np.isfinite(c.cost) else ""
        ax.set_title(
            f"candidate {n + 1}: {c.verdict}{cost}\n{c.reason}\n"
            + ("all first choices" if not off else ", ".join(off[:3])),
            fontsize=8,
        )
    fig.tight_layout()
    said = []
    for n, c in enumerate(shown):
        moved = sum(r > 0 for r in c.ranks)
        which = "all first choices" if not moved else f"{moved} box(es) on a lower-ranked class"
        drawn = " and its trajectory is drawn" if c.x is not None else ""
        said.append(f"candidate {n + 1} ({which}) is {c.verdict} ({c.reason}){drawn}")
    alt = (
        f"{len(shown)} panels, the candidates in the order the online solver tried them, each over "
        "the scene: " + "; ".join(said) + "."
    )
    return fig, alt


def figure_answer(t: Trace, config):
    """CoCo's answer beside SCIP's optimum, over the scene."""
    import matplotlib.pyplot as plt

    from coco_core.systems.free_flyer.figures import plot_scene

    fig, ax = plt.subplots(figsize=(6.5, 5))
    plot_scene(ax, t.scene, t.scip_x, config)
    a = t.answer
    ax.plot(a.x[:, 0], a.x[:, 1], "o--", color="tab:orange", mfc="none", ms=9, label="CoCo")
    ratio = a.cost / t.scip_cost
    ax.set_title(f"CoCo J = {a.cost:.4f}, SCIP J* = {t.scip_cost:.4f} (J / J* = {ratio:.6f})", fontsize=9)
    ax.legend(loc="lower right", fontsize=8)
    gap = float(np.abs(a.x - t.scip_x).max())
    alt = (
        f"The scene with SCIP's optimal trajectory (black dots) and CoCo's answer (orange open circles, "
        f"dashed) on top of it: the knots differ by at most {gap:.2g} m and the costs are {a.cost:.4f} "
        f"and {t.scip_cost:.4f}, a ratio of {ratio:.6f}."
    )
    return fig, alt


STAGES = (
    ("render", "render images"),
    ("network", "network and enumeration"),
    ("solves", "pinned solves"),
    ("verify", "verifier"),
    ("other", "loading, bookkeeping"),
)


def figure_times(seconds: dict, cap_ms: float = 10.0):
    """Left: the median time of each stage of CoCo's answer; right: CoCo's whole answer beside
    SCIP's model build and solve, with the control period."""
    import matplotlib.pyplot as plt

    ms = {k: v * 1e3 for k, v in seconds.items()}
    fig, (a, b) = plt.subplots(1, 2, figsize=(12, 2.8), gridspec_kw={"width_ratios": [1.2, 1]})
    names = [label for _, label in STAGES]
    a.barh(names, [ms[k] for k, _ in STAGES], color="tab:blue")
    a.invert_yaxis()
    a.set(xlabel="median time [ms]", title=f"CoCo's stages (total {ms['total']:.2f} ms)")
    b.barh(["CoCo", "SCIP"], [ms["total"], 0], color="tab:blue", label="CoCo, end to end")
    b.barh(["SCIP"], [ms["scip_build"]], color="0.6", label="SCIP: build the model")
    b.barh(["SCIP"], [ms["scip_solve"]], left=[ms["scip_build"]], color="tab:red", label="SCIP: solve")
    b.axvline(cap_ms, color="k", ls="--", lw=1)
    b.invert_yaxis()
    b.set(xlabel="median time [ms]", title=f"beside SCIP (dashed: the {cap_ms:g} ms control period)")
    b.legend(fontsize=7, loc="lower right")
    fig.tight_layout()
    parts = ", ".join(f"{label} {ms[k]:.3f} ms" for k, label in STAGES)
    alt = (
        f"Two horizontal bar charts of median times. Left, CoCo's stages on this problem: {parts}; "
        f"{ms['total']:.2f} ms in all. Right, CoCo's {ms['total']:.2f} ms beside SCIP's "
        f"{ms['scip_build']:.1f} ms to build its model and {ms['scip_solve']:.1f} ms to solve it, with a "
        f"dashed line at the {cap_ms:g} ms control period."
    )
    return fig, alt


def main(argv: list[str] | None = None) -> int:
    import argparse

    from coco_core.learn.checkpoint import load_predictor
    from coco_core.reproduction import machine_line as machine
    from coco_core.systems.free_flyer.data import load_dataset

    ap = argparse.ArgumentParser(prog="python -m coco_core.systems.free_flyer.walkthrough")
    ap.add_argument("--data", type=Path, default=Path("data/paper"))
    ap.add_argument("--model", type=Path, default=Path("models/paper/coco.pt"))
    ap.add_argument("--repeats", type=int, default=200, help="timed online solves (SCIP: 1/20 of them)")
    ap.add_argument("--out", type=Path, required=True, help="JSON: the problem picked and its stage times")
    args = ap.parse_args(argv)
    predictor = load_predictor(args.model)
    test = load_dataset(args.data, "test")
    i = pick(predictor, test)
    t = trace(predictor, test, i)
    rep = {
        "data": str(args.data),
        "model": str(args.model),
        "position": i,
        "problem": t.index,
        "candidates": len(t.candidates),
        "solved": t.n_solved,
        "answer_cost": None if t.answer is None else t.answer.cost,
        "scip_cost": t.scip_cost,
        "repeats": args.repeats,
        "seconds": stage_times(predictor, test, i, args.repeats),
        "machine": machine(),
    }
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps(rep, indent=1) + "\n")
    print(json.dumps(rep, indent=1))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
