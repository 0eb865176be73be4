"""Approximation-error bounds of the PALM (paper eq. ``erro1``).

For the origin slab, eps_f0 >= sup ||e_0(xbar)|| / ||xbar||. For the other slabs j, a pair
(eps_f, eps_g) with ||e_j(xbar)|| <= eps_f ||xbar|| + eps_g on every slab. All sups are over the
slab intersected with the box.

- lower bounds: CasADi + IPOPT maximisation, multistart (a true point, re-evaluated exactly);
- upper bounds: interval branch and bound with python-flint (a certified enclosure);
- the (eps_f, eps_g) trade-off curve by cutting planes (piqp).

CasADi and flint objects never leave this module.
"""

from __future__ import annotations

from dataclasses import dataclass

from .model import Palm
from .progress import SILENT, Progress


@dataclass(frozen=True)
class Bracket:
    """lower <= true sup <= upper. ``argmax`` is the xbar that attains ``lower``."""

    lower: float
    upper: float
    argmax: tuple[float, ...] | None = None
    seconds: float = 0.0
    evaluations: int = 0

    @property
    def gap(self) -> float:
        """Relative gap (upper - lower) / upper (0 when both are 0)."""
        return 0.0 if self.upper == 0 else (self.upper - self.lower) / self.upper


@dataclass(frozen=True)
class EpsValue:
    """One eps used by the design: ``value`` in use, with its bracket and how it was chosen.

    ``method`` is one of "certified", "sampled", "explicit".
    """

    value: float
    lower: float | None
    upper: float | None
    method: str


@dataclass(frozen=True)
class SlabBounds:
    index: int
    error_ratio: Bracket                 # sup ||e|| / ||xbar|| on the slab
    error_abs: Bracket | None            # sup ||e|| on the slab; None for the origin slab
    eps_f: float                         # the per-slab pair used (certified: on the trade-off curve)
    eps_g: float                         # 0 for the origin slab; eps_f is eps_f0 there


@dataclass(frozen=True)
class Bounds:
    palm: Palm
    mode: str                            # "certified" | "sampled" | "explicit"
    slabs: tuple[SlabBounds, ...]
    eps_f0: EpsValue
    eps_f: EpsValue
    eps_g: EpsValue
    tradeoff: tuple[tuple[float, float], ...] = ()   # (eps_f, eps_g) points on the curve
    seconds: float = 0.0


def compute_bounds(palm: Palm, *, mode: str | None = None, tolerance: float = 0.01,
                   progress: Progress = SILENT) -> Bounds:
    """Bracket every sup to a relative gap of ``tolerance`` and choose eps per the spec's mode."""
    raise NotImplementedError
