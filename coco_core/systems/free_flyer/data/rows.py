"""The free-flyer's row codec: the row schema, one scene's row from its SCIP solution, and
what a profile's dataset is a function of; the store (:mod:`coco_core.store`) does the rest."""

from __future__ import annotations

from pathlib import Path

import pyarrow as pa

from coco_core import __version__
from coco_core.solvers import Solution
from coco_core.status import ERROR
from coco_core.store import generate as store
from coco_core.store.codec import RowCodec
from coco_core.systems.free_flyer.data.profiles import SPLITS, Profile
from coco_core.systems.free_flyer.micp import solve_micp
from coco_core.systems.free_flyer.problem import Scene, Structure
from coco_core.systems.free_flyer.sampler import sample_scene

TIMING_COLUMNS = ("solve_time", "build_time")


SCHEMA = pa.schema(
    [
        ("index", pa.int64()),
        ("x0", pa.list_(pa.float64())),
        ("xg", pa.list_(pa.float64())),
        ("obstacles", pa.list_(pa.list_(pa.float64()))),
        ("status", pa.string()),
        ("cost", pa.float64()),
        ("x", pa.list_(pa.list_(pa.float64()))),
        ("u", pa.list_(pa.list_(pa.float64()))),
        ("y", pa.list_(pa.int8())),
        ("solve_time", pa.float64()),
        ("build_time", pa.float64()),
        ("nodes", pa.int64()),
        ("gap", pa.float64()),
        ("error", pa.string()),
    ]
)


def row(index: int, scene: Scene, sol: Solution | None, error: str | None = None) -> dict:
    """A dataset row: every SCHEMA column, from a scene and its solution (None: not solved)."""
    point = sol is not None and sol.has_point
    out = {
        "index": index,
        "x0": scene.x0.tolist(),
        "xg": scene.xg.tolist(),
        "obstacles": scene.boxes.tolist(),
        "status": ERROR if sol is None else sol.status,
        "cost": float(sol.cost) if point else None,
        "x": sol.x.tolist() if point else None,
        "u": sol.u.tolist() if point else None,
        "y": sol.y.ravel().astype(int).tolist() if point else None,
        "solve_time": float("nan") if sol is None else float(sol.solve_time),
        "build_time": float("nan") if sol is None else float(sol.build_time),
        "nodes": 0 if sol is None else int(sol.nodes),
        "gap": float(sol.gap) if point else None,
        "error": error,
    }
    assert list(out) == SCHEMA.names
    return out


def solver_info(profile: Profile) -> dict:
    import pyscipopt

    return {
        "name": "SCIP",
        "version": str(pyscipopt.Model().version()),
        "pyscipopt": pyscipopt.__version__,
        "settings": profile.scip.to_dict(),
    }


def profile_header(profile: Profile) -> dict:
    """What a dataset is a function of; a resume or a loader refuses anything else."""
    return {
        "profile": profile.name,
        "seed": profile.seed,
        "config": profile.config.to_dict(),
        "sampler": profile.sampler.to_dict(),
        "targets": {s: profile.target(s) for s in SPLITS},
        "shard_size": profile.shard_size,
        "solver": solver_info(profile),
        **({"mix": profile.sampler.mix()} if profile.sampler.p_overlap or profile.sampler.p_find_obs else {}),
    }


class FreeFlyerRows(RowCodec):
    """The free-flyer's row codec: problem i of a split is ``sample_scene(i, (seed, split_id))``
    under the profile's config and sampler, solved by SCIP with the profile's settings."""

    layout = "profiles"
    schema = SCHEMA
    splits = tuple(SPLITS)
    row_keys = ("seed", "config", "sampler", "solver")

    def __init__(self, profile: Profile):
        self.profile, self.shard_size = profile, profile.shard_size

    def header(self) -> dict:
        return profile_header(self.profile)

    def stamp(self) -> dict:
        return {"package_version": __version__}

    def scene(self, split: str, index: int) -> Scene:
        p = self.profile
        return sample_scene(index, (p.seed, SPLITS[split]), p.config, p.sampler)

    def solve(self, split: str, index: int) -> dict:
        cfg, scene = self.profile.config, self.scene(split, index)
        key = (cfg, scene.n_obstacles)
        if key not in _STRUCTURES:
            _STRUCTURES[key] = Structure(cfg, scene.n_obstacles)
        return row(index, scene, solve_micp(cfg, scene, self.profile.scip, _STRUCTURES[key]))

    def error_row(self, split: str, index: int, reason: str) -> dict:
        return row(index, self.scene(split, index), None, reason)

    def check_row(self, split: str, index: int, row: dict) -> None:
        scene = self.scene(split, index)
        drawn = (scene.x0.tolist(), scene.xg.tolist(), scene.boxes.tolist())
        if (row["x0"], row["xg"], row["obstacles"]) != drawn:
            raise ValueError(
                f"row {index} of {split} holds another scene than this profile draws at that index: "
                "the dataset the rows come from is not the one its manifest describes"
            )


#: the constraint structure per (config, obstacle count), built once per process
_STRUCTURES: dict = {}


def generate(
    profile: Profile,
    out: Path,
    workers: int = 2,
    scheduler: str | None = None,
    progress: bool = True,
    rows_from: Path | None = None,
) -> dict:
    """Generate (or resume) a profile's dataset in ``out``; returns the manifest. ``rows_from``:
    a dataset of the same scenes and SCIP settings (another size of the profile: the committed
    ``data/paper`` for ``ci``) whose rows are taken where it has them."""
    targets = {s: profile.target(s) for s in SPLITS}
    codec = FreeFlyerRows(profile)
    return store.generate(codec, out, targets, workers, scheduler, progress=progress, rows_from=rows_from)
