"""CoCo as a receding-horizon controller: one verified plan per step, and a safe input always.

::

    ctl = Controller.load()                        # the committed path-safe CoCo model
    ctl.reset(obstacles=boxes, goal=xg)            # boxes [[x_min, x_max, y_min, y_max], ...]
    u, info = ctl.step(x)                          # measured state (4,) -> input (2,)

Every step plans from the measured state (the planner: CoCo online, SCIP, any predictor on the
online harness), the shifted previous strategy a candidate beside the network's (after its
first candidate, by default: see :class:`Controller`). A new plan is taken only once the
*continuation* it implies passes :func:`check_continuation`: its inputs applied to the measured
state under the exact zero-order-hold dynamics, then braking to rest, stay on the table, within
the velocity and input bounds, and out of every box along the whole continuous path (the exact
check of :func:`~coco_core.systems.free_flyer.verify.path_depth`, whatever formulation the planner used). With
``terminal="rest"`` a plan ends at rest, so "the rest of the last plan, then stay" is itself a
verified continuation: when no new plan comes within the budget, the controller follows it
(status ``"fallback"``), re-checked from the measured state. Status ``"stop"``: no verified
continuation exists (no plan yet, the last one no longer safe from where the robot is, or a
state truly inside a box or beyond a bound): the input brakes toward rest (or, when braking
straight is not verified safe, follows the first verified evasive manoeuvre), and
``info["safe"]`` says whether that continuation was verified.

Tolerance: a measured state within :data:`STATE_TOL` (1e-6 m, m/s) of a face or a bound is
accepted and projected onto it; further in is "stop". Threads: the forward pass runs on one
BLAS/torch thread (set here, whatever ``OMP_NUM_THREADS`` says). A Controller holds one
episode's state: use one per thread (``step`` takes a lock, so sharing one is safe but serial).
"""

from __future__ import annotations

import contextlib
import itertools
import math
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Protocol

import numpy as np

from coco_core.systems.free_flyer.config import FreeFlyerConfig
from coco_core.systems.free_flyer.problem import Scene
from coco_core.systems.free_flyer.verify import face_distances, path_depth, verify
from coco_core.threads import limit_threads

#: A measured state this close to a face or a bound (m, m/s) is accepted, projected onto it.
STATE_TOL = 1e-6
#: Continuation checks: depth inside a box and excess over a bound allowed (m, m/s, m/s^2).
SAFE_TOL = 5e-7
#: Path-safe planning: a start up to this far (m) inside a face pushed out by the path margin is
#: planned from its projection onto that face (measurement noise near a face); the plan's inputs
#: are then checked from the measured state itself, exactly.
SNAP = 2e-3
#: the path-safe CNN trained with coverage data and two DAgger rounds (``make coverage``)
DEFAULT_MODEL = Path(__file__).resolve().parent.parent / "models" / "path-cover" / "r2" / "coco.pt"
STATE_FIELDS = ("p_x", "p_y", "v_x", "v_y")


@dataclass
class Plan:
    """A planner's answer: ``ok`` with a verified (x, u) and its binaries y, or not."""

    ok: bool
    x: np.ndarray | None = None
    u: np.ndarray | None = None
    y: np.ndarray | None = None
    n_solves: int = 0
    info: dict = field(default_factory=dict)


class Planner(Protocol):
    """What the controller needs of a planner."""

    config: FreeFlyerConfig

    def plan(self, scene: Scene, extra: tuple, budget: float, extra_at: int = 1) -> Plan: ...

    def warm_up(self, scene: Scene) -> None: ...


class CocoPlanner:
    """Any predictor on the online harness (CoCo, regression, ...), within ``budget`` seconds."""

    def __init__(self, predictor, config: FreeFlyerConfig | None = None, **settings):
        from coco_core.systems.free_flyer.online import OnlineSettings, OnlineSolver

        self.config = config or predictor.config
        self.predictor = predictor
        self.settings = OnlineSettings(**settings)
        self.solver = OnlineSolver(predictor, self.config, self.settings)

    def plan(self, scene: Scene, extra: tuple, budget: float, extra_at: int = 1) -> Plan:
        if budget != self.solver.settings.time_budget:
            from dataclasses import replace

            self.solver.settings = replace(self.solver.settings, time_budget=budget)
        res = self.solver.solve(scene, extra=extra, extra_at=extra_at)
        info = {"status": res.status, "n_screened": res.n_screened}
        if "error" in res.info:
            info["error"] = res.info["error"]
        if not res.feasible:
            return Plan(False, n_solves=res.n_solves, info=info)
        return Plan(True, res.x, res.u, res.info.get("y"), res.n_solves, info)

    def warm_up(self, scene: Scene) -> None:
        self.solver.warm_up(scene)


class ScipPlanner:
    """SCIP in the loop: the whole call capped at ``budget`` (``capped``), or run to optimality
    (the ideal, not real-time). An incumbent found within the cap counts once verified. SCIP's
    point is accurate to its feasibility tolerance (SCIP's default, 1e-6), so its binaries are
    re-solved as the pinned convex problem (Clarabel: the same polish CoCo's answers get), and
    SCIP's own point is kept only when that fails."""

    def __init__(self, config: FreeFlyerConfig, capped: bool = True, time_limit: float = 60.0):
        from coco_core.systems.free_flyer.micp import ScipSettings

        self.config, self.capped = config, capped
        self.settings = ScipSettings(time_limit=time_limit)
        self._pinned: dict = {}

    def _problem(self, n: int):
        from coco_core.systems.free_flyer.pinned import PinnedProblem

        if n not in self._pinned:
            self._pinned[n] = PinnedProblem(self.config, n)
        return self._pinned[n]

    def plan(self, scene: Scene, extra: tuple, budget: float, extra_at: int = 1) -> Plan:
        from coco_core.systems.free_flyer.micp import solve_micp

        t0 = time.perf_counter()
        pinned = self._problem(scene.n_obstacles)
        deadline = t0 + budget if self.capped else None
        sol = solve_micp(self.config, scene, self.settings, pinned.structure, deadline=deadline)
        info = {"status": sol.status, "nodes": sol.nodes}
        if not sol.has_point:
            return Plan(False, info=info)
        polished = pinned.solve(sol.y, scene)
        for cand in (polished, sol):
            if cand.has_point and not verify(self.config, scene, cand.x, cand.u):
                return Plan(True, cand.x, cand.u, sol.y, 1, info)
        return Plan(False, info=info)

    def warm_up(self, scene: Scene) -> None:
        self._problem(scene.n_obstacles).solve(
            np.ones(self._problem(scene.n_obstacles).structure.n_binaries), scene
        )


def brake_inputs(config: FreeFlyerConfig, v: np.ndarray, max_steps: int = 64) -> np.ndarray:
    """Inputs that bring velocity v to rest as fast as the thrust bound allows, (k, 2)."""
    out, v = [], np.array(v, float)
    for _ in range(max_steps):
        speed = math.hypot(v[0], v[1])
        if speed <= 1e-12:
            break
        u = -v / config.dt
        norm = math.hypot(u[0], u[1])
        if norm > config.umax:
            u *= config.umax / norm
        out.append(u)
        v = v + config.dt * u
    return np.array(out).reshape(-1, 2)


def rollout(config: FreeFlyerConfig, x0: np.ndarray, u: np.ndarray) -> np.ndarray:
    """Knots of the exact zero-order-hold dynamics from x0 under inputs u: (len(u) + 1, 4)."""
    dt, x0 = config.dt, np.asarray(x0, float)
    u = np.asarray(u, float).reshape(-1, 2)
    v = x0[2:] + dt * np.vstack([np.zeros((1, 2)), np.cumsum(u, axis=0)])  # (k + 1, 2)
    step = dt * v[:-1] + 0.5 * dt * dt * u
    p = x0[:2] + np.vstack([np.zeros((1, 2)), np.cumsum(step, axis=0)])
    return np.hstack([p, v])


def check_continuation(
    config: FreeFlyerConfig,
    boxes: np.ndarray,
    x0: np.ndarray,
    u: np.ndarray,
    tol: float = SAFE_TOL,
    continuous: bool = True,
) -> tuple[bool, str, np.ndarray, np.ndarray]:
    """Is "apply u from x0, then brake to rest, then stay" safe? Returns (ok, reason, knots,
    inputs including the braking). Inputs up to 1e-4 (relative) beyond umax are scaled onto
    the bound first (solver round-off), and the knots re-simulated from them. Checked: the
    table and velocity bounds at every knot (velocity is linear within a step, so its bound
    holds between knots too; the table's edges are bounds, not obstacles), and the exact
    continuous path against every box. ``continuous=False`` checks the knots only, as the
    paper's formulation does (for comparisons)."""
    u = np.array(u, float).reshape(-1, 2)
    norm = np.hypot(u[:, 0], u[:, 1])
    if np.any(norm > config.umax * (1 + 1e-4)):
        return False, "input beyond umax", rollout(config, x0, u), u
    over = norm > config.umax  # solver round-off: onto the thrust bound, then re-simulated
    u[over] *= (config.umax / norm[over])[:, None]
    x_plan = rollout(config, x0, u)
    tail = brake_inputs(config, x_plan[-1, 2:])
    u_all = np.vstack([u, tail]) if len(tail) else u
    x_all = rollout(config, x0, u_all)
    if np.any(x_all < config.x_min - tol) or np.any(x_all > config.x_max + tol):
        return False, "state beyond the table or velocity bounds", x_all, u_all
    if abs(x_all[-1, 2]) + abs(x_all[-1, 3]) > 1e-9:
        return False, "does not come to rest", x_all, u_all
    boxes = np.asarray(boxes, float).reshape(-1, 4)
    if len(u_all) and len(boxes):
        if continuous:
            depth = path_depth(x_all, u_all, config.dt, boxes)
        else:
            depth = face_distances(x_all[1:, :2], boxes).min(axis=-1)
        if depth.max() > tol:
            t, j = np.unravel_index(int(np.argmax(depth)), depth.shape)
            return False, f"path enters box {j} at step {t} by {depth[t, j]:.3g} m", x_all, u_all
    return True, "", x_all, u_all


def _onto_faces(x: np.ndarray, boxes: np.ndarray, limit: float, rounds: int = 4):
    """Move a position inside boxes by at most ``limit`` onto each one's nearest face (a move can
    land in a neighbour, hence a few rounds). Returns (state, box, depth): the first box the
    position is still inside and how deep, or (state, None, 0.0) once it is inside none."""
    x = np.array(x, float)
    for _ in range(rounds if len(boxes) else 0):
        d = face_distances(x[:2], boxes)  # (n_boxes, 4)
        moved = False
        for j in np.flatnonzero(d.min(axis=1) > 0):
            f = int(np.argmin(d[j]))
            if d[j, f] <= limit:
                x[f // 2], moved = boxes[j, f], True
        if not moved:
            break
    depth = face_distances(x[:2], boxes).min(axis=1) if len(boxes) else np.zeros(0)
    inside = np.flatnonzero(depth > 0)
    return (x, int(inside[0]), float(depth[inside[0]])) if inside.size else (x, None, 0.0)


class Controller:
    """The receding-horizon controller; see the module docstring for statuses and guarantees.

    ``budget``: seconds per step, planning included. ``shift_strategy``: also try the last
    plan's strategy moved one step (always feasible on the exact plant with a terminal rest),
    after the planner's first ``shift_at`` candidates: tried first (0) it is almost always taken
    and the robot keeps an old plan's faces (measured in closed loop: far fewer episodes reach
    the goal), so by default it comes after the network's top candidate. ``guard``: "path"
    checks every continuation along the continuous path, "knots" at the knots only (the paper's
    formulation, for comparisons).
    """

    def __init__(
        self,
        planner: Planner,
        budget: float = 0.010,
        shift_strategy: bool = True,
        guard: str = "path",
        shift_at: int = 1,
    ):
        if not (isinstance(shift_at, (int, np.integer)) and not isinstance(shift_at, bool) and shift_at >= 0):
            raise ValueError(f"shift_at must be an integer >= 0, got {shift_at!r}")
        self.shift_at = int(shift_at)
        if guard not in ("path", "knots"):
            raise ValueError(
                f"guard must be 'path' (continuous check) or 'knots' (knots only), got {guard!r}"
            )
        if not (isinstance(budget, (int, float)) and math.isfinite(budget) and budget > 0):
            raise ValueError(f"budget must be a positive number of seconds, got {budget!r}")
        self.planner, self.config = planner, planner.config
        self.budget, self.shift_strategy, self.guard = float(budget), bool(shift_strategy), guard
        self._lock = threading.Lock()
        self._boxes: np.ndarray | None = None
        self._warmed: set[int] = set()
        limit_threads()

    @classmethod
    def load(cls, path: str | Path | None = None, **options) -> Controller:
        """CoCo from a checkpoint (default: :data:`DEFAULT_MODEL`, the committed path-safe model)."""
        from coco_core.learn.checkpoint import load_predictor

        path = Path(path) if path is not None else DEFAULT_MODEL
        if not path.exists():
            raise FileNotFoundError(
                f"model {path} not found: pass the path of a checkpoint (models/*/coco.pt)"
            )
        predictor = load_predictor(path)
        settings = {
            k: options.pop(k)
            for k in list(options)
            if k not in ("budget", "shift_strategy", "guard", "shift_at")
        }
        return cls(CocoPlanner(predictor, **settings), **options)

    def reset(self, obstacles, goal=None) -> None:
        """A new episode: boxes ``[[x_min, x_max, y_min, y_max], ...]`` and the goal state (4,)
        (default: the config's goal)."""
        c = self.config
        goal = c.goal if goal is None else np.asarray(goal, dtype=float)
        if goal.shape == (2,):  # a position: at rest there
            goal = np.r_[goal, 0.0, 0.0]
        probe = Scene(np.r_[-1e6, -1e6, 0.0, 0.0], goal, obstacles)  # validates shapes and boxes
        if np.any(probe.xg < c.x_min - STATE_TOL) or np.any(probe.xg > c.x_max + STATE_TOL):
            raise ValueError(f"goal {probe.xg.tolist()} is outside the table or velocity bounds")
        with self._lock:
            self._boxes, self._goal = probe.boxes, np.clip(probe.xg, c.x_min, c.x_max)
            self._plan_x = self._plan_u = self._plan_y = None
            self._k = 0  # steps of the current plan already applied
            n = len(self._boxes)
            if n not in self._warmed:
                self._warm(n)

    def _warm(self, n: int) -> None:
        """Build the per-size problems and run the network once, outside any timed step."""
        c = self.config
        w = 0.8 * c.pos_max[0] / max(n, 1)  # n small boxes along the bottom edge
        boxes = np.array([[i * w, i * w + 0.5 * w, 0.0, 0.05] for i in range(n)]).reshape(n, 4)
        with contextlib.suppress(Exception):  # warming is an optimisation only
            self.planner.warm_up(Scene(np.r_[0.5 * c.x_max[:2], 0.0, 0.0], c.goal, boxes, c))
        self._warmed.add(n)

    # -- one step ------------------------------------------------------------------------------

    def _measured(self, x) -> np.ndarray:
        try:
            arr = np.array(x, dtype=float)
        except (TypeError, ValueError) as exc:
            raise ValueError(f"x must be 4 numbers (p_x, p_y, v_x, v_y), got {x!r}") from exc
        if arr.shape != (4,):
            raise ValueError(f"x must have shape (4,) (p_x, p_y, v_x, v_y), got {arr.shape}")
        bad = np.flatnonzero(~np.isfinite(arr))
        if bad.size:
            raise ValueError(
                f"x[{bad[0]}] ({STATE_FIELDS[bad[0]]}) is {arr[bad[0]]}: the state must be finite"
            )
        return arr

    def _accept(self, x: np.ndarray) -> tuple[np.ndarray | None, str]:
        """Project a state within STATE_TOL of a bound or face onto it; None if truly outside."""
        c = self.config
        off = np.maximum(c.x_min - x, x - c.x_max)
        if np.any(off > STATE_TOL):
            i = int(np.argmax(off))
            return None, f"{STATE_FIELDS[i]} = {x[i]} is beyond its bound by {off[i]:.3g}"
        x, j, depth = _onto_faces(np.clip(x, c.x_min, c.x_max), self._boxes, STATE_TOL)
        if j is not None:
            return None, f"the position {x[:2].tolist()} is inside box {j} by {depth:.3g} m"
        return x, ""

    def _snapped(self, x: np.ndarray) -> np.ndarray:
        """The state to plan from: for the path-safe problem, a position up to SNAP inside a
        box's pushed-out margin moves onto the margin's nearest face (the first segment could
        not hold any face of that box otherwise)."""
        m = self.config.path_margin
        if not m or not len(self._boxes):
            return x
        pushed = self._boxes + m * np.array([-1.0, 1.0, -1.0, 1.0])
        return np.clip(_onto_faces(x, pushed, SNAP)[0], self.config.x_min, self.config.x_max)

    def step(self, x) -> tuple[np.ndarray, dict]:
        """The input for measured state x, and ``info``: status, time_s, plan, n_solves, ..."""
        t0 = time.perf_counter()
        x = self._measured(x)
        if self._boxes is None:
            raise RuntimeError("call reset(obstacles=..., goal=...) before step(x)")
        with self._lock:
            u, info = self._step(x, t0)
        info["time_s"] = time.perf_counter() - t0
        return u, info

    def _brake(self, x: np.ndarray, reason: str, t0: float) -> tuple[np.ndarray, dict]:
        """No verified plan to follow: brake, or, when braking straight is not verified safe,
        the first evasive manoeuvre that is (full thrust in one of 8 directions around the
        reverse of the velocity for 1 or 2 steps, then braking), checked like any plan."""
        c = self.config
        tail = brake_inputs(c, x[2:])
        u, how, ok, plan = (tail[0] if len(tail) else np.zeros(2)), "brake", False, None
        if np.all(np.isfinite(x)):
            xc = np.clip(x, c.x_min, c.x_max)
            path = self.guard == "path"
            ok, why, x_all, u_all = check_continuation(c, self._boxes, xc, tail, continuous=path)
            if ok:
                plan = (x_all, u_all)
            elif len(tail):
                back = math.atan2(-x[3], -x[2])
                turns = (0.0, 0.25, -0.25, 0.5, -0.5, 0.75, -0.75, 1.0)
                for k, turn in itertools.product((1, 2), turns):
                    a = back + math.pi * turn
                    seq = np.tile([c.umax * math.cos(a), c.umax * math.sin(a)], (k, 1))
                    good, _, x_all, u_all = check_continuation(c, self._boxes, xc, seq, continuous=path)
                    if good:
                        u, how, ok, plan = u_all[0], "evade", True, (x_all, u_all)
                        break
            if not ok:
                reason = f"{reason}; braking not verified: {why}"
        # a verified stop is followed like a plan while no new plan comes (no strategy to shift)
        self._plan_x, self._plan_u = plan if plan is not None else (None, None)
        self._plan_y, self._k = None, 0
        info = {"status": "stop", "reason": reason, "safe": bool(ok), "manoeuvre": how, "plan": plan}
        return np.array(u, float), {**info, "n_solves": 0}

    def _step(self, x: np.ndarray, t0: float) -> tuple[np.ndarray, dict]:
        c = self.config
        xa, why = self._accept(x)
        if xa is None:
            return self._brake(x, why, t0)
        scene = Scene(self._snapped(xa), self._goal, self._boxes, c)
        extra = ()
        shifted = None
        if self.shift_strategy and self._plan_y is not None:
            y = np.asarray(self._plan_y).reshape(len(self._boxes), c.n_steps, -1)
            k = min(self._k + 1, c.n_steps)
            shifted = np.concatenate([y[:, k:], np.repeat(y[:, -1:], k, axis=1)], axis=1)
            extra = (shifted.astype(np.int8),)
        left = self.budget - (time.perf_counter() - t0)
        plan = self.planner.plan(scene, extra, max(left, 1e-6), self.shift_at) if left > 0 else Plan(False)
        late = time.perf_counter() - t0 > self.budget
        info = {"n_solves": plan.n_solves, "planner": plan.info, "late": late}
        if plan.ok and not late:
            ok, why = True, ""
            ok, why, x_all, u_all = check_continuation(
                c, self._boxes, xa, plan.u, continuous=self.guard == "path"
            )
            if ok:
                n = len(plan.u)
                self._plan_x, self._plan_u, self._plan_y, self._k = x_all[: n + 1], u_all[:n], plan.y, 0
                info.update(status="planned", plan=(self._plan_x, self._plan_u), safe=True)
                info["shifted"] = (
                    shifted is not None
                    and plan.y is not None
                    and np.array_equal(np.asarray(plan.y).ravel(), shifted.ravel())
                )
                return np.array(u_all[0], float), info
            info["rejected"] = why
        # no new plan: follow the last verified one from where the robot is
        if self._plan_u is not None:
            rest = self._plan_u[self._k + 1 :]
            ok, why, x_all, u_all = check_continuation(
                c, self._boxes, xa, rest, continuous=self.guard == "path"
            )
            if ok:
                self._k += 1
                u = u_all[0] if len(u_all) else np.zeros(2)
                info.update(status="fallback", plan=(x_all, u_all), safe=True)
                return np.array(u, float), info
            u, stop = self._brake(xa, f"the last plan is no longer safe: {why}", t0)
        else:
            u, stop = self._brake(xa, "no verified plan yet", t0)
        stop.update({k: v for k, v in info.items() if k not in stop})
        return u, stop
