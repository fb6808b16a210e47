"""Where each profile's artifacts live: the one definition of the output layout.

``report.artifact_paths`` returns it, and the Makefile reads it at parse time
(``python coco_core/layout.py PROFILE`` prints ``NAME:=path`` assignments), so a folder is
named in one place. This module imports nothing outside the standard library, so the
Makefile can run it before the virtual environment exists.

The paper profile sits at the top level (``results/``, ``figures/``, notebooks executed in
place under ``notebooks/``, which is what the repository commits); every other profile gets a
subfolder, and its executed notebooks go to ``build/``.
"""

from __future__ import annotations

import sys
from pathlib import Path

#: the profile whose artifacts are committed and shown in the README
PAPER = "paper"


def artifact_paths(profile: str) -> dict[str, Path]:
    """data, models, results, figures, test cells (``gen``), executed notebooks, HTML pages."""
    top = profile == PAPER
    return {
        "data": Path("data") / profile,
        "models": Path("models") / profile,
        "results": Path("results") if top else Path("results") / profile,
        "figures": Path("figures") if top else Path("figures") / profile,
        "gen": Path("data") / "gen" if top else Path("data") / f"{profile}-gen",
        "notebooks": Path("notebooks") if top else Path("build") / "notebooks" / profile,
        "html": Path("build") / "html" if top else Path("build") / "html" / profile,
    }


def make_assignments(profile: str, prefix: str = "") -> str:
    """The layout as make variables: DATA, MODELS, RESULTS, FIGURES, GEN, NOTEBOOKS, HTML, each
    with ``prefix``. A profile holding ``%`` gives make patterns (``steps%`` -> ``data/steps%``)."""
    paths = artifact_paths(profile)
    return " ".join(f"{prefix}{k.upper()}:={v.as_posix()}" for k, v in paths.items())


if __name__ == "__main__":
    args = sys.argv[1:]
    if len(args) not in (1, 2) or not args[0].replace("-", "").replace("_", "").replace("%", "").isalnum():
        raise SystemExit("usage: python coco_core/layout.py PROFILE [VARIABLE_PREFIX]")
    print(make_assignments(*args))
