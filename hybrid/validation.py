"""Declarative validation of configuration dataclasses.

A field states its rule where it is declared, and ``__post_init__`` calls
:func:`check_fields` (cross-field rules stay hand-written after it):

>>> @dataclass(frozen=True)
... class Config:
...     estimator: str = param("E1", one_of=("E1", "E2"))
...     gate_epsilon: float = param(0.0, interval="[0, 0.5)")
...     max_iter: int = param(100, integer=True, interval="[1, inf)")
...     def __post_init__(self) -> None:
...         check_fields(self)

A violation raises ``ValueError("Config.gate_epsilon must be in [0, 0.5), got 0.7")``;
NaN fails every interval.
"""

from __future__ import annotations

import dataclasses
import math
import numbers
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np

__all__ = ["Interval", "Rule", "param", "check_fields", "check_value"]


@dataclass(frozen=True)
class Interval:
    """A real interval ``lo .. hi`` with open or closed ends (``inf`` allowed, always open)."""

    lo: float
    hi: float
    lo_open: bool
    hi_open: bool

    @classmethod
    def parse(cls, text: str) -> Interval:
        """Parse ``"[0, 0.5)"``, ``"(0, inf)"``, ``"[-inf, 1]"``-style notation."""
        s = text.strip()
        if len(s) < 5 or s[0] not in "[(" or s[-1] not in "])" or "," not in s:
            raise ValueError(f"interval must look like '[a, b)', got {text!r}")
        lo_s, hi_s = (p.strip() for p in s[1:-1].split(",", 1))
        try:
            lo, hi = float(lo_s), float(hi_s)
        except ValueError:
            raise ValueError(f"interval bounds must be numbers, got {text!r}") from None
        if math.isnan(lo) or math.isnan(hi) or lo > hi:
            raise ValueError(f"interval must have lo <= hi, got {text!r}")
        return cls(lo, hi, s[0] == "(" or math.isinf(lo), s[-1] == ")" or math.isinf(hi))

    def __contains__(self, v: float) -> bool:
        above = v > self.lo if self.lo_open else v >= self.lo
        below = v < self.hi if self.hi_open else v <= self.hi
        return bool(above and below)

    def __str__(self) -> str:
        def num(x: float) -> str:
            return ("-inf" if x < 0 else "inf") if math.isinf(x) else f"{x:g}"
        return (f"{'(' if self.lo_open else '['}{num(self.lo)}, {num(self.hi)}"
                f"{')' if self.hi_open else ']'}")


@dataclass(frozen=True)
class Rule:
    """What a field's value must satisfy.

    Attributes
    ----------
    one_of : tuple or None
        The allowed values (compared with ``==``).
    interval : Interval or None
        The allowed real range (the value must be a finite or infinite real, not NaN).
    integer : bool
        The value must be integral (an int, or a float with no fractional part).
    boolean : bool
        The value must be a bool (``numpy.bool_`` accepted).
    optional : bool
        ``None`` is allowed as well.
    """

    one_of: tuple[Any, ...] | None = None
    interval: Interval | None = None
    integer: bool = False
    boolean: bool = False
    optional: bool = False

    def describe(self) -> str:
        """The rule in words, as the error message states it."""
        parts = []
        if self.boolean:
            parts.append("a bool")
        if self.one_of is not None:
            parts.append(f"one of {self.one_of}")
        if self.integer:
            parts.append("an integer")
        if self.interval is not None:
            parts.append(f"in {self.interval}")
        text = " ".join(parts) if parts else "any value"
        return text + (" or None" if self.optional else "")

    def holds(self, v: Any) -> bool:
        """Whether ``v`` satisfies the rule."""
        if v is None:
            return self.optional
        if self.boolean and not isinstance(v, bool | np.bool_):
            return False
        if self.one_of is not None and not any(v == c for c in self.one_of):
            return False
        if self.integer or self.interval is not None:
            if isinstance(v, bool | np.bool_) or not isinstance(v, numbers.Real):
                return False
            x = float(v)
            if math.isnan(x):
                return False
            if self.integer and not (math.isfinite(x) and x == int(x)):
                return False
            if self.interval is not None and x not in self.interval:
                return False
        return True


def param(default: Any = dataclasses.MISSING, *, one_of: Sequence[Any] | None = None,
          interval: str | None = None, integer: bool = False, boolean: bool = False,
          optional: bool = False, default_factory: Any = dataclasses.MISSING) -> Any:
    """A dataclass field carrying its validation :class:`Rule` (checked by :func:`check_fields`).

    Parameters
    ----------
    default, default_factory
        As for :func:`dataclasses.field`.
    one_of : sequence, optional
        The allowed values.
    interval : str, optional
        The allowed range in interval notation, e.g. ``"(0, 1]"`` or ``"[1, inf)"``.
    integer, boolean, optional : bool
        The value must be integral / a bool / may also be ``None``.
    """
    rule = Rule(tuple(one_of) if one_of is not None else None,
                Interval.parse(interval) if interval is not None else None,
                integer, boolean, optional)
    if default is not dataclasses.MISSING and not rule.holds(default):
        raise ValueError(f"default {default!r} violates its own rule ({rule.describe()})")
    kw: dict[str, Any] = {"metadata": {"rule": rule}}
    if default is not dataclasses.MISSING:
        kw["default"] = default
    if default_factory is not dataclasses.MISSING:
        kw["default_factory"] = default_factory
    return dataclasses.field(**kw)


def check_value(owner: str, name: str, value: Any, rule: Rule) -> None:
    """Raise ``ValueError("<owner>.<name> must be <rule>, got <value>")`` unless ``value``
    satisfies ``rule``."""
    if not rule.holds(value):
        raise ValueError(f"{owner}.{name} must be {rule.describe()}, got {value!r}")


def check_fields(obj: Any) -> None:
    """Check every field of the dataclass instance ``obj`` declared with :func:`param`.

    Raises
    ------
    ValueError
        Naming the class, the field, the rule and the offending value (the first violation in
        field order).
    """
    owner = type(obj).__name__
    for f in dataclasses.fields(obj):
        rule = f.metadata.get("rule")
        if rule is not None:
            check_value(owner, f.name, getattr(obj, f.name), rule)
