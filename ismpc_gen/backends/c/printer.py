"""C literals: doubles with 17 significant digits, floats with 9 and an ``f`` suffix."""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from ...errors import InputError


def double_literal(value: float) -> str:
    """A C double literal with 17 significant digits that parses back to ``value``.

    Always carries a decimal point or an exponent, so C reads it as a double.
    """
    v = float(value)
    if not math.isfinite(v):
        raise InputError(f"cannot print the non-finite constant {v!r} as a literal",
                         field="design.json")
    text = f"{v:.17g}"
    if not any(ch in text for ch in ".eE"):
        text += ".0"
    return text


def float_literal(value: float) -> str:
    """A C float literal (``f`` suffix, 9 significant digits) of ``numpy.float32(value)``."""
    v = float(value)
    f = np.float32(v) if math.isfinite(v) and abs(v) <= float(np.finfo(np.float32).max) \
        else np.float32(np.inf)
    if not math.isfinite(float(f)):
        raise InputError(f"the constant {v!r} does not fit in single precision",
                         field="design.json",
                         hint="Consider --precision double")
    text = f"{float(f):.9g}"
    if not any(ch in text for ch in ".eE"):
        text += ".0"
    return text + "f"


@dataclass(frozen=True)
class CPrinter:
    """Literals and math functions of one C precision."""

    precision: str

    @property
    def real(self) -> str:
        """The C scalar type."""
        return "double" if self.precision == "double" else "float"

    @property
    def suffix(self) -> str:
        """Suffix of the ``<math.h>`` functions (``sqrtf``)."""
        return "" if self.precision == "double" else "f"

    @property
    def max(self) -> float:
        """The largest finite value of the scalar type."""
        kind = np.float64 if self.precision == "double" else np.float32
        return float(np.finfo(kind).max)

    def lit(self, value: float) -> str:
        """``value`` as a literal of this precision."""
        return double_literal(value) if self.precision == "double" else float_literal(value)

    def vec_lit(self, value: float, nan: str, inf: str) -> str:
        """Like :meth:`lit`, but NaN/Inf become the given macro names (vectors only)."""
        v = float(value)
        if math.isnan(v):
            return nan
        if math.isinf(v):
            return inf if v > 0 else f"(-{inf})"
        return self.lit(v)
