"""The front door: ``CoCo(problem)``, ``.train(thetas)``, ``.solve(θ)``, ``.save`` / ``.load``.

``train`` labels every θ with SCIP to global optimality in the project's dataset store (parquet
shards with sha256, a journal that an interrupted run resumes from, one writer per folder),
skips and counts the infeasible ones, extracts the strategies and trains a ranker.
``solve`` is the generic online solver on the compiled problem: θ -> one forward pass -> pinned
convex solves until one passes the verifier, which evaluates the user's own constraints with
cvxpy. No status says more than is known: ``feasible`` is a verified point (not a certificate
of global optimality), ``no_candidate`` means every candidate failed (nothing is proved about
the problem), ``time_limit`` that the budget ran out first.
"""

from __future__ import annotations

import json
import math
import tempfile
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from coco_core.cvx.compile import VIOLATION_TOL
from coco_core.cvx.system import CvxpySystem, ListedSystem
from coco_core.files import write_text_atomic
from coco_core.systems.base import Theta

#: the ranker kinds ``train`` takes: the paper's classifier over whole strategies, the
#: regression of the binaries, and nearest neighbours
KINDS = ("coco", "regression", "knn")
MODEL_FILE, META_FILE = "ranker.npz", "coco.json"


@dataclass
class CoCoResult:
    """One answer of :meth:`CoCo.solve`. ``value``: the objective at the returned point,
    evaluated by cvxpy's own expression (NaN without a point); ``variables``: every Variable
    of the problem by name; ``time_s``: wall clock, end to end; ``late``: the verified point
    came back after the budget (the online solver's ``late``)."""

    status: str
    value: float = float("nan")
    variables: dict[str, np.ndarray] = field(default_factory=dict)
    time_s: float = 0.0
    n_solves: int = 0
    late: bool = False
    reason: str = ""


class CoCo:
    """CoCo on a cvxpy problem with named Parameters θ and boolean Variables.

    ``CoCo(problem)`` compiles the problem once (a clear ValueError when the standard form
    cannot take it); ``tol`` is the largest constraint violation a feasible answer may have.
    """

    def __init__(self, problem, tol: float = VIOLATION_TOL):
        self.problem = problem
        self.system = CvxpySystem(problem, tol=tol)
        self.ranker = None
        self.report: dict | None = None
        self._solvers: dict = {}

    # ---- θ in
    @property
    def parameter_names(self) -> tuple[str, ...]:
        return tuple(p.name for p in self.system.params)

    def check_theta(self, theta) -> Theta:
        """One θ (a dict or a pandas Series of name -> value) as checked arrays."""
        if hasattr(theta, "to_dict") and not isinstance(theta, dict):
            theta = theta.to_dict()
        if not isinstance(theta, dict):
            raise ValueError(f"θ must be a dict of parameter name -> value, got {type(theta).__name__}")
        return self.system.check_theta(theta)

    def _thetas(self, thetas) -> list[Theta]:
        if hasattr(thetas, "to_dict") and hasattr(thetas, "columns"):  # a DataFrame
            names = set(self.parameter_names)
            cols = set(map(str, thetas.columns))
            if cols != names:
                raise ValueError(
                    f"the DataFrame needs one column per Parameter: missing {sorted(names - cols)}, "
                    f"unknown {sorted(cols - names)}"
                )
            thetas = thetas.to_dict("records")
        if isinstance(thetas, dict):
            raise ValueError("train takes a list of θ dicts or a DataFrame, not one dict")
        out = []
        for i, t in enumerate(thetas):
            try:
                out.append(self.check_theta(t))
            except ValueError as exc:
                raise ValueError(f"θ number {i}: {exc}") from None
        if not out:
            raise ValueError("train needs at least one θ")
        return out

    # ---- offline
    def train(
        self,
        thetas,
        kind: str = "coco",
        *,
        data: str | Path | None = None,
        workers: int = 1,
        scheduler: str | None = None,
        minutes: float = 2.0,
        max_epochs: int = 2000,
        hidden: tuple[int, ...] = (32, 32, 32),
        seed: int = 0,
        progress: bool = True,
    ) -> dict:
        """Label ``thetas`` with SCIP, extract the strategies, train a ranker of ``kind``.

        ``thetas``: a list of {name: value} dicts or a DataFrame with one column per Parameter.
        ``data``: the dataset folder (default: a folder under the system's temporary directory
        named by the problem's and the θ's sha256, so a rerun after an interruption resumes
        and a finished one is not solved again). ``workers`` processes solve in parallel, or
        ``scheduler`` (a dask.distributed address) sends the solves to a cluster. Training
        stops at ``minutes``, ``max_epochs`` or when the validation accuracy stalls; with
        ``minutes`` out of reach it is deterministic (seeded by ``seed``).
        Returns (and keeps as :attr:`report`) what was done."""
        from coco_core.generic.dataset import GROUND_TRUTH, generate, load_problems
        from coco_core.generic.predictors import train_kind
        from coco_core.learn.train_loop import MlpTrainSettings

        if kind not in KINDS:
            raise ValueError(f"unknown kind {kind!r}; one of {', '.join(KINDS)}")
        if not (isinstance(workers, int) and workers >= 1):
            raise ValueError(f"workers must be an integer >= 1, got {workers!r}")
        if not (isinstance(minutes, (int, float)) and math.isfinite(minutes) and minutes > 0):
            raise ValueError(f"minutes must be a positive number, got {minutes!r}")
        if not (isinstance(max_epochs, int) and max_epochs >= 1):
            raise ValueError(f"max_epochs must be an integer >= 1, got {max_epochs!r}")
        settings = MlpTrainSettings(
            hidden=tuple(int(h) for h in hidden),
            minutes=float(minutes),
            max_epochs=max_epochs,
            seed=int(seed),
        )
        listed_thetas = self._thetas(thetas)  # every θ checked before anything is written
        X = np.stack([self.system.flat(t) for t in listed_thetas])
        shift, scale = X.mean(axis=0), X.std(axis=0)
        scale = np.where(scale > 1e-12 * np.maximum(1.0, np.abs(shift)), scale, 1.0)
        listed = ListedSystem(self.system, listed_thetas)
        if data is None:
            key = f"{self.system.compiled.sha256[:12]}-{listed.thetas_sha256[:12]}"
            data = Path(tempfile.gettempdir()) / "coco-cvxpy" / key
        data = Path(data)
        t0 = time.perf_counter()
        n = len(listed_thetas)
        split = generate(
            listed,
            data,
            "train",
            n,
            seed=0,
            shard_size=1000,
            settings=GROUND_TRUTH,
            progress=progress,
            max_index=n,
            workers=workers,
            scheduler=scheduler,
        )
        t_label = time.perf_counter() - t0
        counts: dict[str, int] = {}
        for sh in split["shards"]:
            for k, v in sh["counts"].items():
                counts[k] = counts.get(k, 0) + v
        listed.feature_shift, listed.feature_scale = shift, scale
        problems, _ = load_problems(data, "train", listed)
        if len(problems) == 0:
            raise ValueError(f"none of the {n} θ has a certified optimum ({counts}): nothing to learn from")
        t1 = time.perf_counter()
        with tempfile.TemporaryDirectory() as tmp:
            ranker = train_kind(kind, data, Path(tmp) / MODEL_FILE, settings, system=listed)
        ranker.meta["config"] = self.system.config_dict()
        ranker.meta["data"] = str(data)
        self.system.feature_shift, self.system.feature_scale = shift, scale
        self.ranker, self._solvers = ranker, {}
        from coco_core.generic.strategies import keys

        self.report = {
            "kind": kind,
            "n_thetas": n,
            "statuses": counts,
            "n_optimal": len(problems),
            "n_infeasible": counts.get("infeasible", 0),
            "n_skipped": n - len(problems),
            "n_strategies": len(set(keys(problems.y))),
            "label_s": round(t_label, 3),
            "train_s": round(time.perf_counter() - t1, 3),
            "data": str(data),
            "training": ranker.meta.get("log", {}),
        }
        if progress:
            r = self.report
            print(
                f"CoCo.train: {r['n_optimal']} of {n} θ optimal ({r['n_infeasible']} infeasible skipped), "
                f"{r['n_strategies']} strategies, {kind} trained in {r['train_s']:.1f} s",
                flush=True,
            )
        return self.report

    # ---- online
    def solver(self, budget: float = 0.010, max_solves: int | None = None, **settings):
        """The online solver for these settings (built once, then cached); ``settings``: more
        fields of :class:`coco_core.online.search.OnlineSettings` (``best_of``,
        ``stop_confidence``, ``extra_solves``, ...)."""
        from coco_core.online.solver import OnlineSolver, settings_for

        if self.ranker is None:
            raise ValueError("no model yet: call train(thetas) or CoCo.load(path, problem) first")
        if not (isinstance(budget, (int, float)) and math.isfinite(budget) and budget > 0):
            raise ValueError(f"budget must be a positive number of seconds, got {budget!r}")
        if max_solves is not None and not (isinstance(max_solves, int) and max_solves >= 1):
            raise ValueError(f"max_solves must be an integer >= 1, got {max_solves!r}")
        key = (float(budget), max_solves, tuple(sorted(settings.items())))
        if key not in self._solvers:
            changes = {"time_budget": float(budget), **settings}
            if max_solves is not None:
                changes["max_solves"] = max_solves
            self._solvers[key] = OnlineSolver(
                self.system, self.ranker, settings_for(self.ranker, self.system, **changes)
            )
        return self._solvers[key]

    def solve(self, theta, budget: float = 0.010, max_solves: int | None = None, **settings) -> CoCoResult:
        """CoCo on one θ (a dict of parameter name -> value). A feasible answer is also left in
        the problem's Variables (``x.value``), as ``problem.solve`` would. ``settings``: see
        :meth:`solver`."""
        t0 = time.perf_counter()
        try:
            solver = self.solver(budget, max_solves, **settings)
        except TypeError as exc:  # an unknown setting
            raise ValueError(f"unknown online setting: {exc}") from None
        th = self.check_theta(theta)
        a = solver.solve(th)
        if a.z is None:
            return CoCoResult(a.status, time_s=time.perf_counter() - t0, n_solves=a.n_solves, reason=a.reason)
        value = self.system.cost(th, a.z, a.y)
        _, variables, _, _ = self.system._point(th, a.z, a.y)
        self.system.store_point(variables, th)
        return CoCoResult(
            a.status, value, variables, time.perf_counter() - t0, a.n_solves, bool(a.late), a.reason
        )

    # ---- files
    def save(self, path: str | Path) -> Path:
        """The model folder: the ranker (``ranker.npz`` with its sha256) and ``coco.json``
        (the problem's fingerprint, the feature scaling, the tolerance, the training report)."""
        if self.ranker is None:
            raise ValueError("nothing to save: train first")
        path = Path(path)
        path.mkdir(parents=True, exist_ok=True)
        self.ranker.save(path / MODEL_FILE)
        meta = {
            "problem_sha256": self.system.compiled.sha256,
            "parameters": {p.name: list(p.shape) for p in self.system.params},
            "feature_shift": self.system.feature_shift.tolist(),
            "feature_scale": self.system.feature_scale.tolist(),
            "tol": self.system.tol,
            "report": self.report,
        }
        write_text_atomic(path / META_FILE, json.dumps(meta, indent=1))
        return path

    @classmethod
    def load(cls, path: str | Path, problem) -> CoCo:
        """A saved model for ``problem``; refused when the problem compiles to another form."""
        from coco_core.generic.predictors import load_ranker

        path = Path(path)
        if not (path / META_FILE).is_file():
            raise ValueError(f"{path} holds no CoCo model ({META_FILE} missing): save one with CoCo.save")
        meta = json.loads((path / META_FILE).read_text())
        coco = cls(problem, tol=meta.get("tol", VIOLATION_TOL))
        if meta["problem_sha256"] != coco.system.compiled.sha256:
            raise ValueError(
                f"the model in {path} was trained for another problem (its standard form differs): "
                "train a new one"
            )
        coco.system.feature_shift = np.array(meta["feature_shift"], float)
        coco.system.feature_scale = np.array(meta["feature_scale"], float)
        coco.ranker = load_ranker(path / MODEL_FILE)
        coco.report = meta.get("report")
        return coco
