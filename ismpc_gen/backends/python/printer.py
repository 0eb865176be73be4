"""Python float literals: 17 significant digits, so every constant round-trips."""

from __future__ import annotations

import math
from dataclasses import dataclass

from ...errors import InputError


@dataclass(frozen=True)
class PythonPrinter:
    """Literals of Python floats (the module always computes in double)."""

    precision: str = "double"

    def lit(self, value: float) -> str:
        """``value`` with 17 significant digits and a decimal point or an exponent."""
        v = float(value)
        if not math.isfinite(v):
            raise InputError(f"cannot print the non-finite constant {v!r} as a literal",
                             field="design.json")
        text = format(v, ".17g")
        return text if any(ch in text for ch in ".eE") else text + ".0"
