"""Settings and constants declared once: each default and each range lives beside its dataclass.

Two kinds of value have a default and a range:

* a static **setting** (a field of a frozen config dataclass such as
  :class:`~jaxerode.PressureConfig`), declared with :func:`setting`. The dataclass's
  ``__post_init__`` calls :func:`check`, and the scene loader derives its key from the same field
  (:func:`jaxerode.scene.setting_key`): the default, the accepted range and the choices are written
  once, so a scene file and a direct ``Config(...)`` accept the same values.
* a differentiable **constant** (an entry of :class:`~jaxerode.Params`), declared as a
  :class:`Constant` in its law's ``CONSTANTS`` table: the default, the range a scene accepts, the
  unit, the fit's default transform and range, and the value on bodies the law does not act on.
  The law's ``make_params``, the scene's tables and ``fitting``'s free parameters all read it.
"""

from __future__ import annotations

import dataclasses
import math
import numbers
from typing import Any

# A bound that keeps every integer setting inside the int32 loop counters of the compiled step.
INT32_MAX = 2**31 - 1


@dataclasses.dataclass(frozen=True)
class Range:
    """The values a setting accepts.

    Attributes:
        kind: ``"int"``, ``"float"``, ``"str"`` or ``"bool"``.
        low, high: inclusive bounds of a number (None: unbounded; an int's high is at most int32's).
        low_open, high_open: make the bound exclusive.
        choices: the strings a ``"str"`` setting may take (None: any).
        optional: None is accepted (a setting whose absence means something).
    """

    kind: str
    low: float | None = None
    high: float | None = None
    low_open: bool = False
    high_open: bool = False
    choices: tuple[str, ...] | None = None
    optional: bool = False

    def __post_init__(self):
        if self.kind not in ("int", "float", "str", "bool"):
            raise ValueError(f"Range.kind must be int, float, str or bool, got {self.kind!r}")
        if self.kind == "int":
            high = INT32_MAX if self.high is None else min(self.high, INT32_MAX)
            object.__setattr__(self, "high", high)

    def text(self) -> str:
        """The range in words: ``in (0, 1]``, ``positive``, ``>= 1``, ``one of ...``."""
        if self.kind == "bool":
            return "True or False"
        if self.kind == "str":
            return "a string" if self.choices is None else f"one of {', '.join(map(repr, self.choices))}"
        what = "an integer" if self.kind == "int" else "a number"
        lo, hi = self.low, self.high
        if lo is not None and hi is not None:
            return f"{what} in {'(' if self.low_open else '['}{lo:g}, {hi:g}{')' if self.high_open else ']'}"
        if lo is not None:
            if lo == 0 and self.low_open:
                return "positive"
            return f"{'>' if self.low_open else '>='} {lo:g}"
        if hi is not None:
            return f"{'<' if self.high_open else '<='} {hi:g}"
        return what

    def problem(self, v: Any) -> str | None:
        """What is wrong with ``v`` (``"must be ..."``), or None when it is accepted."""
        if v is None:
            return None if self.optional else f"must be {self.text()}"
        if self.kind == "bool":
            return None if isinstance(v, bool) else "must be True or False"
        if self.kind == "str":
            if not isinstance(v, str) or (self.choices is not None and v not in self.choices):
                return f"must be {self.text()}"
            return None
        if isinstance(v, bool) or not isinstance(v, numbers.Real):
            return f"must be {self.text()}"
        if self.kind == "int" and not isinstance(v, numbers.Integral):
            return f"must be {self.text()}"
        if self.kind == "float" and not math.isfinite(float(v)):
            return "must be finite"
        lo, hi = self.low, self.high
        if lo is not None and (v <= lo if self.low_open else v < lo):
            return f"must be {self.text()}"
        if hi is not None and (v >= hi if self.high_open else v > hi):
            return f"must be {self.text()}"
        return None


def setting(
    default: Any = dataclasses.MISSING,
    *,
    kind: str | None = None,
    low: float | None = None,
    high: float | None = None,
    low_open: bool = False,
    high_open: bool = False,
    choices: tuple[str, ...] | None = None,
    optional: bool | None = None,
):
    """A dataclass field with its default and :class:`Range` (in the field's metadata).

    ``kind`` is read from ``choices`` or the default's type when not given; ``optional`` (None
    accepted) defaults to whether the default is None.
    """
    if kind is None:
        if choices is not None or isinstance(default, str):
            kind = "str"
        elif isinstance(default, bool):
            kind = "bool"
        elif isinstance(default, int):
            kind = "int"
        elif isinstance(default, float):
            kind = "float"
        else:
            raise TypeError("setting: give kind= where the default does not show it")
    if optional is None:
        optional = default is None
    rng = Range(kind, low, high, low_open, high_open, None if choices is None else tuple(choices), optional)
    return dataclasses.field(default=default, metadata={"range": rng})


def range_of(cls, name: str) -> Range:
    """The :class:`Range` of setting ``name`` of the dataclass ``cls``."""
    return _field(cls, name).metadata["range"]


def default_of(cls, name: str) -> Any:
    """The default of field ``name`` of the dataclass ``cls`` (``dataclasses.MISSING`` if none)."""
    return _field(cls, name).default


def _field(cls, name: str) -> dataclasses.Field:
    for f in dataclasses.fields(cls):
        if f.name == name:
            return f
    raise KeyError(f"{cls.__name__} has no field {name!r}")


def check(obj) -> None:
    """Raise ``ValueError("Cls.name must be ..., got v")`` for the first setting of the dataclass
    instance ``obj`` outside its range (fields made by :func:`setting`; others are not checked)."""
    for f in dataclasses.fields(obj):
        rng = f.metadata.get("range")
        if rng is None:
            continue
        v = getattr(obj, f.name)
        problem = rng.problem(v)
        if problem is not None:
            raise ValueError(f"{type(obj).__name__}.{f.name} {problem}, got {v!r}")


@dataclasses.dataclass(frozen=True)
class Constant:
    """A differentiable constant of a law (an entry of :class:`~jaxerode.Params`).

    Attributes:
        default: its value where the scene leaves it out (None: required).
        low, high: the range a scene accepts (None: open); ``low_open`` / ``high_open`` exclude
            the bound itself.
        unit: its unit, for messages and fit reports.
        transform: the fit's default transform (``"log"``, ``"bounded"``, ``"linear"``).
        fit_range: the fit's default range (SI), or None.
        off: its value on bodies without the law's table (where the law must do nothing).
    """

    default: float | None = None
    low: float | None = None
    high: float | None = None
    unit: str = "1"
    transform: str = "linear"
    fit_range: tuple[float, float] | None = None
    off: float = 0.0
    low_open: bool = False
    high_open: bool = False

    @property
    def range(self) -> Range:
        """The values a scene accepts, as a :class:`Range`."""
        return Range("float", self.low, self.high, self.low_open, self.high_open)


def defaults(constants: dict[str, Constant]) -> dict[str, float]:
    """``{name: default}`` of a table of constants (the required ones left out)."""
    return {k: c.default for k, c in constants.items() if c.default is not None}
