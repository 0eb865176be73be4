"""The start of a run as it is given: ``"x1=82deg,x2=0"`` (a value may carry its unit, or deg
for a variable in rad), a mapping or an array, as the vector over the variables."""

from __future__ import annotations

import math
import re
from collections.abc import Mapping, Sequence

import numpy as np

from ..errors import InputError

_NUM = re.compile(r"^\s*([-+]?(?:\d+\.?\d*|\.\d+)(?:[eE][-+]?\d+)?)\s*(.*?)\s*$")
#: A variable declared in rad may be given in deg (converted); no other unit converts.
RADIAN, DEGREE = "rad", "deg"


def _unit_value(key: str, value: str, v: float, unit: str, declared: str, field: str) -> float:
    """``v`` given with ``unit``, in ``key``'s declared unit (deg -> rad only)."""
    if not unit or unit == declared:
        return v
    if declared == RADIAN and unit == DEGREE:
        return math.radians(v)
    if declared:
        other = " or deg" if declared == RADIAN else ""
        raise InputError(f"{key}: {unit!r} is not the unit of {key} ([units] declares "
                         f"{key} = {declared!r})", field=field,
                         hint=f"Give {key} in {declared}{other}, or as a plain number (in "
                              f"{declared}); no other unit is converted")
    raise InputError(f"{key}: {value!r} has the unit {unit!r}, but the spec declares no unit "
                     f"for {key}", field=field,
                     hint=f"Give {key} as a plain number in the model's unit, or declare its "
                          f'unit in the spec\'s [units] ({key} = "rad" accepts deg too)')


def parse_assignments(text: str, names: Sequence[str], *, field: str = "--x0",
                      units: Mapping[str, str] | None = None) -> dict:
    """Parse ``"x1=82deg,x2=0"`` into ``{"x1": 1.431..., "x2": 0.0}``.

    Values are numbers, optionally followed by a unit: the variable's own ``[units]`` entry
    (``units``), or ``deg`` for a variable in ``rad`` (converted to radians). Any other unit,
    or a unit on a variable without one, is refused. Names must be among ``names``; each may
    appear once. Names not given are absent from the result.

    Raises
    ------
    InputError
        Naming the field and the offending entry.
    """
    units = dict(units or {})
    out: dict[str, float] = {}
    text = (text or "").strip()
    if not text:
        return out
    for part in text.split(","):
        part = part.strip()
        if not part:
            continue
        if "=" not in part:
            raise InputError(f"expected NAME=VALUE, got {part!r}", field=field,
                             hint=f"e.g. {names[0]}=0.1" if names else None)
        key, value = (p.strip() for p in part.split("=", 1))
        if key not in names:
            raise InputError(f"unknown variable {key!r}; expected one of {', '.join(names)}",
                             field=field)
        if key in out:
            raise InputError(f"{key} is given twice", field=field)
        mt = _NUM.match(value)
        if mt is None:
            raise InputError(f"{key}: cannot read {value!r} as a number "
                             "(optionally followed by its unit)", field=field)
        v = _unit_value(key, value, float(mt.group(1)), mt.group(2), units.get(key, ""), field)
        if not math.isfinite(v):
            raise InputError(f"{key}: {value!r} is not finite", field=field)
        out[key] = v
    return out


def _vector(value, names: Sequence[str], what: str, units=None, origin=None) -> np.ndarray:
    """The vector over ``names`` of a start given as None, text, a mapping or an array;
    ``origin`` (the equilibrium, for physical values) is subtracted, and a name a text or
    mapping does not give is at the origin."""
    base = np.zeros(len(names)) if origin is None else np.asarray(origin, float)
    if value is None:
        return np.zeros(len(names))
    if isinstance(value, str):
        value = parse_assignments(value, names, field=what, units=units)
    if isinstance(value, Mapping):
        unknown = sorted(set(value) - set(names))
        if unknown:
            raise InputError(f"unknown variable {unknown[0]!r}; expected one of "
                             f"{', '.join(names)}", field=what)
        return np.array([float(value[k]) - b if k in value else 0.0
                         for k, b in zip(names, base)])
    arr = np.array(value, dtype=float).ravel()
    if arr.shape != (len(names),):
        raise InputError(f"expected {len(names)} values ({', '.join(names)}), got {arr.size}",
                         field=what)
    if not np.all(np.isfinite(arr)):
        raise InputError("values must be finite", field=what)
    return arr - base if origin is not None else arr
