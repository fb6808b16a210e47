"""The free-flyer on the problem interface: a thin adapter over this package's modules.

It reads :class:`~.problem.Structure`/:class:`~.problem.Formulation` (the single source of the
free-flyer's constraints), samples with :func:`~.sampler.sample_scene` and verifies with
:func:`~.verify.verify`. θ = (x0, xg, boxes) for a fixed number of boxes; the per-obstacle
decomposition is its :meth:`groups`. Its standard form is the structure's
(:meth:`~.problem.Structure.standard_form`, the one SCIP model the free-flyer's datasets were
labelled under); the form needs θ-free matrices, so the ``"tight"`` big-M (which depends on the
boxes) is refused when the form is first asked for.

Online (:func:`online_solver`, the one online solver) its hooks give: scenes with any number
of boxes, one :class:`~.pinned.PinnedProblem` per box count, the position screen as the group
screen (so the enumeration walks only clash-free combinations), the attempt on a candidate, and
the screen's proof that no strategy holds (the start breaks every face of a box).
"""

from __future__ import annotations

import dataclasses
import time
from functools import cached_property

import numpy as np

from coco_core.online.search import OnlineSettings
from coco_core.online.solver import OnlineSolver
from coco_core.status import INFEASIBLE, OPTIMAL
from coco_core.systems.base import Groups, Param, StandardForm, System, Theta, Vectors, Verdict
from coco_core.systems.free_flyer.config import FreeFlyerConfig
from coco_core.systems.free_flyer.pinned import PinnedProblem
from coco_core.systems.free_flyer.problem import Formulation, Scene, Structure
from coco_core.systems.free_flyer.sampler import SamplerConfig, sample_scene
from coco_core.systems.free_flyer.verify import verify


class FreeFlyer(System):
    name = "free_flyer"

    def __init__(
        self, config: FreeFlyerConfig | None = None, sampler: SamplerConfig | None = None, **changes
    ):
        config = (
            (config or FreeFlyerConfig()).replace(**changes) if changes else (config or FreeFlyerConfig())
        )
        self.config, self.sampler = config, sampler or SamplerConfig()
        k = config.n_obstacles
        self._params = (Param("x0", (4,)), Param("xg", (4,)), Param("boxes", (k, 4)))

    @cached_property
    def structure(self) -> Structure:
        return Structure(self.config, self.config.n_obstacles)

    @property
    def params(self) -> tuple[Param, ...]:
        return self._params

    @property
    def form(self) -> StandardForm:
        return self.structure.standard_form()

    def scene(self, theta: Theta) -> Scene:
        return Scene(theta["x0"], theta["xg"], theta["boxes"], self.config)

    def vectors(self, theta: Theta) -> Vectors:
        return Formulation(self.config, self.scene(theta), self.structure).vectors()

    def sample(self, seed: int, index: int) -> Theta:
        sc = sample_scene(index, seed, self.config, self.sampler)
        return {"x0": sc.x0, "xg": sc.xg, "boxes": sc.boxes}

    def check_theta(self, theta: dict) -> Theta:
        theta = dict(theta)
        theta.setdefault("xg", self.config.goal)
        out = self.check_shapes(theta)
        self.scene(out)  # raises ValueError saying what to fix
        return out

    def verify(self, theta: Theta, z: np.ndarray, y: np.ndarray) -> Verdict:
        x, u = self.structure.layout.split(np.asarray(z, float))
        found = verify(self.config, self.scene(theta), x, u)
        if found:
            return Verdict(False, max(v.amount for v in found), "; ".join(map(str, found[:3])))
        return Verdict(True)

    def cost(self, theta: Theta, z: np.ndarray, y: np.ndarray) -> float:
        return Formulation(self.config, self.scene(theta), self.structure).cost(np.asarray(z, float))

    def decode(self, z: np.ndarray, y: np.ndarray) -> dict[str, np.ndarray]:
        x, u = self.structure.layout.split(np.asarray(z, float))
        c = self.config
        return {"x": x, "u": u, "y": np.rint(np.asarray(y)).astype(int).reshape(c.n_obstacles, c.n_steps, 4)}

    def groups(self) -> Groups:
        """One group per obstacle: the 4 N face binaries of box j (they share one dictionary)."""
        per = self.config.n_steps * 4
        return Groups(
            tuple(np.arange(per * j, per * (j + 1)) for j in range(self.config.n_obstacles)), kind="obstacle"
        )

    def config_dict(self) -> dict:
        return {"config": self.config.to_dict()}

    def command(self, name: str) -> str:
        """Its own commands: the profiles' datasets, the CNN and baselines, Figures 2 and 3."""
        return {
            "generate": "coco_core.systems.free_flyer.data.cli:GENERATE",
            "train": "coco_core.systems.free_flyer.train:TRAIN",
            "evaluate": "coco_core.systems.free_flyer.evaluate:EVALUATE",
        }[name]

    def line_codec(self) -> str:
        """Scene lines (any number of boxes) and the CNN checkpoint's solver."""
        return "coco_core.systems.free_flyer.lines:SCENE_LINES"

    # ---- the online solver's hooks (coco_core.online.solver)
    def check_ranker(self, ranker) -> None:
        check_predictor_config(ranker, self.config)

    def online_problem(self, theta) -> Scene:
        """A scene (any number of boxes) as given, or θ of this system's parameters."""
        return theta if isinstance(theta, Scene) else self.scene(self.check_theta(theta))

    def ranker_inputs(self, problem: Scene) -> Scene:
        return problem

    def problem_size(self, problem: Scene) -> int:
        return problem.n_obstacles

    def pinned_solver(self, size=None) -> PinnedProblem:
        return PinnedProblem(self.config, self.config.n_obstacles if size is None else size)

    def group_screen(self, pinned: PinnedProblem):
        return pinned.screen

    def group_data(self, problem: Scene) -> np.ndarray:
        return problem.boxes

    def candidate_attempt(self, pinned: PinnedProblem, problem: Scene):
        """The pinned solve (which screens y unless the stream did) and the verifier on its
        trajectories."""
        config, solve, clock, nan = self.config, pinned.solve, time.perf_counter, float("nan")

        def attempt(y, checked: bool) -> tuple:
            ts = clock()
            sol = solve(y, None, checked)
            tm = clock()
            decided = sol.status in (OPTIMAL, INFEASIBLE)
            # the fields of Tried, as a plain tuple (this runs per candidate)
            if "screened" in sol.info:
                return True, False, nan, None, "", decided, tm - ts, 0.0, sol.solve_time
            if not sol.optimal:
                return False, False, nan, None, sol.status, decided, tm - ts, 0.0, sol.solve_time
            ok = not verify(config, problem, sol.x, sol.u)
            tv = clock() - tm
            return False, ok, sol.cost, sol, "" if ok else "verifier", decided, tm - ts, tv, sol.solve_time

        return attempt

    def proves_infeasible(self, pinned: PinnedProblem) -> str | None:
        if pinned.screen is not None and pinned.screen.proves_infeasible():
            return "the start breaks every face of a box: no strategy holds"
        return None

    def answer_point(self, point, y) -> dict:
        return {"x": point.x, "u": point.u, "y": y}  # point: the pinned solve's Solution


def check_predictor_config(predictor, config: FreeFlyerConfig) -> None:
    """Raise ValueError if the predictor was built for another problem than ``config`` (another
    horizon, dt, table, cost...): its strategies would not fit the solver's problem. The
    obstacle count is not compared (a predictor checks the count it can take on each call)."""
    if not isinstance(config, FreeFlyerConfig):
        raise TypeError(f"config must be a FreeFlyerConfig, got {type(config).__name__}")
    theirs = getattr(predictor, "config", None)
    if not isinstance(theirs, FreeFlyerConfig):
        return  # a predictor without a config (a test oracle) is taken on trust
    a, b = dataclasses.asdict(theirs), dataclasses.asdict(config)
    diff = [f"{k}: predictor {a[k]!r} != solver {b[k]!r}" for k in a if k != "n_obstacles" and a[k] != b[k]]
    if diff:
        raise ValueError(
            "the predictor was trained for another problem than the solver's config ("
            + "; ".join(diff)
            + "): load the model trained for this config, or build the solver with the model's config"
        )


def online_solver(
    predictor, config: FreeFlyerConfig, settings: OnlineSettings = OnlineSettings()
) -> OnlineSolver:
    """The online solver of the free-flyer: any predictor (CoCo's per-obstacle ranker, or one
    giving whole assignments) on scenes of ``config`` with any number of boxes. The
    predictor's config must match ``config`` (ValueError otherwise)."""
    return OnlineSolver(FreeFlyer(config), predictor, settings)
