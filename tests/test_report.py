"""The notebook helpers, the output layout, the notebook cleaner and the HTML check."""

import json
import os
import subprocess
import sys
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import pandas as pd  # noqa: E402
import pytest  # noqa: E402

from coco_core import layout, report  # noqa: E402
from coco_core.systems.free_flyer.train import same_outcome  # noqa: E402
from tools import htmlcheck  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]


def test_layout_is_one_definition_for_python_and_make():
    assert report.artifact_paths("paper")["results"] == Path("results")
    assert report.artifact_paths("ci")["figures"] == Path("figures/ci")
    out = subprocess.run(
        [sys.executable, str(ROOT / "coco_core" / "layout.py"), "ci"],
        capture_output=True,
        text=True,
        check=True,
    ).stdout.split()
    assert dict(a.split(":=") for a in out) == {
        k.upper(): v.as_posix() for k, v in layout.artifact_paths("ci").items()
    }
    make = subprocess.run(
        ["make", "-s", "-C", str(ROOT), "-n", "-p", "PROFILE=ci", "env"], capture_output=True, text=True
    ).stdout
    assert "RESULTS := results/ci" in make and "NOTEBOOKS := build/notebooks/ci" in make


def test_notebook_setup_from_the_notebooks_folder(monkeypatch, tmp_path):
    monkeypatch.chdir(ROOT / "notebooks")
    monkeypatch.delenv(report.PROFILE_ENV, raising=False)
    fig_dir = ROOT / "figures" / "unit-test-profile"
    try:
        paths = report.notebook_setup("unit-test-profile")
        assert Path.cwd() == ROOT
        assert paths == report.artifact_paths("unit-test-profile")
        assert paths["figures"].is_dir() and paths["results"].is_dir()
    finally:
        for d in (fig_dir, ROOT / "results" / "unit-test-profile"):
            if d.is_dir():
                d.rmdir()


def test_notebook_setup_refuses_another_profile_than_ci_asks(monkeypatch):
    monkeypatch.setenv(report.PROFILE_ENV, "ci")
    with pytest.raises(RuntimeError, match="paper"):
        report.notebook_setup("paper")


def test_show_saves_and_closes(tmp_path):
    fig, ax = plt.subplots()
    ax.plot([0, 1], [1, 0])
    report.show(
        fig, tmp_path / "sub" / "f.png", "A falling line from the top left to the bottom right", dpi=50
    )
    assert (tmp_path / "sub" / "f.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    assert not plt.fignum_exists(fig.number)


@pytest.mark.parametrize("alt", [None, "", "a plot", "figures/fig2.png", "   "])
def test_a_figure_without_a_description_is_refused(tmp_path, alt):
    fig, _ = plt.subplots()
    with pytest.raises(ValueError, match="alternative text"):
        report.show(fig, tmp_path / "f.png", alt)
    plt.close(fig)


def test_image_bundle_carries_the_alt_text_for_png_and_gif(tmp_path):
    from PIL import Image

    alt = 'Two bars, "a" taller than b, on a white ground'
    Image.new("RGB", (4, 4), "white").save(tmp_path / "a.png")
    Image.new("RGB", (4, 4), "white").save(tmp_path / "a.gif")
    data, meta = report.image_bundle(tmp_path / "a.png", alt)
    assert meta == {"image/png": {"alt": alt}} and data["text/plain"] == alt
    data, meta = report.image_bundle(tmp_path / "a.gif", alt)
    assert 'alt="Two bars, &quot;a&quot; taller' in data["text/html"] and meta == {}


def test_image_alts_reads_png_metadata_and_html_img(tmp_path):
    outputs = [
        {
            "output_type": "display_data",
            "data": {"image/png": "AAAA"},
            "metadata": {"image/png": {"alt": "x y"}},
        },
        {"output_type": "display_data", "data": {"image/png": "AAAA"}, "metadata": {}},
        {
            "output_type": "display_data",
            "data": {"text/html": '<img src="data:," alt="a robot moving between grey boxes to a star">'},
        },
    ]
    path = tmp_path / "n.ipynb"
    path.write_text(json.dumps(_notebook(outputs)))
    assert report.image_alts(path) == ["x y", None, "a robot moving between grey boxes to a star"]
    problems = htmlcheck.alt_problems(report.image_alts(path), "in the notebook")
    assert len(problems) == 2  # "x y" is too short to describe anything, None is missing


def _notebook(outputs):
    return {
        "cells": [
            {
                "cell_type": "code",
                "source": "x",
                "metadata": {"papermill": {"duration": 1.5}},
                "outputs": outputs,
            }
        ],
        "metadata": {"papermill": {"start_time": "2026-01-01"}, "kernelspec": {}},
        "nbformat": 4,
        "nbformat_minor": 5,
    }


def test_clean_notebook_drops_timestamps_and_stderr_and_refuses_errors(tmp_path):
    src, dst = tmp_path / "a.ipynb", tmp_path / "b.ipynb"
    keep = {"output_type": "stream", "name": "stdout", "text": "ok"}
    src.write_text(
        json.dumps(_notebook([keep, {"output_type": "stream", "name": "stderr", "text": "/abs/path"}]))
    )
    report.clean_notebook(src, dst)
    nb = json.loads(dst.read_text())
    assert "papermill" not in nb["metadata"] and "papermill" not in nb["cells"][0]["metadata"]
    assert nb["cells"][0]["outputs"] == [keep]
    first = dst.read_bytes()
    report.clean_notebook(src, dst)
    assert dst.read_bytes() == first
    src.write_text(json.dumps(_notebook([{"output_type": "error", "ename": "KeyError"}])))
    with pytest.raises(ValueError, match="KeyError"):
        report.clean_notebook(src, dst)


def test_clean_notebook_makes_styler_tables_stable(tmp_path):
    """Two renders of the same Styler differ in their random table ids and the repr's address;
    cleaned, they are the same bytes."""
    style = pd.DataFrame({"a": [1.5, 2.5]}).style.format("{:.1f}")
    outs = []
    for k in range(2):
        html = (
            style._repr_html_() if k else pd.DataFrame({"a": [1.5, 2.5]}).style.format("{:.1f}")._repr_html_()
        )
        data = {"text/html": html.splitlines(keepends=True), "text/plain": f"<Styler at 0x7f{k}abc>"}
        src, dst = tmp_path / f"s{k}.ipynb", tmp_path / f"d{k}.ipynb"
        src.write_text(
            json.dumps(_notebook([{"output_type": "execute_result", "data": data, "metadata": {}}]))
        )
        report.clean_notebook(src, dst)
        outs.append(dst.read_bytes())
    assert outs[0] == outs[1] and b"T_cell0" in outs[0] and b"0x7f" not in outs[0]


def test_prepared_notebooks_run_on_the_profile_and_hold_no_outputs(tmp_path):
    """What nbval executes in `make test`: the committed notebook with papermill's parameter
    cell after its parameters cell, and no output of the paper run left in it."""
    src = ROOT / "notebooks" / "01_dataset.ipynb"
    (dst,) = report.prepare_notebooks([src], tmp_path / "nbval", "ci")
    assert dst == tmp_path / "nbval" / src.name
    before, after = json.loads(src.read_text()), json.loads(dst.read_text())
    tags = [c["metadata"].get("tags", []) for c in after["cells"]]
    i = next(k for k, t in enumerate(tags) if "parameters" in t)
    assert "injected-parameters" in tags[i + 1] and 'profile = "ci"' in "".join(
        after["cells"][i + 1]["source"]
    )
    assert len(after["cells"]) == len(before["cells"]) + 1
    code = [c for c in after["cells"] if c["cell_type"] == "code"]
    assert all(c["outputs"] == [] and c["execution_count"] is None for c in code)
    assert [
        c["source"] for c in after["cells"] if "injected-parameters" not in c["metadata"].get("tags", [])
    ] == [c["source"] for c in before["cells"]]


def test_committed_notebooks_are_executed_on_paper_with_every_figure_inline():
    for path in sorted((ROOT / "notebooks").glob("0*.ipynb")):
        nb = json.loads(path.read_text())
        code = [c for c in nb["cells"] if c["cell_type"] == "code"]
        assert all(c["execution_count"] for c in code), path.name
        assert 'profile = "paper"' in "".join(code[0]["source"])
        shows = sum(
            "report.show(" in "".join(c["source"]) or "report.show_image(" in "".join(c["source"])
            for c in code
        )
        assert shows >= 1 and htmlcheck.expected_images(path) == shows, path.name
        assert "papermill" not in nb["metadata"]


def test_refit_outcome_ignores_only_wall_clock_measurements():
    old = {"val_top1": 0.5, "train_seconds": 3.0, "inference_ms_per_scene": 0.8, "n_train": 10}
    assert same_outcome(old, {**old, "train_seconds": 4.1, "inference_ms_per_scene": 0.9})
    assert not same_outcome(old, {**old, "val_top1": 0.51})


@pytest.mark.skipif(htmlcheck.find_browser() is None, reason="no Chromium on PATH (apt-get install chromium)")
def test_html_check_fails_a_broken_image_or_a_missing_alt_and_passes_a_good_page(tmp_path):
    import base64
    import io

    fig, ax = plt.subplots(figsize=(6, 4), facecolor="tab:blue")
    ax.plot([0, 1], [0, 1])
    buf = io.BytesIO()
    fig.savefig(buf, format="png")
    plt.close(fig)
    png = base64.b64encode(buf.getvalue()).decode()
    good, bad = tmp_path / "good.html", tmp_path / "bad.html"
    alt = "A blue square with one diagonal line from corner to corner"
    good.write_text(
        f'<html><body><h1>title</h1><img src="data:image/png;base64,{png}" alt="{alt}"></body></html>'
    )
    no_alt = tmp_path / "no_alt.html"
    no_alt.write_text(f'<html><body><h1>title</h1><img src="data:image/png;base64,{png}"></body></html>')
    stand_in = tmp_path / "stand_in.html"
    stand_in.write_text(
        f'<html><body><img src="data:image/png;base64,{png}" '
        f'alt="{htmlcheck.NBCONVERT_NO_ALT}"></body></html>'
    )
    bad.write_text('<html><body><h1>title</h1><img src="data:image/png;base64,AAAA"></body></html>')
    blank = tmp_path / "blank.html"
    blank.write_text("<html><body></body></html>")
    browser = htmlcheck.find_browser()
    work = tmp_path / "work"
    work.mkdir()
    assert htmlcheck.check_page(browser, good, None, tmp_path / "good.png", work) == []
    for page in (no_alt, stand_in):
        problems = htmlcheck.check_page(browser, page, None, tmp_path / "alt.png", work)
        assert any("alternative text" in p for p in problems), page.name
    problems = htmlcheck.check_page(browser, bad, None, tmp_path / "bad.png", work)
    assert any("did not load" in p for p in problems)
    problems = htmlcheck.check_page(browser, blank, None, tmp_path / "blank.png", work)
    assert any("blank" in p for p in problems) and any("no image" in p for p in problems)


@pytest.mark.skipif(htmlcheck.find_browser() is None, reason="no Chromium on PATH (apt-get install chromium)")
def test_html_check_takes_the_screenshot_again_when_the_probe_run_wrote_none(tmp_path, monkeypatch):
    """The probe and the screenshot share one Chromium start; a Chromium that writes no
    screenshot beside --dump-dom gets a second start for it, and the page is still checked."""
    blank = tmp_path / "blank.html"
    blank.write_text("<html><body></body></html>")
    real, calls = htmlcheck._chromium, []

    def no_shot_with_dom(browser, profile_dir, *args, **kw):
        if "--dump-dom" in args:
            args = tuple(a for a in args if not a.startswith("--screenshot="))
        calls.append(args)
        return real(browser, profile_dir, *args, **kw)

    monkeypatch.setattr(htmlcheck, "_chromium", no_shot_with_dom)
    work = tmp_path / "work"
    work.mkdir()
    problems = htmlcheck.check_page(htmlcheck.find_browser(), blank, None, tmp_path / "blank.png", work)
    assert len(calls) == 2 and any(a.startswith("--screenshot=") for a in calls[1])
    assert (tmp_path / "blank.png").is_file()
    assert any("blank" in p for p in problems) and any("no image" in p for p in problems)


def test_html_check_without_a_browser_skips_with_a_message(monkeypatch, capsys, tmp_path):
    monkeypatch.setattr(htmlcheck, "find_browser", lambda: None)
    assert htmlcheck.main([str(tmp_path / "x.html")]) == 0
    assert "SKIPPED" in capsys.readouterr().err
    assert htmlcheck.main([str(tmp_path / "x.html"), "--require-browser"]) == 1


if os.environ.get("COCO_NOTEBOOK_PROFILE"):  # pragma: no cover - nbval sets it; unit tests must not
    raise RuntimeError("unit tests run without COCO_NOTEBOOK_PROFILE")
