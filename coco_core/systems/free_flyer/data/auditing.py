"""The audit: a random sample re-solved with SCIP's default settings, cost and status compared
with the stored rows."""

from __future__ import annotations

import warnings
from pathlib import Path

import numpy as np

from coco_core.systems.free_flyer.config import FreeFlyerConfig
from coco_core.systems.free_flyer.data.load import load_rows, read_manifest
from coco_core.systems.free_flyer.micp import ScipSettings, solve_micp
from coco_core.systems.free_flyer.problem import Scene


def audit(root: Path, sample: int = 200, seed: int = 0, progress: bool = True) -> dict:
    """Re-solve a random sample with SCIP's default settings; compare cost and status."""
    from coco_core.progress import progress as show

    manifest = read_manifest(root)
    if not manifest.get("complete"):
        warnings.warn(
            f"{root}: the dataset is unfinished (manifest not complete): auditing only the shards "
            "written so far; run `python -m coco_core.systems.free_flyer.data generate` again to finish it",
            stacklevel=2,
        )
    cfg = FreeFlyerConfig.from_dict(manifest["config"])
    rows = load_rows(root)
    rng = np.random.default_rng(seed)
    pick = rng.choice(len(rows), size=min(sample, len(rows)), replace=False)
    settings = ScipSettings(preset="default", gap=1e-6, time_limit=120.0)
    worst, disagree = 0.0, []
    for i in show(pick, desc="audit", disable=not progress):
        r = rows.iloc[int(i)]
        scene = Scene(np.array(r["x0"]), np.array(r["xg"]), np.stack(r["obstacles"]), cfg)
        sol = solve_micp(cfg, scene, settings)
        if sol.status != r["status"]:
            disagree.append(
                {"index": int(r["index"]), "split": r["split"], "stored": r["status"], "now": sol.status}
            )
        elif sol.optimal:
            worst = max(worst, abs(sol.cost - r["cost"]) / max(1.0, abs(sol.cost)))
    return {
        "complete": bool(manifest.get("complete")),
        "sample": len(pick),
        "seed": seed,
        "max_rel_cost_diff": worst,
        "status_disagreements": disagree,
        "settings": settings.to_dict(),
    }
