"""The free-flyer's tables and figures (Figures 2 and 3, the dataset, training), with the
numbers of the paper and of the authors' results they are compared with. The notebooks call
these; so do the tests. ``python -m coco_core.systems.free_flyer.figures strategies|dataset``
writes the strategy and dataset tables.

Numbers quoted from the paper and from the original authors' results live in
:data:`PAPER` and :data:`REFERENCE_GENERALIZATION` (facts to compare against, never results).
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pandas as pd

from coco_core.generic.strategies import keys as strategy_keys
from coco_core.systems.free_flyer.data import Dataset, load_dataset, read_manifest
from coco_core.systems.free_flyer.strategies import StrategyDictionary, strategy_masks

#: Workshop paper, Figure 2 / text (10,000 test problems, 5 steps, 8 obstacles, 10 ms cap).
PAPER = pd.DataFrame(
    [
        {
            "method": "MICP solver (Mosek, 10 ms cap)",
            "feasible_within_cap": 0.58,
            "optimal_share_of_feasible": 0.69,
        },
        {"method": "CoCo (CNN)", "feasible_within_cap": 0.87, "optimal_share_of_feasible": 0.80},
        {"method": "Regression", "feasible_within_cap": 0.49, "optimal_share_of_feasible": 0.57},
        {"method": "KNN", "feasible_within_cap": 0.29, "optimal_share_of_feasible": 0.53},
    ]
)


#: Our method labels -> the paper's rows.
PAPER_ROW = {
    "SCIP (10 ms cap)": "MICP solver (Mosek, 10 ms cap)",
    "SCIP (10 ms solver-time cap)": "MICP solver (Mosek, 10 ms cap)",
    "CoCo (CNN)": "CoCo (CNN)",
    "Regression": "Regression",
    "KNN": "KNN",
}


#: Original authors' notebook: success per (steps, obstacles), 500 problems per cell.
REFERENCE_GENERALIZATION = pd.DataFrame(
    [[0.928, 0.904, 0.920, 0.860, 0.848, 0.850, 0.858],
     [0.856, 0.864, 0.806, 0.790, 0.768, 0.724, 0.742],
     [0.806, 0.802, 0.726, 0.736, 0.718, 0.628, 0.652],
     [0.708, 0.666, 0.614, 0.622, 0.610, 0.564, 0.498]],
    index=pd.Index([5, 7, 9, 11], name="steps"),
    columns=pd.Index(range(6, 13), name="obstacles"),
)  # fmt: skip


#: Original authors' Python notebook, the same benchmark (10,000 test problems): success share
#: per method (their MICP solver capped at about 25 ms; their "success" is a feasible answer,
#: timed as network plus solver-reported time).
REFERENCE_FIGURE2 = pd.DataFrame(
    [
        {
            "method": "SCIP (10 ms cap)",
            "reference_method": "MICP solver (capped ~25 ms)",
            "reference_success": 0.987,
        },
        {"method": "CoCo (CNN)", "reference_method": "CoCo", "reference_success": 0.919},
        {"method": "Regression", "reference_method": "regression", "reference_success": 0.493},
        {"method": "KNN", "reference_method": "KNN", "reference_success": 0.486},
        {
            "method": "Global classifier",
            "reference_method": "global classifier (MLOPT)",
            "reference_success": 0.082,
        },
    ]
)

#: Original authors' dataset (90,000 training problems): per-obstacle strategy classes (Python
#: port; the Julia version had 516), distinct full 160-bit assignments, infeasible share of draws.
REFERENCE_DATASET = {"per_obstacle_classes": 458, "global_classes": 67217, "infeasible_share": 0.10}


def dataset_vs_reference(strategies: dict, summary: pd.DataFrame) -> pd.DataFrame:
    """Our strategy counts and infeasible share (from :func:`strategy_report` and
    :func:`dataset_summary`) beside the original authors'."""
    train = summary.set_index("split").loc["train"]
    ours = {
        "per_obstacle_classes": strategies["per_obstacle_classes"],
        "global_classes": strategies["global_classes"],
        "infeasible_share": float(train["infeasible_share"]),
    }
    return pd.DataFrame({"ours": ours, "reference": REFERENCE_DATASET})


def figure2_vs_reference(summary: pd.DataFrame) -> pd.DataFrame:
    """Our share feasible within 10 ms beside the original authors' notebook's success share."""
    ours = summary.set_index("method")["feasible_within_cap"]
    ref = REFERENCE_FIGURE2.set_index("method")
    return ref.assign(ours_feasible_within_10ms=ours.reindex(ref.index)).reset_index()


def dataset_summary(root: Path) -> pd.DataFrame:
    """Counts by split and status, with solve-time quantiles, from the manifest and shards."""
    from coco_core.systems.free_flyer.data import load_rows

    rows = load_rows(root)
    out = []
    for split, g in rows.groupby("split"):
        t = g["solve_time"].dropna() * 1e3
        out.append(
            {
                "split": split,
                "attempted": len(g),
                **{
                    f"n_{s}": int((g["status"] == s).sum())
                    for s in ("optimal", "infeasible", "time_limit", "error")
                },
                "infeasible_share": float((g["status"] == "infeasible").mean()),
                "solve_ms_median": float(t.median()),
                "solve_ms_p90": float(t.quantile(0.9)),
                "solve_ms_max": float(t.max()),
                "nodes_median": float(g["nodes"].median()),
            }
        )
    return pd.DataFrame(out)


def strategy_report(train: Dataset, test: Dataset) -> dict:
    """Per-obstacle and global class counts, unseen test strategies, Good-Turing mass."""
    masks = strategy_masks(train.x, train.obstacles, config=train.config)
    sd = StrategyDictionary.fit(masks, train.y)
    test_labels = sd.labels(strategy_masks(test.x, test.obstacles, config=test.config))
    train_global = set(strategy_keys(train.y))
    test_global = strategy_keys(test.y)
    return {
        "train_problems": len(train),
        "test_problems": len(test),
        "per_obstacle_classes": len(sd),
        "global_classes": len(train_global),
        "test_pairs_unseen_share": float(np.mean(test_labels < 0)),
        "test_problems_with_unseen_obstacle_share": float(np.mean((test_labels < 0).any(axis=1))),
        "test_global_unseen_share": float(np.mean([k not in train_global for k in test_global])),
        "good_turing_unseen_mass": sd.good_turing_unseen(),
        "classes_covering_90pct": int(np.searchsorted(np.cumsum(sd.counts) / sd.counts.sum(), 0.9) + 1),
    }


def paper_comparison(summary: pd.DataFrame) -> pd.DataFrame:
    """Our Figure-2 metrics beside the paper's."""
    ours = summary.set_index("method")
    paper = PAPER.set_index("method")
    rows = []
    for method in ours.index:
        p = PAPER_ROW.get(method)
        rows.append(
            {
                "method": method,
                "ours_feasible_within_10ms": ours.loc[method, "feasible_within_cap"],
                "ours_feasible_within_10ms_solver_time": ours.loc[method, "feasible_within_cap_solver_time"],
                "paper_feasible_within_10ms": paper.loc[p, "feasible_within_cap"] if p else np.nan,
                "ours_optimal_share": ours.loc[method, "optimal_share_of_feasible"],
                "paper_optimal_share": paper.loc[p, "optimal_share_of_feasible"] if p else np.nan,
                "ours_median_ms": ours.loc[method, "time_median_ms"],
            }
        )
    return pd.DataFrame(rows)


def figure2(per_problem: pd.DataFrame, cap_ms: float = 10.0):
    """(a) share feasible within the cap, (b) time distributions, (c) relative cost."""
    import matplotlib.pyplot as plt
    import seaborn as sns

    df = per_problem.copy()
    df["time_ms"] = df["time_total"] * 1e3
    df["within_cap"] = df["feasible"] & (df["time_ms"] <= cap_ms)
    order = list(dict.fromkeys(df["method"]))
    fig, axes = plt.subplots(1, 3, figsize=(15, 4.2))
    share = df.groupby("method", sort=False)["within_cap"].mean().reindex(order)
    sns.barplot(x=share.values * 100, y=share.index, ax=axes[0], color="tab:blue")
    axes[0].set(
        xlabel=f"feasible within {cap_ms:g} ms [%]", ylabel="", xlim=(0, 100), title="(a) feasibility"
    )
    for i, v in enumerate(share.values):
        axes[0].text(v * 100 + 1, i, f"{v:.1%}", va="center")
    sns.boxplot(
        data=df, x="time_ms", y="method", order=order, ax=axes[1], showfliers=False, color="tab:orange"
    )
    axes[1].axvline(cap_ms, color="k", ls="--", lw=1)
    axes[1].set(xscale="log", xlabel="wall time, end to end [ms]", ylabel="", title="(b) solve time")
    feas = df[df["feasible"]].copy()
    feas["ratio"] = feas["cost"] / feas["cost_opt"]
    sns.boxplot(
        data=feas,
        x="ratio",
        y="method",
        order=order,
        ax=axes[2],
        showfliers=True,
        color="tab:green",
        flierprops={"markersize": 2},
    )
    axes[2].set(xscale="log", xlabel="J / J* of the first feasible solution", ylabel="", title="(c) cost")
    for ax in axes[1:]:
        ax.set_yticklabels([])
    fig.tight_layout()
    return fig


def figure2_alt(per_problem: pd.DataFrame, cap_ms: float = 10.0) -> str:
    """Alternative text of :func:`figure2`: what each panel shows, with panel (a)'s shares
    read from the same per-problem table."""
    df = per_problem
    within = df["feasible"] & (df["time_total"] * 1e3 <= cap_ms)
    share = within.groupby(df["method"], sort=False).mean()
    bars = "; ".join(f"{m} {v:.1%}" for m, v in share.items())
    return (
        f"Figure 2, three panels, one row per method. (a) Bar chart of the share of the "
        f"{df.groupby('method').size().max():,} test problems solved feasibly within {cap_ms:g} ms "
        f"end to end: {bars}. (b) Box plots of the end-to-end wall time per problem on a log axis, "
        f"with the {cap_ms:g} ms cap as a dashed line. (c) Box plots, on a log axis, of the cost "
        "of each method's feasible solutions relative to the global optimum J/J* (1 is optimal)."
    )


#: Figure 3's method labels: the CNN, and the opt-in further row of ``make generalization
#: GEN_REPAIR=1`` (the evaluation writes the same names; tests check they agree).
CNN_LABEL = "CoCo (CNN)"
REPAIR_LABEL = "CoCo (CNN + repair)"


def _rows(table: pd.DataFrame, method: str) -> pd.DataFrame:
    return table[table["method"] == method]


def _span(g: pd.DataFrame, column: str) -> str:
    """``column`` from the fewest to the most obstacles of one horizon's rows ``g``."""
    g = g.sort_values("obstacles")
    return (
        f"from {g[column].iloc[0]:.3f} at {g['obstacles'].iloc[0]} obstacles "
        f"to {g[column].iloc[-1]:.3f} at {g['obstacles'].iloc[-1]}"
    )


def figure3(table: pd.DataFrame):
    """Figure 3 in three panels: (a) share feasible within the cap against the number of
    obstacles, the CNN (solid) and the reference (dashed) per horizon; (b) the optimal share of
    the feasible answers, the CNN (solid); (c) a heat map of the CNN's feasible shares. Rows of
    :data:`REPAIR_LABEL`, when ``table`` has them, are drawn dotted in (a) and (b), the colour
    of their horizon."""
    import matplotlib.pyplot as plt
    import seaborn as sns

    cnn = _rows(table, CNN_LABEL)
    repair = _rows(table, REPAIR_LABEL)
    fig, axes = plt.subplots(1, 3, figsize=(17, 4.4), gridspec_kw={"width_ratios": [1, 1, 1.1]})
    colors = {steps: f"C{i}" for i, steps in enumerate(sorted(set(cnn["steps"]) | set(repair["steps"])))}
    for steps, g in cnn.groupby("steps"):
        g = g.sort_values("obstacles")
        c = colors[steps]
        axes[0].plot(g["obstacles"], g["feasible_within_cap"], "o-", color=c, label=f"ours, N = {steps}")
        axes[1].plot(
            g["obstacles"], g["optimal_share_of_feasible"], "o-", color=c, label=f"ours, N = {steps}"
        )
        if steps in REFERENCE_GENERALIZATION.index:
            ref = REFERENCE_GENERALIZATION.loc[steps]
            axes[0].plot(ref.index, ref.values, "s--", color=c, alpha=0.6, label=f"reference, N = {steps}")
    for steps, g in repair.groupby("steps"):
        g = g.sort_values("obstacles")
        c = colors[steps]
        for ax, column in ((axes[0], "feasible_within_cap"), (axes[1], "optimal_share_of_feasible")):
            ax.plot(g["obstacles"], g[column], "^:", color=c, label=f"+ repair, N = {steps}")
    fixed = _rows(table, "CoCo (fixed-size)")
    if len(fixed):
        axes[0].plot(fixed["obstacles"], fixed["feasible_within_cap"], "k*", ms=12, label="fixed-size CoCo")
    axes[0].set(
        xlabel="obstacles",
        ylabel="feasible within the cap",
        ylim=(0, 1.02),
        title="(a) feasible within 10 ms, trained on 8 obstacles",
    )
    axes[1].set(
        xlabel="obstacles",
        ylabel="optimal share of the feasible answers",
        ylim=(0, 1.02),
        title="(b) optimal (J <= 1.001 J*) among the feasible",
    )
    for ax in axes[:2]:
        ax.legend(fontsize=7, ncol=2 if len(repair) else 1, loc="lower left")
    grid = cnn.pivot(index="steps", columns="obstacles", values="feasible_within_cap")
    sns.heatmap(grid, annot=True, fmt=".3f", vmin=0.5, vmax=1.0, cmap="viridis", ax=axes[2])
    axes[2].set(title="(c) CoCo (CNN): share feasible within 10 ms")
    fig.tight_layout()
    return fig


def figure3_alt(table: pd.DataFrame) -> str:
    """Alternative text of :func:`figure3`, every panel, with each horizon's range (and the
    repair rows' where ``table`` has them) read from ``table``."""
    cnn = _rows(table, CNN_LABEL)
    repair = _rows(table, REPAIR_LABEL)
    feasible, optimal = [], []
    for steps, g in cnn.groupby("steps"):
        ref = ""
        if steps in REFERENCE_GENERALIZATION.index:
            r = REFERENCE_GENERALIZATION.loc[steps]
            ref = f" (reference {r.iloc[0]:.3f} to {r.iloc[-1]:.3f})"
        feasible.append(f"{steps} steps {_span(g, 'feasible_within_cap')}{ref}")
        optimal.append(f"{steps} steps {_span(g, 'optimal_share_of_feasible')}")
    text = (
        "Figure 3, three panels. (a) Line plot of the share of test problems CoCo's CNN, trained "
        "on 8 obstacles, solves feasibly within 10 ms against the number of obstacles, one solid "
        "line per horizon and the original authors' results dashed in the same colour: "
        + "; ".join(feasible)
        + ". (b) Line plot of the optimal share of the CNN's feasible answers (cost within 0.1 % "
        "of the optimum) against the number of obstacles, one solid line per horizon (the "
        "reference reports none): " + "; ".join(optimal) + "."
    )
    if len(repair):
        rf = [f"{s} steps {_span(g, 'feasible_within_cap')}" for s, g in repair.groupby("steps")]
        ro = [f"{s} steps {_span(g, 'optimal_share_of_feasible')}" for s, g in repair.groupby("steps")]
        text += (
            " In (a) and (b) the CNN with relax-and-branch repair is a further dotted line with "
            "triangles per horizon, in the horizon's colour; feasible within 10 ms: "
            + "; ".join(rf)
            + "; optimal share of its feasible answers: "
            + "; ".join(ro)
            + "."
        )
    return text + (
        " (c) The CNN's feasible shares as an annotated heat map, horizons as rows and obstacle "
        "counts as columns."
    )


def generalization_vs_reference(table: pd.DataFrame) -> pd.DataFrame:
    """Ours and the reference side by side, one row per horizon, ``ours / reference`` columns."""
    cnn = _rows(table, CNN_LABEL).pivot(index="steps", columns="obstacles", values="feasible_within_cap")
    ref = REFERENCE_GENERALIZATION.reindex(index=cnn.index, columns=cnn.columns)
    return cnn.round(3).astype(str) + " / " + ref.astype(str)


#: the columns :func:`generalization_repair_table` sets side by side, and their headings
REPAIR_COLUMNS = {
    "feasible_within_cap": "feasible within 10 ms",
    "optimal_share_of_feasible": "optimal share of feasible",
    "time_p90_ms": "p90 ms",
}


def generalization_repair_table(table: pd.DataFrame) -> pd.DataFrame | None:
    """The repair row beside the CNN's, one row per (steps, obstacles) cell both have: for each
    of :data:`REPAIR_COLUMNS` the CNN's value and the repair's. ``None`` when ``table`` has no
    repair rows (``make generalization GEN_REPAIR=1`` adds them)."""
    repair = _rows(table, REPAIR_LABEL)
    if repair.empty:
        return None
    keys = ["steps", "obstacles"]
    cols = list(REPAIR_COLUMNS)
    both = _rows(table, CNN_LABEL)[keys + cols].merge(
        repair[keys + cols], on=keys, suffixes=("_cnn", "_repair"), validate="one_to_one"
    )
    out = pd.DataFrame(
        {
            (REPAIR_COLUMNS[c], label): both[f"{c}_{suffix}"].to_numpy()
            for c in cols
            for label, suffix in ((CNN_LABEL, "cnn"), (REPAIR_LABEL, "repair"))
        },
        index=pd.MultiIndex.from_frame(both[keys]),
    )
    return out.sort_index()


def _table_view(ax, config=None, title: str | None = None) -> None:
    """The table's extent (when ``config`` is given), equal axes, the title."""
    if config is not None:
        ax.set(xlim=(0, config.pos_max[0]), ylim=(0, config.pos_max[1]))
    ax.set_aspect("equal")
    if title:
        ax.set_title(title)


def plot_scene(ax, scene, x=None, config=None, title: str | None = None):
    """A scene with its boxes, start, goal and (optionally) a trajectory."""
    from matplotlib.patches import Rectangle

    for j, (x0, x1, y0, y1) in enumerate(scene.boxes):
        ax.add_patch(Rectangle((x0, y0), x1 - x0, y1 - y0, color="tab:blue", alpha=0.6))
        ax.text((x0 + x1) / 2, (y0 + y1) / 2, str(j), ha="center", va="center", color="w", fontsize=8)
    ax.plot(*scene.x0[:2], "go", label="start")
    ax.plot(*scene.xg[:2], "r*", ms=12, label="goal")
    if x is not None:
        ax.plot(x[:, 0], x[:, 1], "k.-", label="trajectory")
    _table_view(ax, config, title)


#: how a closed-loop step is drawn, by the controller's status
STATUS_COLOURS = {"planned": "k", "fallback": "tab:orange", "recover": "tab:green", "stop": "tab:red"}


def scenario_episode(results: Path, scenario: str, controller: str, episode: int) -> dict:
    """One episode of ``make closed-loop-scenarios`` (its JSONL record): ``steps`` as a
    DataFrame, plus the boxes and goal it started with, the end state, final goal and event."""
    path = Path(results) / "closed_loop_scenarios" / scenario / f"{controller}.jsonl"
    for line in path.read_text().splitlines():
        rec = json.loads(line)
        if rec["episode"] == episode:
            return {**rec, "steps": pd.DataFrame(rec["steps"])}
    raise KeyError(f"{path}: no episode {episode}")


def plot_scenario_episode(ax, ep: dict, config=None, upto: int | None = None, title: str | None = None):
    """A closed-loop episode: the starting boxes (blue), a box that appeared (red), the goal and
    a new goal (stars), the path coloured by each step's status (:data:`STATUS_COLOURS`), the
    boxes a recovery relaxed outlined in green; ``upto`` draws the first steps only (for
    animation frames)."""
    from matplotlib.patches import Rectangle

    def box(b, **kw):
        ax.add_patch(Rectangle((b[0], b[2]), b[1] - b[0], b[3] - b[2], **kw))

    for b in ep["boxes"]:
        box(b, color="tab:blue", alpha=0.5)
    steps = ep["steps"] if upto is None else ep["steps"].iloc[:upto]
    event = ep.get("event") or {}
    if "box" in event and (upto is None or upto > event["step"]):
        box(event["box"], color="tab:red", alpha=0.5)
    ax.plot(*ep["goal0"][:2], "*", color="tab:purple", ms=12, label="goal")
    if "goal" in event and (upto is None or upto > event["step"]):
        ax.plot(*event["goal"][:2], "*", color="tab:red", ms=12, label="new goal")
    x = np.array(list(steps["x"]) + ([ep["end"]] if upto is None else []))
    ax.plot(*x[0, :2], "go", label="start")
    for k, status in enumerate(steps["status"]):
        if k + 1 < len(x):
            ax.plot(x[k : k + 2, 0], x[k : k + 2, 1], ".-", color=STATUS_COLOURS.get(status, "grey"), lw=1.2)
        for j in steps["relaxed"].iloc[k] if "relaxed" in steps else ():
            b = (ep["boxes"] + ([event["box"]] if "box" in event else []))[j]
            box(b, fill=False, ec="tab:green", lw=2)
    _table_view(ax, config, title)


def learning_curves(models_dir: Path) -> pd.DataFrame:
    frames = []
    for path in sorted(Path(models_dir).glob("*.csv")):
        df = pd.read_csv(path)
        df["model"] = path.stem.split(".")[0]
        frames.append(df)
    return pd.concat(frames, ignore_index=True) if frames else pd.DataFrame()


def model_metrics(models_dir: Path) -> pd.DataFrame:
    rows = []
    for path in sorted(Path(models_dir).glob("*.metrics.json")):
        m = json.loads(path.read_text())
        rows.append(
            {"model": path.name.split(".")[0], **{k: v for k, v in m.items() if not isinstance(v, dict)}}
        )
    return pd.DataFrame(rows)


def main(argv: list[str] | None = None) -> int:
    import argparse

    ap = argparse.ArgumentParser(prog="python -m coco_core.systems.free_flyer.figures")
    ap.add_argument("which", choices=["strategies", "dataset"])
    ap.add_argument("root", type=Path, help="dataset folder")
    ap.add_argument("--out", type=Path, required=True, help="output file")
    args = ap.parse_args(argv)
    args.out.parent.mkdir(parents=True, exist_ok=True)
    if args.which == "strategies":
        rep = strategy_report(load_dataset(args.root, "train"), load_dataset(args.root, "test"))
        rep["dataset"] = str(args.root)
        rep["seed"] = read_manifest(args.root)["seed"]
        args.out.write_text(json.dumps(rep, indent=1) + "\n")
        print(json.dumps(rep, indent=1))
    else:
        df = dataset_summary(args.root)
        df.to_csv(args.out, index=False)
        print(df.T.to_string())
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
