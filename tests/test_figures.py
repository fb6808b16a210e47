"""The free-flyer's Figure 3 (``coco_core/systems/free_flyer/figures.py``) on small synthetic
tables: the panels with and without the repair rows, the alternative text, the side-by-side
table of the repair against the CNN."""

from __future__ import annotations

import matplotlib

matplotlib.use("Agg")

import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402
import pandas as pd  # noqa: E402
import pytest  # noqa: E402

from coco_core.systems.free_flyer import figures  # noqa: E402
from coco_core.systems.free_flyer.figures import CNN_LABEL, REPAIR_LABEL  # noqa: E402


def _table(repair: bool) -> pd.DataFrame:
    """Two horizons (5 and 11 steps) x three obstacle counts, distinct values per row."""
    rows = []
    for steps in (5, 11):
        for k, obstacles in enumerate((6, 8, 12)):
            base = dict(steps=steps, obstacles=obstacles, n=100, solves_mean=2.0, time_median_ms=1.0)
            rows.append(
                base
                | dict(
                    method=CNN_LABEL,
                    feasible_within_cap=0.95 - 0.05 * k - 0.01 * steps,
                    optimal_share_of_feasible=0.80 - 0.10 * k - 0.01 * steps,
                    time_p90_ms=2.0 + k,
                )
            )
            if repair:
                rows.append(
                    base
                    | dict(
                        method=REPAIR_LABEL,
                        feasible_within_cap=0.99 - 0.02 * k - 0.001 * steps,
                        optimal_share_of_feasible=0.97 - 0.03 * k - 0.001 * steps,
                        time_p90_ms=4.0 + k,
                    )
                )
    rows.append(
        dict(
            steps=5,
            obstacles=8,
            n=100,
            method="CoCo (fixed-size)",
            feasible_within_cap=0.5,
            optimal_share_of_feasible=0.5,
            time_p90_ms=9.0,
        )
    )
    return pd.DataFrame(rows)


def _lines(ax) -> dict[str, tuple[np.ndarray, np.ndarray, str]]:
    return {
        line.get_label(): (np.asarray(line.get_xdata()), np.asarray(line.get_ydata()), line.get_linestyle())
        for line in ax.get_lines()
    }


@pytest.mark.parametrize("repair", [False, True])
def test_figure3_draws_the_cnn_the_reference_and_the_repair_when_present(repair):
    table = _table(repair)
    fig = figures.figure3(table)
    try:
        feasible, optimal, heat = fig.axes[:3]
        cnn11 = table[(table["method"] == CNN_LABEL) & (table["steps"] == 11)]
        got = _lines(feasible)
        x, y, style = got["ours, N = 11"]
        assert style == "-" and list(x) == [6, 8, 12]
        np.testing.assert_allclose(y, cnn11["feasible_within_cap"])
        assert got["reference, N = 11"][2] == "--"
        np.testing.assert_allclose(
            got["reference, N = 11"][1], figures.REFERENCE_GENERALIZATION.loc[11].to_numpy()
        )
        assert "fixed-size CoCo" in got
        x, y, style = _lines(optimal)["ours, N = 11"]
        assert style == "-"
        np.testing.assert_allclose(y, cnn11["optimal_share_of_feasible"])
        labels = set(got) | set(_lines(optimal))
        assert ("+ repair, N = 11" in labels) == repair
        if repair:
            rep11 = table[(table["method"] == REPAIR_LABEL) & (table["steps"] == 11)]
            for ax, column in ((feasible, "feasible_within_cap"), (optimal, "optimal_share_of_feasible")):
                x, y, style = _lines(ax)["+ repair, N = 11"]
                assert style == ":" and list(x) == [6, 8, 12]
                np.testing.assert_allclose(y, rep11[column])
                # the horizon's colour, the CNN's line and the repair's
                colors = {line.get_label(): line.get_color() for line in ax.get_lines()}
                assert colors["+ repair, N = 11"] == colors["ours, N = 11"]
        # the heat map is the CNN's only: one annotation per CNN cell, the repair's absent
        texts = sorted(t.get_text() for t in heat.texts)
        cnn = table[table["method"] == CNN_LABEL]
        assert texts == sorted(f"{v:.3f}" for v in cnn["feasible_within_cap"])
        assert "(b)" in optimal.get_title() and "(c)" in heat.get_title()
    finally:
        plt.close(fig)


def test_figure3_alt_describes_every_panel_and_the_repair_ranges():
    plain = figures.figure3_alt(_table(False))
    both = figures.figure3_alt(_table(True))
    for text in (plain, both):
        assert "three panels" in text and all(p in text for p in ("(a)", "(b)", "(c)"))
        assert "optimal share" in text and "heat map" in text
        # the CNN's 11-step ranges of both line panels, fewest to most obstacles
        assert "11 steps from 0.840 at 6 obstacles to 0.740 at 12 (reference 0.708 to 0.498)" in text
        assert "11 steps from 0.690 at 6 obstacles to 0.490 at 12" in text
    assert "repair" not in plain
    assert "repair" in both
    assert "11 steps from 0.979 at 6 obstacles to 0.939 at 12" in both  # feasible
    assert "11 steps from 0.959 at 6 obstacles to 0.899 at 12" in both  # optimal share
    assert both.startswith(plain.split(" (c)")[0])


def test_generalization_repair_table_sets_the_repair_beside_the_cnn():
    assert figures.generalization_repair_table(_table(False)) is None
    table = _table(True)
    side = figures.generalization_repair_table(table)
    assert list(side.index) == [(s, o) for s in (5, 11) for o in (6, 8, 12)]
    assert list(side.columns) == [
        (heading, label)
        for heading in ("feasible within 10 ms", "optimal share of feasible", "p90 ms")
        for label in (CNN_LABEL, REPAIR_LABEL)
    ]
    for method in (CNN_LABEL, REPAIR_LABEL):
        rows = table[table["method"] == method].set_index(["steps", "obstacles"]).sort_index()
        for column, heading in figures.REPAIR_COLUMNS.items():
            np.testing.assert_allclose(side[(heading, method)].to_numpy(), rows[column].to_numpy())
    # a cell the CNN has and the repair lacks is left out, not filled in
    short = table.drop(table.index[(table["method"] == REPAIR_LABEL) & (table["obstacles"] == 12)])
    assert 12 not in figures.generalization_repair_table(short).index.get_level_values("obstacles")


def test_the_figure_labels_are_the_evaluations():
    from coco_core.systems.free_flyer import evaluate

    assert figures.REPAIR_LABEL == evaluate.REPAIR_LABEL
