"""The registry of systems: ``register(name, factory)`` and ``get_system(name, **config)``.

A factory is any callable returning a :class:`coco_core.systems.base.System`. The built-in
systems register themselves when their module is imported; :func:`get_system` imports the
module of a built-in name on first use, so ``get_system("cartpole")`` needs no import first.
"""

from __future__ import annotations

import importlib
from collections.abc import Callable

from coco_core.systems.base import (
    Command,
    Groups,
    LineCodec,
    Param,
    ScipEncoding,
    SocBlock,
    StandardForm,
    System,
    Theta,
    Vectors,
    Verdict,
    rng_for,
)

__all__ = [
    "Command",
    "Groups",
    "LineCodec",
    "Param",
    "ScipEncoding",
    "SocBlock",
    "StandardForm",
    "System",
    "Theta",
    "Vectors",
    "Verdict",
    "get_system",
    "names",
    "register",
    "rng_for",
]

_FACTORIES: dict[str, Callable[..., System]] = {}
#: built-in systems: name -> module that registers it when imported
BUILTIN = {
    "free_flyer": "coco_core.systems.free_flyer",
    "cartpole": "coco_core.systems.cartpole",
    "example": "coco_core.systems.example",
    "grasping": "coco_core.systems.grasping",
}


def register(name: str, factory: Callable[..., System]) -> None:
    """Make ``get_system(name, **config)`` call ``factory(**config)``. Re-registering a name
    with another factory is an error (two systems would answer to one name)."""
    if not name or not name.replace("_", "").isalnum():
        raise ValueError(f"system names are letters, digits and underscores, got {name!r}")
    old = _FACTORIES.get(name)
    if old is not None and old is not factory:
        raise ValueError(f"system {name!r} is already registered by {old!r}")
    _FACTORIES[name] = factory


def get_system(name: str, **config) -> System:
    """The system registered as ``name``, built with ``config``."""
    if name not in _FACTORIES and name in BUILTIN:
        importlib.import_module(BUILTIN[name])
    if name not in _FACTORIES:
        raise ValueError(f"unknown system {name!r}; known: {', '.join(names())}")
    system = _FACTORIES[name](**config)
    if not isinstance(system, System):
        raise TypeError(f"the factory of {name!r} returned {type(system).__name__}, not a System")
    return system


def names() -> list[str]:
    """Registered and built-in system names."""
    return sorted(set(_FACTORIES) | set(BUILTIN))
