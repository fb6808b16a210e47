"""The two ways a predictor ranks strategies for an online solver, as explicit declarations.

A predictor says which one it is by subclassing one of these ABCs (or registering with it:
``ObstacleRanker.register(cls)``), and the solver dispatches on that (:func:`ranking_protocol`)
instead of probing which methods an object happens to have:

- :class:`ObstacleRanker`: one score per strategy class and obstacle,
  ``obstacle_log_probs(scene, timings=None) -> (n_obs, n_classes)`` log-probabilities over the
  classes of ``dictionary``, whose ``pins[c]`` is the binaries class c fixes for one obstacle;
- :class:`AssignmentRanker`: whole assignments in try order, ``candidates(scene, k)``.
"""

from __future__ import annotations

import abc
from typing import Any

import numpy as np


class ObstacleRanker(abc.ABC):
    """Per-obstacle log-probabilities over the classes of a dictionary of pins."""

    #: the shared classes: ``dictionary.pins`` (n_classes, ...) holds each class's binaries
    dictionary: Any

    @abc.abstractmethod
    def obstacle_log_probs(self, scene: Any, timings: dict | None = None) -> np.ndarray:
        """(n_obs, n_classes) log-probabilities of every obstacle's class (-inf: ruled out).
        ``timings``, when given, may receive seconds by stage (``"render"``: building the
        inputs, ``"network"``: the forward pass); an implementation that times nothing
        leaves it alone."""


class AssignmentRanker(abc.ABC):
    """Whole binary assignments, best first."""

    @abc.abstractmethod
    def candidates(self, scene: Any, k: int = 1) -> list[np.ndarray]:
        """Up to ``k`` distinct assignments, in the order to try them."""


def ranking_protocol(predictor: object) -> type[ObstacleRanker] | type[AssignmentRanker]:
    """The protocol ``predictor`` declares; TypeError if it declares neither, or both."""
    per_obstacle = isinstance(predictor, ObstacleRanker)
    whole = isinstance(predictor, AssignmentRanker)
    if per_obstacle and whole:
        raise TypeError(f"{type(predictor).__name__} declares both ObstacleRanker and AssignmentRanker")
    if per_obstacle:
        return ObstacleRanker
    if whole:
        return AssignmentRanker
    raise TypeError(
        f"{type(predictor).__name__} declares no ranking protocol: subclass (or register with) "
        "coco_core.learn.protocols.ObstacleRanker (obstacle_log_probs(scene, timings) and a "
        "dictionary of pins) or AssignmentRanker (candidates(scene, k))"
    )
