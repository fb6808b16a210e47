"""Type checks for settings dataclasses, and their plain form: one rule everywhere.

Integers: Python or numpy integers (stored as int); a bool, a float or None is refused.
Numbers: Python or numpy reals (stored as float); a bool, a string or None is refused, NaN
always, inf unless allowed. Flags: Python or numpy bools (stored as bool) only.
"""

from __future__ import annotations

import dataclasses
import math
import numbers
from typing import Self

import numpy as np


class Plain:
    """``to_dict``, ``from_dict`` and ``replace`` of a frozen settings dataclass: its fields as
    plain values, read back with the tuple fields' lists (JSON's) as tuples again."""

    def to_dict(self) -> dict:
        return dataclasses.asdict(self)

    @classmethod
    def from_dict(cls, d: dict) -> Self:
        tuples = {f.name for f in dataclasses.fields(cls) if isinstance(f.default, tuple)}
        return cls(**{k: tuple(v) if k in tuples else v for k, v in d.items()})

    def replace(self, **changes) -> Self:
        return dataclasses.replace(self, **changes)


def integer(name: str, value, minimum: int | None = None) -> int:
    if isinstance(value, (bool, np.bool_)) or not isinstance(value, numbers.Integral):
        raise ValueError(f"{name} must be an integer{_at_least(minimum)}, got {value!r}")
    value = int(value)
    if minimum is not None and value < minimum:
        raise ValueError(f"{name} must be an integer{_at_least(minimum)}, got {value}")
    return value


def number(name: str, value, minimum: float | None = None, allow_inf: bool = False) -> float:
    what = f"a {'' if allow_inf else 'finite '}number{_at_least(minimum)}"
    if isinstance(value, (bool, np.bool_)) or not isinstance(value, numbers.Real):
        raise ValueError(f"{name} must be {what}, got {value!r}")
    value = float(value)
    if math.isnan(value) or (math.isinf(value) and not allow_inf):
        raise ValueError(f"{name} must be {what}, got {value}")
    if minimum is not None and value < minimum:
        raise ValueError(f"{name} must be {what}, got {value}")
    return value


def flag(name: str, value) -> bool:
    if not isinstance(value, (bool, np.bool_)):
        raise ValueError(f"{name} must be True or False, got {value!r}")
    return bool(value)


def choice(name: str, value, options: tuple) -> None:
    if value not in options:
        raise ValueError(f"{name} must be {' or '.join(map(repr, options))}, got {value!r}")


def _at_least(minimum) -> str:
    return "" if minimum is None else f" >= {minimum}"
