"""The notebooks' shared tooling: the profile a notebook runs on, showing and saving figures,
and the notebook commands of the Makefile (``python -m coco_core.report clean-notebook|
prepare-notebooks``). Each system's own tables and figures live with it
(:mod:`coco_core.systems.free_flyer.figures`)."""

from __future__ import annotations

import json
import os
from pathlib import Path

from coco_core.layout import artifact_paths

#: set by `make test`: notebooks executed under nbval must run on this profile (CI runs ci data)
PROFILE_ENV = "COCO_NOTEBOOK_PROFILE"


def repository_root(start: Path | None = None) -> Path:
    """The folder holding ``coco_core/layout.py`` and ``pyproject.toml``: ``start`` (default
    the working directory) or the nearest folder above it."""
    start = Path.cwd() if start is None else Path(start)
    for folder in (start, *start.resolve().parents):
        if (folder / "pyproject.toml").is_file() and (folder / "coco_core" / "layout.py").is_file():
            return folder
    raise FileNotFoundError(f"no coco repository at or above {start}")


def _kernel():
    """The IPython kernel shell when running inside Jupyter or papermill, else None."""
    try:
        from IPython import get_ipython
    except ImportError:
        return None
    ip = get_ipython()
    return ip if ip is not None and getattr(ip, "kernel", None) is not None else None


def notebook_setup(profile: str) -> dict[str, Path]:
    """A notebook's first cell: work from the repository root (papermill and nbval start the
    kernel in the notebook's folder), show figures inline when running in a kernel, create the
    profile's figures and results folders; returns :func:`artifact_paths` of ``profile``.

    When the environment variable ``COCO_NOTEBOOK_PROFILE`` is set (``make test`` sets it to
    ``ci``), a different ``profile`` is an error, so CI can never run a notebook on other data.
    """
    want = os.environ.get(PROFILE_ENV)
    if want and want != profile:
        raise RuntimeError(f"{PROFILE_ENV}={want} but the notebook's profile is {profile!r}")
    root = repository_root()
    if root.resolve() != Path.cwd().resolve():
        os.chdir(root)
    kernel = _kernel()
    if kernel is not None:
        kernel.run_line_magic("matplotlib", "inline")
    paths = artifact_paths(profile)
    paths["figures"].mkdir(parents=True, exist_ok=True)
    paths["results"].mkdir(parents=True, exist_ok=True)
    return paths


#: the shortest alternative text a figure may carry (a few words saying what it shows)
MIN_ALT_WORDS = 6


def check_alt(alt: str) -> str:
    """``alt`` stripped, if it reads as a description (at least :data:`MIN_ALT_WORDS` words,
    not a file name); a figure without one is an error, so none reaches the HTML pages bare."""
    text = " ".join(str(alt or "").split())
    if len(text.split()) < MIN_ALT_WORDS or text.lower().endswith((".png", ".gif", ".jpg", ".svg")):
        raise ValueError(f"alternative text must describe the figure in words, got {alt!r}")
    return text


def show(fig, path: Path, alt: str, dpi: int = 130, **savefig_kw) -> None:
    """Save ``fig`` (a matplotlib figure, or anything with ``.figure``, e.g. a seaborn grid) to
    ``path`` and display that very file inline when running in a kernel, with ``alt`` (what the
    figure shows, in words) as its alternative text, so an executed notebook holds the image the
    figures folder holds. The figure is closed afterwards (the inline backend would otherwise
    show it a second time)."""
    import matplotlib.pyplot as plt

    alt = check_alt(alt)
    fig = getattr(fig, "figure", fig)
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    savefig_kw.setdefault("bbox_inches", "tight")
    fig.savefig(path, dpi=dpi, **savefig_kw)
    plt.close(fig)
    show_image(path, alt)


def image_bundle(path: Path, alt: str) -> tuple[dict, dict]:
    """The display data and metadata of an image file with its alternative text. A PNG is an
    ``image/png`` output whose metadata carries ``alt`` (the HTML template
    ``coco_core/templates/coco`` writes it into the ``<img>``; Jupyter's own readers get it as
    the output's ``text/plain``). A GIF goes in as an HTML ``<img>`` with its ``alt`` (nbconvert's
    HTML pages drop ``image/gif`` outputs)."""
    import base64
    import html

    alt = check_alt(alt)
    path = Path(path)
    data = base64.b64encode(path.read_bytes()).decode()
    if path.suffix.lower() == ".gif":
        tag = f'<img src="data:image/gif;base64,{data}" alt="{html.escape(alt, quote=True)}">'
        return {"text/html": tag, "text/plain": alt}, {}
    if path.suffix.lower() != ".png":
        raise ValueError(f"{path}: only PNG and GIF figures are shown")
    return {"image/png": data, "text/plain": alt}, {"image/png": {"alt": alt}}


def show_image(path: Path, alt: str) -> None:
    """Display an image file (a PNG, or a GIF animation a notebook wrote) inline, with ``alt``
    as its alternative text, when running in a kernel, so the executed notebook holds it."""
    alt = check_alt(alt)
    if _kernel() is None:
        return
    from IPython.display import display

    data, metadata = image_bundle(path, alt)
    display(data, raw=True, metadata=metadata)


def image_alts(notebook: Path) -> list[str | None]:
    """The alternative text of every image output of a notebook, in order (None: it has none).
    An ``<img>`` in an HTML output (an animation) counts with its ``alt`` attribute."""
    import re

    nb = json.loads(Path(notebook).read_text())
    alts = []
    for cell in nb["cells"]:
        for out in cell.get("outputs", []):
            data = out.get("data", {})
            for mime in ("image/png", "image/jpeg", "image/svg+xml", "image/gif"):
                if mime in data:
                    alts.append(out.get("metadata", {}).get(mime, {}).get("alt"))
                    break
            else:
                html_text = "".join(data.get("text/html", ""))
                for tag in re.findall(r"<img\b[^>]*>", html_text):
                    found = re.search(r'\balt="([^"]*)"', tag)
                    alts.append(found.group(1) if found else None)
    return alts


def clean_notebook(src: Path, dst: Path) -> None:
    """Copy an executed notebook without what changes on every run: papermill's timestamps and
    durations (notebook and cell metadata), stderr streams (warnings quote absolute paths), and
    the random table ids and memory addresses of pandas Stylers (``T_<uuid>``, ``at 0x...``),
    which become the cell's number. Outputs, images and execution counts stay; the result is
    byte-identical across reruns."""
    import re

    nb = json.loads(Path(src).read_text())
    nb["metadata"].pop("papermill", None)
    table_id = re.compile(r"(?<![0-9A-Za-z])T_[0-9a-f]{5}(?![0-9a-f])")
    address = re.compile(r" at 0x[0-9a-f]+>")
    for n, cell in enumerate(nb["cells"]):
        for key in ("papermill", "execution"):
            cell.get("metadata", {}).pop(key, None)
        if "outputs" in cell:
            stderr = ("stream", "stderr")
            cell["outputs"] = [o for o in cell["outputs"] if (o.get("output_type"), o.get("name")) != stderr]
            for out in cell["outputs"]:
                data = out.get("data", {})
                for mime, pattern, repl in (
                    ("text/html", table_id, f"T_cell{n}"),
                    ("text/plain", address, ">"),
                ):
                    if mime in data:
                        text = data[mime]
                        lines = [text] if isinstance(text, str) else text
                        lines = [pattern.sub(repl, line) for line in lines]
                        data[mime] = lines[0] if isinstance(text, str) else lines
    errors = [o for c in nb["cells"] for o in c.get("outputs", []) if o.get("output_type") == "error"]
    if errors:
        raise ValueError(f"{src}: {len(errors)} cell(s) failed: {errors[0].get('ename')}")
    Path(dst).write_text(json.dumps(nb, indent=1, ensure_ascii=False, sort_keys=True) + "\n")


def prepare_notebooks(sources: list[Path], out_dir: Path, profile: str) -> list[Path]:
    """Copies of ``sources`` in ``out_dir`` that run on ``profile``, not executed: papermill's
    parameter cell (``profile = ...``, tagged ``injected-parameters``) after each notebook's
    ``parameters`` cell, and every output and execution count cleared. ``make test`` hands them
    to nbval, so each notebook is executed once there (``papermill --prepare-only`` would do the
    same, one process per notebook)."""
    import nbformat
    from papermill.iorw import load_notebook_node
    from papermill.parameterize import parameterize_notebook

    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    written = []
    for src in map(Path, sources):
        nb = parameterize_notebook(load_notebook_node(str(src)), {"profile": profile})
        nb.metadata.pop("papermill", None)
        for cell in nb.cells:
            cell.metadata.pop("papermill", None)
            if cell.cell_type == "code":
                cell.outputs, cell.execution_count = [], None
        dst = out_dir / src.name
        nbformat.write(nb, dst)
        written.append(dst)
    return written


def main(argv: list[str] | None = None) -> int:
    import argparse

    ap = argparse.ArgumentParser(prog="python -m coco_core.report")
    ap.add_argument("which", choices=["clean-notebook", "prepare-notebooks"])
    ap.add_argument(
        "root",
        type=Path,
        nargs="+",
        help="the executed notebook (clean-notebook) or the notebooks",
    )
    ap.add_argument("--out", type=Path, required=True, help="output file (prepare-notebooks: folder)")
    ap.add_argument("--profile", default="ci", help="prepare-notebooks: the profile they run on")
    args = ap.parse_args(argv)
    if args.which == "prepare-notebooks":
        for path in prepare_notebooks(args.root, args.out, args.profile):
            print(path)
        return 0
    if len(args.root) != 1:
        ap.error(f"clean-notebook takes one notebook, got {len(args.root)}")
    args.out.parent.mkdir(parents=True, exist_ok=True)
    clean_notebook(args.root[0], args.out)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
