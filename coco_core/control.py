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

Status ``"recover"``: the measured state cannot be planned from (inside a box by at most
``recovery_depth``, inside a face's path margin or the disturbance tightening, or a little beyond
a bound); the controller picks a first input toward the nearest way out and plans from the
state it leads to. The continuation is verified like any other, except that on its first
segment the boxes the robot starts inside are *relaxed*: the path may stay inside them there,
never deeper than it starts (``info["relaxed"]`` lists them). Deeper than ``recovery_depth``, or
when no such exit exists: ``"stop"``.

Goals: a goal inside a box or off the table is a ValueError. A goal-blind network (no goal
input) was trained for one goal; :meth:`Controller.reset` and :meth:`Controller.update` refuse
another unless ``allow_untrained_goal=True`` (the plans stay verified, their cost is not what
the network learnt). A network with a goal input (``goal_input=True``) trained on goals drawn
over the table takes any goal on the free table (see :func:`trained_goal`).
:meth:`Controller.update` passes new boxes or a new goal mid-episode and keeps the last plan
while it is still verified against the new boxes.

Disturbance (``disturbance=(sigma_p, sigma_v)``, per-axis bounds): every box is grown by
``sigma_p + sigma_v * dt`` for planning and for every check (constraint tightening, as in tube
MPC). Guaranteed: if the true state differs from the measured one by at most the bound per axis
(measurement error), the true path of every step whose input came from a verified continuation
that relaxes no box (``planned``, ``fallback``, a ``stop`` or ``recover`` with ``info["safe"]``
and no ``info["relaxed"]``) stays out of every box given by the user: over the step the true path
lies within ``sigma_p + sigma_v * s`` (s <= dt) of the checked one, per axis. Not guaranteed: a
verified continuation at the next step (recursive feasibility: after a disturbance the robot may
need ``recover``, and ``stop`` remains possible), the true path of a step that relaxes a box (it
starts inside the tightening), anything under a disturbance larger than declared, reaching the
goal.

Tolerance: a measured state within :data:`STATE_TOL` (1e-6 m, m/s) of a face or a bound is
accepted and projected onto it. Threads: the forward pass runs on one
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
#: the goal-aware path-safe CNN: trained on random goals with the coverage data, then two DAgger
#: rounds (``make goal-model``); it plans toward any free goal
DEFAULT_MODEL = Path(__file__).resolve().parent.parent / "models" / "path-goal" / "r2" / "coco.pt"
STATE_FIELDS = ("p_x", "p_y", "v_x", "v_y")
#: how deep inside a box (m) a measured position is still recovered from: the sampler's
#: inflation of every box, so a state this deep is still outside the box it inflates
RECOVERY_DEPTH = 0.025
#: a recovery's first input aims this far (m) beyond the margin's face it exits through
RECOVERY_CLEAR = 5e-4
#: a goal this close (m, m/s) to a goal-blind model's trained goal is that goal, written rounded
TRAINED_GOAL_TOL = 0.01
#: planner calls a recovery makes at most (one per exit candidate that passes its checks)
RECOVERY_PLANS = 2
#: a plan's start may lie this far inside a pushed-out face (the solvers' START_TOL)
START_SLACK = 1e-6
#: A feasible plan whose first step leaves the robot within STALL_MOVE (m) of where it is and
#: slower than STALL_SPEED (m/s), while the goal is farther than STALL_GOAL (m), is a stall: the
#: first strategy defers the move (the next step plans the same again) or parks the robot behind
#: a box, a short horizon's local optimum that SCIP's global one escapes. The planner then tries
#: ``escape_solves`` more candidates and keeps the cheapest verified plan.
STALL_MOVE, STALL_SPEED, STALL_GOAL = 0.01, 0.02, 0.05
#: :meth:`Controller.load`'s ``escape_solves``
ESCAPE_SOLVES = 10
#: the keyword arguments of :class:`Controller` (the rest of ``load``'s go to the online solver)
CONTROLLER_OPTIONS = (
    "budget",
    "shift_strategy",
    "guard",
    "shift_at",
    "recovery_depth",
    "disturbance",
    "allow_untrained_goal",
)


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


def stalled(x: np.ndarray, goal: np.ndarray) -> bool:
    """Whether a plan's knots x (k + 1, 4) stall (:data:`STALL_MOVE`): the first step ends
    nearly where it starts, nearly at rest, with the goal farther away."""
    p0 = x[0, :2]
    return bool(
        math.hypot(*(x[1, :2] - p0)) < STALL_MOVE
        and math.hypot(*x[1, 2:]) < STALL_SPEED
        and math.hypot(*(goal[:2] - p0)) > STALL_GOAL
    )


class CocoPlanner:
    """Any predictor on the online harness (CoCo, regression, ...), within ``budget`` seconds."""

    def __init__(self, predictor, config: FreeFlyerConfig | None = None, escape_solves: int = 0, **settings):
        from coco_core.online.search import OnlineSettings
        from coco_core.systems.free_flyer.system import online_solver

        if isinstance(escape_solves, bool) or not isinstance(escape_solves, int) or escape_solves < 0:
            raise ValueError(
                f"escape_solves must be an int >= 0 (0: no escape from stalls), got {escape_solves!r}"
            )
        self.escape_solves = escape_solves
        self.config = config or predictor.config
        self.predictor = predictor
        self.settings = OnlineSettings(**settings)
        self.solver = online_solver(predictor, self.config, self.settings)
        self.source: Path | None = None  # the checkpoint, when loaded from one

    def plan(self, scene: Scene, extra: tuple, budget: float, extra_at: int = 1) -> Plan:
        if budget != self.solver.settings.time_budget:
            from dataclasses import replace

            self.solver.settings = replace(self.solver.settings, time_budget=budget)
        res = self.solver.solve(scene, extra=extra, extra_at=extra_at)
        n_solves = res.n_solves
        if self.escape_solves and res.feasible and stalled(res.x, scene.xg) and res.time_total < budget:
            from dataclasses import replace

            first = self.solver.settings
            self.solver.settings = replace(
                first,
                extra_solves=first.extra_solves + self.escape_solves,
                time_budget=budget - res.time_total,
            )
            try:
                again = self.solver.solve(scene, extra=extra, extra_at=extra_at)
            finally:
                self.solver.settings = first
            n_solves += again.n_solves
            if again.feasible and again.cost < res.cost:
                res = again
        info = {"status": res.status, "n_screened": res.n_screened}
        if res.status == "error":
            info["error"] = res.reason
        if not res.feasible:
            return Plan(False, n_solves=n_solves, info=info)
        return Plan(True, res.x, res.u, res.y, n_solves, info)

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
    table bounds at every knot and the velocity bounds at every knot but the first (velocity is
    linear within a step, so its bound holds between knots too, except on a first step that
    starts beyond it: the measured velocity, which the continuation brings back within; the
    table's edges are bounds, not obstacles), and the exact continuous path against every box.
    ``continuous=False`` checks the knots only, as the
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
    # knot 0's velocity is the measured one: a little beyond its bound (noise), it is not the
    # continuation's to keep; every later knot's is
    lo, hi = np.tile(config.x_min - tol, (len(x_all), 1)), np.tile(config.x_max + tol, (len(x_all), 1))
    lo[0, 2:], hi[0, 2:] = -np.inf, np.inf
    if np.any(x_all < lo) or np.any(x_all > hi):
        return False, "state beyond the table or velocity bounds", x_all, u_all
    if abs(x_all[-1, 2]) + abs(x_all[-1, 3]) > 1e-9:
        return False, "does not come to rest", x_all, u_all
    boxes = np.asarray(boxes, float).reshape(-1, 4)
    if not len(u_all) and len(boxes):  # at rest: the one state is the whole path
        depth = face_distances(x_all[0, :2], boxes).min(axis=-1)
        if depth.max() > tol:
            j = int(np.argmax(depth))
            return False, f"at rest inside box {j} by {depth[j]:.3g} m", x_all, u_all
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


@dataclass(frozen=True)
class Disturbance:
    """A declared per-axis bound on how far the true state may differ from the measured one
    (``sigma_p`` m on each position, ``sigma_v`` m/s on each velocity, per step). The boxes grow
    by :meth:`margin` for planning and checking (see the module docstring for what it buys)."""

    sigma_p: float = 0.0
    sigma_v: float = 0.0

    def __post_init__(self) -> None:
        for name in ("sigma_p", "sigma_v"):
            v = getattr(self, name)
            if isinstance(v, bool) or not (isinstance(v, (int, float)) and math.isfinite(v) and v >= 0):
                raise ValueError(f"disturbance {name} must be a finite number >= 0, got {v!r}")

    @classmethod
    def of(cls, value) -> Disturbance:
        """None, a Disturbance, or a pair (sigma_p, sigma_v)."""
        if value is None:
            return cls()
        if isinstance(value, cls):
            return value
        try:
            sigma_p, sigma_v = value
        except (TypeError, ValueError) as exc:
            raise ValueError(
                f"disturbance must be (sigma_p [m], sigma_v [m/s]) or a Disturbance, got {value!r}"
            ) from exc
        return cls(float(sigma_p), float(sigma_v))

    def margin(self, dt: float) -> float:
        """How far the true path of one step can lie from the measured one, per axis (m)."""
        return self.sigma_p + self.sigma_v * dt


def grow(boxes: np.ndarray, by: float) -> np.ndarray:
    """Boxes grown by ``by`` (m) on every side."""
    return np.asarray(boxes, float).reshape(-1, 4) + by * np.array([-1.0, 1.0, -1.0, 1.0])


def check_first_segment(
    config: FreeFlyerConfig,
    boxes: np.ndarray,
    x0: np.ndarray,
    u0: np.ndarray,
    depth_limit: float = 0.0,
    tol: float = SAFE_TOL,
) -> tuple[bool, str, list[int]]:
    """A recovery's first step: input u0 from x0 (which may lie inside boxes or a little beyond
    a bound). Checked: the input bound; the next knot within the table and velocity bounds; the
    exact path out of every box x0 is not inside, and, for each box x0 *is* inside (relaxed),
    never deeper than x0 or ``depth_limit``, whichever is deeper (a robot moving inward
    cannot help going deeper first). Returns (ok, reason, relaxed boxes)."""
    u0 = np.asarray(u0, float).reshape(1, 2)
    if math.hypot(*u0[0]) > config.umax * (1 + 1e-9):
        return False, "input beyond umax", []
    x = rollout(config, x0, u0)
    if np.any(x[1] < config.x_min - tol) or np.any(x[1] > config.x_max + tol):
        return False, "next state beyond the table or velocity bounds", []
    boxes = np.asarray(boxes, float).reshape(-1, 4)
    if not len(boxes):
        return True, "", []
    start = face_distances(x0[:2], boxes).min(axis=1)
    relaxed = np.flatnonzero(start > tol)
    allowed = np.where(start > tol, np.maximum(start, depth_limit), 0.0) + tol
    depth = path_depth(x, u0, config.dt, boxes)[0]
    bad = np.flatnonzero(depth > allowed)
    if bad.size:
        j = int(bad[0])
        return False, f"first segment enters box {j} by {depth[j]:.3g} m", []
    return True, "", [int(j) for j in relaxed]


def exit_inputs(config: FreeFlyerConfig, x: np.ndarray, zones: np.ndarray, clear: float) -> list[np.ndarray]:
    """Candidate first inputs of a recovery, nearest way out first: for each face of each zone
    (boxes, already pushed out by the planner's margin) the position lies inside, the input that
    puts the next knot ``clear`` beyond that face, then one halfway to full thrust outward, the
    other axis braked (or coasting); for a
    velocity beyond its bound, the input that brings it back within, the other axis braked;
    last, full thrust out through each face (exits that take more than one step)."""
    c, dt = config, config.dt
    out: list[np.ndarray] = []

    def fit(a: int, ua: float) -> None:
        b = 1 - a
        if abs(ua) > c.umax:
            return
        room = math.sqrt(max(c.umax**2 - ua * ua, 0.0))
        for ub in (float(np.clip(-x[2 + b] / dt, -room, room)), 0.0):
            u = np.zeros(2)
            u[a], u[b] = ua, ub
            if not any(np.allclose(u, w) for w in out):
                out.append(u)

    full: list[np.ndarray] = []  # full thrust out through each face, for exits over several steps
    zones = np.asarray(zones, float).reshape(-1, 4)
    if len(zones):
        d = face_distances(x[:2], zones)  # (n, 4)
        order = np.argsort(d, axis=None)
        for flat in order:
            j, f = divmod(int(flat), 4)
            if d[j].min() <= 0:
                continue  # not inside this zone
            a, sign = f // 2, (-1.0 if f % 2 == 0 else 1.0)  # left/below: move down the axis
            target = zones[j, f] + sign * clear
            ua = 2.0 * (target - x[a] - x[2 + a] * dt) / (dt * dt)
            fit(a, ua)
            if sign * ua < c.umax:  # more thrust outward: clearance along the whole step
                fit(a, 0.5 * (ua + sign * c.umax) if sign * ua > -c.umax else 0.5 * sign * c.umax)
            full.append(np.eye(2)[a] * sign * c.umax)
    for a in (0, 1):
        over = abs(x[2 + a]) - c.vel_max
        if over > 0:
            fit(a, (math.copysign(c.vel_max * (1 - 1e-3), x[2 + a]) - x[2 + a]) / dt)
    return out + [u for u in full if not any(np.allclose(u, w) for w in out)]


def trained_goal(planner) -> tuple[np.ndarray | None, str]:
    """The one goal a planner's network was trained for, or None when it takes any goal (a
    solver, a network with a goal input trained on varied goals, or a ranker without trained
    hyperparameters), and where that comes from (for error messages).

    A goal-blind network (the predictors' ``goal_input`` hyperparameter absent or false) was
    trained on the goals of its training data: the sampler fixes them at the config's goal
    unless ``SamplerConfig.random_goal``. Whether they varied is read from the checkpoint's
    ``info["goals_vary"]`` (recorded by training since the goal became an input) or else its
    training datasets' manifests, through its metrics file; a goal-blind model trained on
    random goals has no trained goal (every goal is untrained). A network with a goal input
    takes any goal when its training goals varied; trained on one goal, that goal only."""
    predictor = getattr(planner, "predictor", None)
    if predictor is None:
        return None, ""
    hparams = getattr(predictor, "hparams", None)
    if not isinstance(hparams, dict):
        return None, ""  # not a trained predictor (a test oracle): taken on trust
    info = getattr(predictor, "info", None)
    source = getattr(planner, "source", None)
    metrics = None
    if source is not None:
        metrics = Path(source).with_name(Path(source).name.replace(".pt", ".metrics.json"))
    varied = isinstance(info, dict) and bool(info.get("goals_vary"))
    random = varied or (None if metrics is None else _training_random_goal(metrics))
    goal = np.asarray(predictor.config.goal, float)
    if hparams.get("goal_input"):
        if random or not isinstance(info, dict):
            return None, ""  # goal-aware (a stand-in without training info: taken on trust)
        return goal, (
            f"its network takes the goal, but every training problem had the goal {goal.tolist()} "
            "(train it on data with SamplerConfig.random_goal = True)"
        )
    if random:
        where = "its training data" if metrics is None or varied else f"its data ({metrics})"
        return np.full(4, np.nan), f"its network has no goal input, and {where} had random goals"
    how = f"its network has no goal input: it was trained for the fixed goal {goal.tolist()}"
    if random is False:
        how += " (its training data: SamplerConfig.random_goal = False)"
    return goal, how


def _training_random_goal(metrics: Path) -> bool | None:
    """Whether any training dataset of a checkpoint had random goals (None: unknown)."""
    import json

    try:
        meta = json.loads(metrics.read_text())
        root = metrics.resolve().parents[len(Path(meta["checkpoint"]).parts) - 1]
        datas = {meta["data"], *(m["data"] for m in meta.get("mix") or [])}
        flags = []
        for d in datas:
            manifest = json.loads((root / d / "manifest.json").read_text())
            flags.append(bool(manifest.get("sampler", {}).get("random_goal", False)))
    except (OSError, KeyError, ValueError, TypeError, IndexError):
        return None
    return any(flags)


class Controller:
    """The receding-horizon controller; see the module docstring for statuses and guarantees.

    ``budget``: seconds per step, planning included. ``shift_strategy``: also try the last
    plan's strategy moved one step (always feasible on the exact plant with a terminal rest),
    after the planner's first ``shift_at`` candidates: tried first (0) it is almost always taken
    and the robot keeps an old plan's faces (measured in closed loop: far fewer episodes reach
    the goal), so by default it comes after the network's top candidate. ``guard``: "path"
    checks every continuation along the continuous path, "knots" at the knots only (the paper's
    formulation, for comparisons). ``recovery_depth``: how deep (m) inside a box a measured
    position may be and still be recovered from (None: never recover, stop as before the
    recovery existed). ``disturbance``: a declared bound (sigma_p, sigma_v), see
    :class:`Disturbance`. ``allow_untrained_goal``: accept goals a goal-blind network was not
    trained for.
    """

    def __init__(
        self,
        planner: Planner,
        budget: float = 0.010,
        shift_strategy: bool = True,
        guard: str = "path",
        shift_at: int = 1,
        recovery_depth: float | None = RECOVERY_DEPTH,
        disturbance=None,
        allow_untrained_goal: bool = False,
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
        if recovery_depth is not None and (
            isinstance(recovery_depth, bool)
            or not isinstance(recovery_depth, (int, float))
            or not (math.isfinite(recovery_depth) and recovery_depth >= 0)
        ):
            raise ValueError(
                f"recovery_depth must be None or a number of metres >= 0, got {recovery_depth!r}"
            )
        if not isinstance(allow_untrained_goal, bool):
            raise ValueError(f"allow_untrained_goal must be True or False, got {allow_untrained_goal!r}")
        self.planner, self.config = planner, planner.config
        self.budget, self.shift_strategy, self.guard = float(budget), bool(shift_strategy), guard
        self.recovery_depth = None if recovery_depth is None else float(recovery_depth)
        self.disturbance = Disturbance.of(disturbance)
        self.tightening = self.disturbance.margin(self.config.dt)
        self.allow_untrained_goal = allow_untrained_goal
        self.trained_goal, self._trained_how = trained_goal(planner)
        self._lock = threading.Lock()
        self._boxes: np.ndarray | None = None
        self._warmed: set[int] = set()
        limit_threads()

    @classmethod
    def load(cls, path: str | Path | None = None, engine: str = "numpy", **options) -> Controller:
        """CoCo from a checkpoint (default: :data:`DEFAULT_MODEL`, the committed path-safe model),
        escaping stalls with :data:`ESCAPE_SOLVES` more candidates (``escape_solves=0``: none).
        ``engine``: the CNN's forward pass, ``numpy`` (the default, the published numbers) or the
        opt-in compiled ``fused`` one (its last bits differ)."""
        from coco_core.learn.checkpoint import load_predictor
        from coco_core.systems.free_flyer.predictors import set_engine

        path = Path(path) if path is not None else DEFAULT_MODEL
        if not path.exists():
            raise FileNotFoundError(
                f"model {path} not found: pass the path of a checkpoint (models/*/coco.pt)"
            )
        predictor = set_engine(load_predictor(path), engine)
        options.setdefault("escape_solves", ESCAPE_SOLVES)
        settings = {k: options.pop(k) for k in list(options) if k not in CONTROLLER_OPTIONS}
        planner = CocoPlanner(predictor, **settings)
        planner.source = path
        return cls(planner, **options)

    # -- the episode -----------------------------------------------------------------------------

    def _goal_of(self, goal, boxes: np.ndarray, allow: bool | None, in_box: bool = False) -> np.ndarray:
        """A validated goal state (4,): on the table, within the velocity bounds, in no box
        (unless ``in_box``), and one the network was trained for (unless allowed)."""
        c = self.config
        goal = c.goal if goal is None else np.asarray(goal, dtype=float)
        if goal.shape == (2,):  # a position: at rest there
            goal = np.r_[goal, 0.0, 0.0]
        probe = Scene(np.r_[-1e6, -1e6, 0.0, 0.0], goal, boxes)  # validates shapes and boxes
        xg = probe.xg
        if np.any(xg < c.x_min - STATE_TOL) or np.any(xg > c.x_max + STATE_TOL):
            raise ValueError(
                f"goal {xg.tolist()} is outside the table [0, {c.pos_max[0]}] x [0, {c.pos_max[1]}] "
                f"or the velocity bounds (|v| <= {c.vel_max}): pass a goal on the table"
            )
        if len(probe.boxes) and not in_box:
            depth = face_distances(xg[:2], probe.boxes).min(axis=1)
            j = int(np.argmax(depth))
            if depth[j] > STATE_TOL:
                raise ValueError(
                    f"goal position {xg[:2].tolist()} is inside box {j} {probe.boxes[j].tolist()} by "
                    f"{depth[j]:.3g} m: pass a goal outside every box"
                )
        xg = np.clip(xg, c.x_min, c.x_max)
        allow = self.allow_untrained_goal if allow is None else allow
        if (
            self.trained_goal is not None
            and not allow
            and not np.abs(xg - self.trained_goal).max() <= TRAINED_GOAL_TOL
        ):
            raise ValueError(
                f"goal {xg.tolist()} is not the goal this model was trained for: {self._trained_how}. "
                "Its plans toward another goal are verified but not what it learnt: pass "
                "allow_untrained_goal=True to accept that, or load a model trained with random goals"
            )
        return xg

    def _boxes_of(self, obstacles) -> np.ndarray:
        return Scene(np.r_[-1e6, -1e6, 0.0, 0.0], np.zeros(4), obstacles).boxes

    def reset(
        self,
        obstacles,
        goal=None,
        allow_untrained_goal: bool | None = None,
        allow_goal_in_box: bool = False,
    ) -> None:
        """A new episode: boxes ``[[x_min, x_max, y_min, y_max], ...]`` and the goal state (4,)
        or position (2,) (default: the config's goal). The last plan is dropped.
        ``allow_goal_in_box``: accept a goal inside a box (the robot then only gets as near as
        the boxes let it; the paper's scenes sometimes put the fixed goal in one)."""
        boxes = self._boxes_of(obstacles)
        xg = self._goal_of(goal, boxes, allow_untrained_goal, allow_goal_in_box)
        with self._lock:
            self._set_boxes(boxes)
            self._goal, self._goal_in_box = xg, bool(allow_goal_in_box)
            self._plan_x = self._plan_u = self._plan_y = None
            self._k = 0  # steps of the current plan already applied
            self._y_at = 0  # the plan step the strategy's first segment belongs to

    def update(
        self,
        obstacles=None,
        goal=None,
        allow_untrained_goal: bool | None = None,
        allow_goal_in_box: bool = False,
    ) -> dict:
        """Mid-episode: new boxes and/or a new goal (None keeps the current ones). The last plan
        is kept while its remaining continuation, from where it expects the robot next, is
        still verified against the new boxes; its strategy is re-derived for them. Returns
        ``{"plan_kept": bool, "reason": str}``."""
        if self._boxes is None:
            raise RuntimeError("call reset(obstacles=..., goal=...) before update(...)")
        boxes = self._boxes if obstacles is None else self._boxes_of(obstacles)
        if goal is None:  # the running goal: accepted once, checked again only against new boxes
            xg = self._goal_of(self._goal, boxes, True, allow_goal_in_box or self._goal_in_box)
        else:
            xg = self._goal_of(goal, boxes, allow_untrained_goal, allow_goal_in_box)
        with self._lock:
            self._goal_in_box = allow_goal_in_box or (goal is None and self._goal_in_box)
            same = obstacles is None or (
                boxes.shape == self._boxes.shape and np.array_equal(boxes, self._boxes)
            )
            self._goal = xg
            if same:
                return {"plan_kept": self._plan_u is not None, "reason": ""}
            self._set_boxes(boxes)
            if self._plan_u is None:
                return {"plan_kept": False, "reason": "no plan to keep"}
            k = self._k + 1  # the knot the robot is expected at when the next step comes
            if k >= len(self._plan_x):
                k = len(self._plan_x) - 1
            ok, why, x_all, _ = check_continuation(
                self.config, self._pboxes, self._plan_x[k], self._plan_u[k:], continuous=self.guard == "path"
            )
            if not ok:
                self._plan_x = self._plan_u = self._plan_y = None
                self._k = self._y_at = 0
                return {
                    "plan_kept": False,
                    "reason": f"the last plan is not safe against the new boxes: {why}",
                }
            self._plan_y, self._y_at = self._strategy_of(x_all), k
            return {"plan_kept": True, "reason": ""}

    def _strategy_of(self, x: np.ndarray) -> np.ndarray | None:
        """The pinned binaries a trajectory's knots (from its first) satisfy against the
        planning boxes: per box and segment the faces it breaks are relaxed; None when some
        segment breaks all four (no strategy of the path-safe problem holds it)."""
        from coco_core.systems.free_flyer.strategies import violated_faces

        c = self.config
        x = np.asarray(x, float)
        if len(x) < 2 or not len(self._pboxes):
            return None
        knots = np.vstack([x, np.repeat(x[-1:], max(c.n_knots - len(x), 0), axis=0)])[: c.n_knots]
        y = violated_faces(knots, self._pboxes, config=c)  # (n_boxes, N, 4)
        if y.all(axis=-1).any():
            return None
        return y.astype(np.int8)

    def _set_boxes(self, boxes: np.ndarray) -> None:
        self._boxes = boxes
        self._pboxes = grow(boxes, self.tightening) if self.tightening else boxes
        n = len(boxes)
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

    def _accept(self, x: np.ndarray) -> tuple[np.ndarray | None, str, str]:
        """Classify a measured state: (state, reason, kind). ``kind``: "plan" (within
        STATE_TOL of the bounds and of every box, projected onto them), "recover" (recoverable:
        inside a box by at most recovery_depth, or beyond a bound by at most what one step's
        thrust undoes), "stop" (state None)."""
        c = self.config
        off = np.maximum(c.x_min - x, x - c.x_max)
        if np.any(off > STATE_TOL):
            i = int(np.argmax(off))
            why = f"{STATE_FIELDS[i]} = {x[i]} is beyond its bound by {off[i]:.3g}"
            depth_ok = self.recovery_depth is not None and np.all(off[:2] <= self.recovery_depth + STATE_TOL)
            if not (depth_ok and np.all(off[2:] <= c.umax * c.dt)):
                return None, why, "stop"
            kind, xs = "recover", x
        else:
            kind, xs = "plan", np.clip(x, c.x_min, c.x_max)
        xs, j, depth = _onto_faces(xs, self._boxes, STATE_TOL)
        if j is not None:
            why = f"the position {xs[:2].tolist()} is inside box {j} by {depth:.3g} m"
            deepest = face_distances(xs[:2], self._boxes).min(axis=1).max()
            if self.recovery_depth is None or deepest > self.recovery_depth:
                return None, why, "stop"
            return xs, why, "recover"
        if kind == "recover":
            return xs, why, kind
        return xs, "", "plan"

    def _zones(self) -> np.ndarray:
        """The planning boxes pushed out by the path-safe margin: a plan's start must be outside."""
        return grow(self._pboxes, self.config.path_margin)

    def _snapped(self, x: np.ndarray) -> np.ndarray:
        """The state to plan from: for the path-safe problem, a position up to SNAP (plus the
        declared position error) inside a
        box's pushed-out margin moves onto the margin's nearest face (the first segment could
        not hold any face of that box otherwise)."""
        m = self.config.path_margin
        if (not m and not self.tightening) or not len(self._boxes):
            return x
        limit = SNAP + self.disturbance.sigma_p  # a declared measurement error lands this far in
        return np.clip(_onto_faces(x, self._zones(), limit)[0], self.config.x_min, self.config.x_max)

    def _plannable(self, x: np.ndarray) -> bool:
        """Can the planner start from x (after snapping)? Outside every zone, within bounds."""
        c = self.config
        if np.any(x < c.x_min - STATE_TOL) or np.any(x > c.x_max + STATE_TOL):
            return False
        if not len(self._boxes):
            return True
        p = self._snapped(np.clip(x, c.x_min, c.x_max))
        return bool(face_distances(p[:2], self._zones()).min(axis=1).max() <= START_SLACK)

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
            ok, why, x_all, u_all = check_continuation(c, self._pboxes, xc, tail, continuous=path)
            if ok:
                plan = (x_all, u_all)
            elif len(tail):
                back = math.atan2(-x[3], -x[2])
                turns = (0.0, 0.25, -0.25, 0.5, -0.5, 0.75, -0.75, 1.0)
                for k, turn in itertools.product((1, 2), turns):
                    a = back + math.pi * turn
                    seq = np.tile([c.umax * math.cos(a), c.umax * math.sin(a)], (k, 1))
                    good, _, x_all, u_all = check_continuation(c, self._pboxes, xc, seq, continuous=path)
                    if good:
                        u, how, ok, plan = u_all[0], "evade", True, (x_all, u_all)
                        break
            if not ok:
                reason = f"{reason}; braking not verified: {why}"
        # a verified stop is followed like a plan while no new plan comes (no strategy to shift)
        self._plan_x, self._plan_u = plan if plan is not None else (None, None)
        self._plan_y, self._k, self._y_at = None, 0, 0
        info = {"status": "stop", "reason": reason, "safe": bool(ok), "manoeuvre": how, "plan": plan}
        return np.array(u, float), {**info, "n_solves": 0}

    def _shifted(self, ahead: int = 1) -> np.ndarray | None:
        """The last plan's strategy moved to start ``ahead`` steps after the step now due."""
        if not self.shift_strategy or self._plan_y is None:
            return None
        c = self.config
        y = np.asarray(self._plan_y).reshape(len(self._pboxes), c.n_steps, -1)
        k = min(max(self._k + ahead - self._y_at, 0), c.n_steps)
        return np.concatenate([y[:, k:], np.repeat(y[:, -1:], k, axis=1)], axis=1).astype(np.int8)

    def _follow(self, xa: np.ndarray, info: dict) -> tuple[np.ndarray, dict] | None:
        """The rest of the last verified plan, re-checked from the measured state, or None."""
        if self._plan_u is None:
            return None
        path = self.guard == "path"
        rest = self._plan_u[self._k + 1 :]
        ok, why, x_all, u_all = check_continuation(self.config, self._pboxes, xa, rest, continuous=path)
        corrected = 0  # the corrected inputs' count, when corrected
        if not ok and self._k + 1 < len(self._plan_x):
            # off the plan (noise): the same plan with a two-step deadbeat correction back onto it
            off = xa - self._plan_x[self._k + 1]
            if np.abs(off).max() > STATE_TOL:
                fixed = self._corrected(rest, off)
                good, _, xs, us = check_continuation(self.config, self._pboxes, xa, fixed, continuous=path)
                if good:
                    ok, x_all, u_all, corrected = True, xs, us, len(fixed)
        if not ok:
            info["fallback_rejected"] = why
            return None
        self._k += 1
        if corrected:  # the corrected plan is the plan now (its strategy: still the old one's)
            n = min(len(u_all), corrected)
            self._plan_x = np.vstack([self._plan_x[: self._k], x_all[: n + 1]])
            self._plan_u = np.vstack([self._plan_u[: self._k], u_all[:n]]) if n else self._plan_u[: self._k]
        u = u_all[0] if len(u_all) else np.zeros(2)
        info.update(status="fallback", plan=(x_all, u_all), safe=True, corrected=bool(corrected))
        return np.array(u, float), info

    def _corrected(self, rest: np.ndarray, off: np.ndarray) -> np.ndarray:
        """Inputs that follow ``rest`` from a state ``off`` away from its start and are back on
        it after two steps (per axis, the double integrator's deadbeat correction); a plan that
        ends at rest is extended by staying there."""
        dt = self.config.dt
        u = np.vstack([rest, np.zeros((max(2 - len(rest), 0), 2))]) if len(rest) < 2 else np.array(rest)
        ep, ev = off[:2], off[2:]
        u[0] += -(ep + 1.5 * ev * dt) / dt**2
        u[1] += (ep + 0.5 * ev * dt) / dt**2
        return u

    def _step(self, x: np.ndarray, t0: float) -> tuple[np.ndarray, dict]:
        c = self.config
        xa, why, kind = self._accept(x)
        if xa is None:
            return self._brake(x, why, t0)
        info: dict = {"n_solves": 0, "late": False}
        if kind == "plan" and self._plannable(xa):
            scene = Scene(self._snapped(xa), self._goal, self._pboxes, c)
            shifted = self._shifted()
            extra = () if shifted is None else (shifted,)
            left = self.budget - (time.perf_counter() - t0)
            plan = (
                self.planner.plan(scene, extra, max(left, 1e-6), self.shift_at) if left > 0 else Plan(False)
            )
            late = time.perf_counter() - t0 > self.budget
            info = {"n_solves": plan.n_solves, "planner": plan.info, "late": late}
            if plan.ok and not late:
                path = self.guard == "path"
                ok, why_not, x_all, u_all = check_continuation(c, self._pboxes, xa, plan.u, continuous=path)
                off = xa - scene.x0
                if not ok and np.abs(off).max() > STATE_TOL:
                    # planned from the snapped start: the plan with a correction back onto it
                    fixed = self._corrected(plan.u, off)[: len(plan.u)]
                    ok, _, x_all, u_all = check_continuation(c, self._pboxes, xa, fixed, continuous=path)
                    info["corrected"] = ok
                if ok:
                    n = len(plan.u)
                    self._plan_x, self._plan_u, self._plan_y = x_all[: n + 1], u_all[:n], plan.y
                    self._k = self._y_at = 0
                    info.update(status="planned", plan=(self._plan_x, self._plan_u), safe=True)
                    info["shifted"] = (
                        shifted is not None
                        and plan.y is not None
                        and np.array_equal(np.asarray(plan.y).ravel(), shifted.ravel())
                    )
                    return np.array(u_all[0], float), info
                info["rejected"] = why_not
        elif kind == "plan":
            why = "the position lies within a box's planning margin"
            kind = "recover"
        recovering = kind == "recover" and self.recovery_depth is not None
        if recovering:  # a fresh plan from a way out first: better than an old plan's faces
            got = self._recover(xa, why, t0, info, planned=True)
            if got is not None:
                return got
        # no new plan: follow the last verified one from where the robot is
        followed = self._follow(xa, info)
        if followed is not None:
            return followed
        if recovering:  # a way out, then braking (or, over several steps, unverified)
            got = self._recover(xa, why, t0, info, planned=False)
            if got is not None:
                return got
        reason = "no verified plan yet" if self._plan_u is None else "the last plan is no longer safe"
        if "fallback_rejected" in info:
            reason += f": {info['fallback_rejected']}"
        if kind == "recover" and self.recovery_depth is not None:
            reason = f"{why}; no verified way out"
        u, stop = self._brake(xa, reason, t0)
        stop.update({k: v for k, v in info.items() if k not in stop})
        return u, stop

    def _recover(
        self, x: np.ndarray, why: str, t0: float, info: dict, planned: bool
    ) -> tuple[np.ndarray, dict] | None:
        """Plan from a state that cannot be planned from: a first input toward the nearest way
        out (see :func:`exit_inputs`), checked by :func:`check_first_segment`, then the
        planner's plan from where it leads, verified as any continuation (``planned``: tried
        before the fallback); else (after it) the first way out followed by braking, verified,
        or one that leaves over several steps, whose first segment only is checked. None when
        no candidate passes."""
        c = self.config
        path = self.guard == "path"
        if planned:
            got = self._recover_velocity(x, why, t0, info)
            if got is not None:
                return got
        first = None  # the first exit whose "exit, then brake" is verified
        onward = None  # else the first exit still inside a box but no deeper than recovery_depth
        limit = self.recovery_depth + self.tightening
        calls = 0
        for u0 in exit_inputs(c, x, self._zones(), RECOVERY_CLEAR):
            ok, _, relaxed = check_first_segment(c, self._pboxes, x, u0, limit)
            if not ok:
                continue
            x1 = rollout(c, x, u0[None])[-1]
            if not self._plannable(x1):
                if onward is None and len(self._pboxes):
                    deep = face_distances(x1[:2], self._pboxes).min(axis=1).max()
                    if (
                        deep <= limit
                        and np.all(x1 >= c.x_min - STATE_TOL)
                        and np.all(x1 <= c.x_max + STATE_TOL)
                    ):
                        onward = (u0, relaxed)
                continue
            left = self.budget - (time.perf_counter() - t0)
            if left <= 0:
                break
            x1s = np.clip(x1, c.x_min, c.x_max)
            plan = Plan(False)
            if planned and calls < RECOVERY_PLANS:
                calls += 1
                shifted = self._shifted(ahead=2)
                extra = () if shifted is None else (shifted,)
                plan = self.planner.plan(
                    Scene(self._snapped(x1s), self._goal, self._pboxes, c), extra, left, self.shift_at
                )
                info["n_solves"] = info.get("n_solves", 0) + plan.n_solves
            late = time.perf_counter() - t0 > self.budget
            if plan.ok and not late:
                ok, _, x_all, u_all = check_continuation(c, self._pboxes, x1s, plan.u, continuous=path)
                if ok and np.allclose(x1s, x1, rtol=0, atol=SAFE_TOL):
                    n = len(plan.u)
                    self._plan_x = np.vstack([x[None], x_all[: n + 1]])
                    self._plan_u = np.vstack([u0[None], u_all[:n]])
                    self._plan_y, self._k, self._y_at = plan.y, 0, 1
                    return self._recovered(u0, why, relaxed, info, True)
            if first is None:
                ok, _, x_all, u_all = check_continuation(
                    c, self._pboxes, x1s, np.zeros((0, 2)), continuous=path
                )
                if ok and np.allclose(x1s, x1, rtol=0, atol=SAFE_TOL):
                    first = (u0, relaxed, x_all, u_all)
        if planned:
            return None
        if first is None and onward is not None:
            # an exit over several steps: only its first segment is checked (safe: False)
            u0, relaxed = onward
            self._plan_x = self._plan_u = self._plan_y = None
            self._k = self._y_at = 0
            info["plan"] = None
            got = self._recovered(u0, why, relaxed, info, False)
            got[1].update(safe=False, plan=None)
            return got
        if first is None:
            return None
        u0, relaxed, x_all, u_all = first
        self._plan_x, self._plan_u = np.vstack([x[None], x_all]), np.vstack([u0[None], u_all])
        self._plan_y, self._k, self._y_at = None, 0, 0
        return self._recovered(u0, why, relaxed, info, False)

    def _recover_velocity(self, x: np.ndarray, why: str, t0: float, info: dict):
        """A velocity a little beyond its bound, the position plannable: plan from the velocity
        projected onto the bound, and take the plan's first input less the excess per dt (so
        the next knot's velocity is the plan's, its position off by half the excess times dt),
        scaled onto the thrust bound if needed; verified from the measured state like any
        recovery. None when that does not verify."""
        c = self.config
        xp = np.r_[x[:2], np.clip(x[2:], c.x_min[2:], c.x_max[2:])]
        if np.array_equal(xp, x) or not self._plannable(xp):
            return None
        left = self.budget - (time.perf_counter() - t0)
        if left <= 0:
            return None
        shifted = self._shifted()
        extra = () if shifted is None else (shifted,)
        plan = self.planner.plan(
            Scene(self._snapped(xp), self._goal, self._pboxes, c), extra, left, self.shift_at
        )
        info["n_solves"] = info.get("n_solves", 0) + plan.n_solves
        if not plan.ok or time.perf_counter() - t0 > self.budget:
            return None
        u0 = np.asarray(plan.u[0], float) - (x[2:] - xp[2:]) / c.dt
        norm = math.hypot(*u0)
        if norm > c.umax:
            u0 *= c.umax / norm
        ok, _, relaxed = check_first_segment(c, self._pboxes, x, u0, self.recovery_depth + self.tightening)
        if not ok:
            return None
        x1 = rollout(c, x, u0[None])[-1]
        ok, _, x_all, u_all = check_continuation(
            c, self._pboxes, x1, plan.u[1:], continuous=self.guard == "path"
        )
        if not ok:
            return None
        n = len(plan.u) - 1
        self._plan_x = np.vstack([x[None], x_all[: n + 1]])
        self._plan_u = np.vstack([u0[None], u_all[:n]])
        self._plan_y, self._k, self._y_at = plan.y, 0, 0
        return self._recovered(u0, why, relaxed, info, True)

    def _recovered(self, u0, why: str, relaxed: list[int], info: dict, planned: bool):
        info.update(
            status="recover",
            reason=why,
            relaxed=relaxed,
            safe=True,
            planned=planned,
            plan=(self._plan_x, self._plan_u),
        )
        return np.array(u0, float), info
