"""``sup ||e(xbar)||`` on a slab (:mod:`ismpc_gen.bounds.objectives`)."""

from __future__ import annotations

import numpy as np

from ..enclosure import round_down
from .base import BoxTerms, Objective


class ErrorNorm(Objective):
    """``sup ||e(xbar)||`` on the slab (the absolute error, eq. ``erro1``)."""

    kind = "abs"
    uses_norm = False

    def _upper(self, bx: BoxTerms) -> float:
        return self._norm_mv(bx)

    def value(self, x: np.ndarray) -> float:
        return float(np.linalg.norm(self.palm.error(self.slab, x)))

    def values(self, xs: np.ndarray) -> np.ndarray:
        return np.linalg.norm(self.palm.error(self.slab, xs), axis=1)

    def _exact_lower(self, xs: list, ne) -> float:
        return round_down(ne)
