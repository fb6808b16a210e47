"""A closed-loop cart-pole episode: model-predictive control with the online solver, and
its animation (cart, pole, walls, contact forces) as a GIF.

Each step the controller solves the 10-step problem from the measured state and applies
the first input (cart force and the wall forces it predicts); the plant is the same
linearised model with the contact law applied to the true state, so the wall forces come
from the physics, not from the plan. When CoCo finds no verified point, SCIP is asked
(uncapped); when neither has a point the episode stops there.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from coco_core.systems.cartpole.config import CartPoleConfig
from coco_core.systems.cartpole.verify import penetration


@dataclass
class Episode:
    x: list[np.ndarray] = field(default_factory=list)  # measured states, one per step + 1
    u: list[np.ndarray] = field(default_factory=list)  # applied [cart force, left, right]
    who: list[str] = field(default_factory=list)  # "coco" or "scip" per step
    time_s: list[float] = field(default_factory=list)
    stopped: str = ""


def contact_forces(config: CartPoleConfig, x: np.ndarray) -> np.ndarray:
    """The walls' forces on the true state: max(0, κδ + νδ̇) in contact, 0 otherwise."""
    delta, ddelta = penetration(config, x[None])
    spring = config.stiffness * delta[0] + config.damping * ddelta[0]
    return np.where(delta[0] > 0, np.maximum(spring, 0.0), 0.0)


def run_episode(system, solver, x0: np.ndarray, steps: int = 40, fallback=None) -> Episode:
    """MPC from x0 for ``steps`` steps; ``fallback(theta)`` -> (z, y) or None after a CoCo miss."""
    c = system.config
    A, B = c.continuous()
    ep = Episode(x=[np.asarray(x0, float)])
    for _ in range(steps):
        x = np.clip(ep.x[-1], -c.box, c.box)  # measured; the plant may leave the box by rounding
        theta = system.check_theta({"x0": x})
        a = solver.solve(theta)
        ep.time_s.append(a.time_total)
        if a.feasible:
            z, who = a.z, "coco"
        else:
            got = fallback(theta) if fallback is not None else None
            if got is None:
                ep.stopped = f"no plan at step {len(ep.u)}: {a.reason}"
                break
            z, who = got[0], "scip"
        _, u = system.split(z)
        applied = np.r_[u[0, 0], contact_forces(c, x)]
        ep.u.append(applied)
        ep.who.append(who)
        ep.x.append(x + c.dt * (A @ x + B @ applied))
    return ep


def animate(config: CartPoleConfig, ep: Episode, path: Path, fps: int = 10) -> Path:
    """Cart, pole, walls and the wall forces (arrows, in N) per step, to a GIF."""
    import matplotlib

    matplotlib.use("Agg", force=False)
    import matplotlib.pyplot as plt
    from matplotlib.animation import FuncAnimation, PillowWriter

    d, ell = config.wall_distance, config.pole_length
    fig, ax = plt.subplots(figsize=(5, 3.2))
    ax.set_xlim(-d - 0.35, d + 0.35)
    ax.set_ylim(-0.15, ell + 0.25)
    ax.set_aspect("equal")
    ax.set_yticks([])
    ax.set_xlabel("position (m)")
    for s in (-1, 1):
        ax.axvline(s * d, color="0.3", lw=3)
    ax.axhline(0, color="0.7", lw=1)
    cart = plt.Rectangle((0, -0.05), 0.2, 0.1, color="tab:blue")
    ax.add_patch(cart)
    (pole,) = ax.plot([], [], color="tab:orange", lw=3)
    arrows = [ax.annotate("", (0, 0), (0, 0), arrowprops={"color": "tab:red", "width": 2}) for _ in range(2)]
    label = ax.text(0.02, 0.95, "", transform=ax.transAxes, va="top", fontsize=8)

    def frame(k: int):
        x = ep.x[k]
        p, th = x[0], x[1]
        tip = np.array([p - ell * np.sin(th), ell * np.cos(th)])  # small-angle model's tip at p - l θ
        cart.set_x(p - 0.1)
        pole.set_data([p, tip[0]], [0.05, tip[1]])
        f = ep.u[k][1:] if k < len(ep.u) else np.zeros(2)
        for j, s in enumerate((-1, 1)):
            length = min(f[j] / 100.0, 0.3)
            start = np.array([s * d, tip[1]])
            arrows[j].set_position(start)
            arrows[j].xy = start - np.array([s * length, 0.0])
            arrows[j].set_visible(f[j] > 1e-6)
        who = ep.who[k] if k < len(ep.who) else ""
        label.set_text(f"t = {k * config.dt:.2f} s  forces L {f[0]:.1f} N, R {f[1]:.1f} N  {who}")
        return [cart, pole, label, *arrows]

    anim = FuncAnimation(fig, frame, frames=len(ep.x), blit=False)
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    anim.save(path, writer=PillowWriter(fps=fps))
    plt.close(fig)
    return path
