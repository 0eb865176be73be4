"""``sup ||e(xbar)|| / ||xbar||`` on a slab (:mod:`ismpc_gen.bounds.objectives`): the
mean-value form of the squared ratio, the level test of a probe, and the hull bound of the
origin slab."""

from __future__ import annotations

import math

import numpy as np
from flint import arb

from ...model import Palm
from ..enclosure import Enclosure, ipow, raise_floor, round_down, round_up
from ..geometry import Region
from .base import BoxTerms, Objective


class ErrorRatio(Objective):
    """``sup ||e(xbar)|| / ||xbar||`` on the slab (eps_f0 on the origin slab, where the bound
    over hull(box u {0}) of ``||J - [A_0 B_0]||_2`` handles the singularity at 0)."""

    kind = "ratio"

    def __init__(self, palm: Palm, enc: Enclosure, region: Region):
        super().__init__(palm, enc, region)
        self.origin = region.slab.contains_origin

    def _atol_scale(self, amat: float, big: np.ndarray) -> float:
        return amat

    def _upper(self, bx: BoxTerms) -> float:
        eup, r, cx, gS, Xg = self._norm_terms(bx)
        best = round_up(eup / r) if round_down(r) > 0 else math.inf
        if math.isfinite(best):
            best = self._ratio_mv(bx, best, cx, gS, Xg)
        if self.origin:
            best = self._origin_hull(bx, best)
        if self.slopes and not (self.probe is not None and best <= self.probe) \
                and self._slope_due():
            # the slope forms where the classic ones leave the box open (the guide of the
            # bisections: see _slope_won)
            best = self._slope_won(best, self._slope_ratio(bx, max(round_down(r), 0.0),
                                                           self.probe), self.probe)
        return best

    def _ratio_mv(self, bx: BoxTerms, best: float, cx, gS, Xg) -> float:
        """``best`` lowered by the mean-value form of ||e||^2/||xbar||^2 and, with a ``probe``
        level t, by the test ||e||^2 - t^2 ||xbar||^2 <= 0 on the box."""
        e, ds, N = bx.e, bx.ds, self.N
        S = sum((ipow(v, 2) for v in Xg), arb(0))
        if bx.dmv > 0:
            S = raise_floor(S, arb(bx.dmv) * arb(bx.dmv))
        E2 = sum((ipow(v, 2) for v in e), arb(0))
        Sc = sum((v * v for v in cx), arb(0))
        base = sum((v * v for v in bx.ec), arb(0)) / Sc
        # S * S of a wide ball can dip below 0 (then the form is lost): the sharp square
        # is used for mixed theta (axis-aligned slabs keep their historical floats)
        S2 = ipow(S, 2) if self.mixed else S * S
        grads = [2 * ds[j] / S - 2 * E2 * gS[j] / S2 for j in range(N)]
        mv = self._mv(base, grads, bx.dx, bx.c, bx.lo, bx.hi, bx.cut)
        if mv.is_finite():
            best = min(best, round_up(mv.nonnegative_part().sqrt()))
        t = self.probe
        if t is not None and best > t:
            # is ratio <= t on box ∩ slab? the mean-value form of ||e||^2 - t^2 ||x||^2
            # (no division); if it is <= 0, t is an upper bound of the box
            t2 = arb(t) * arb(t)
            hb = sum((v * v for v in bx.ec), arb(0)) - t2 * Sc
            hg = [2 * ds[j] - 2 * t2 * gS[j] for j in range(N)]
            infl = self.influence
            mono = self.monotone        # the signs are the ratio's, not the level test's
            h = self._mv(hb, hg, bx.dx, bx.c, bx.lo, bx.hi, bx.cut)
            self.monotone = mono
            if h.is_finite() and round_up(h) <= 0:
                best = t
            elif infl is not None:
                self.influence = infl
        return best

    def _origin_hull(self, bx: BoxTerms, best: float) -> float:
        """The origin slab: ``best`` lowered by sup over hull(box u {0}) of ||J - [A_0 B_0]||_2."""
        lo, hi = bx.lo, bx.hi
        if self.frame:
            xl = np.array([round_down(v) for v in bx.X])
            xh = np.array([round_up(v) for v in bx.X])
            x0 = all(a <= 0 for a in xl) and all(b >= 0 for b in xh)
        else:
            xl, xh = lo, hi
            x0 = all(a <= 0 for a in lo) and all(b >= 0 for b in hi)
        # mixed theta: a box farther from 0 than its diameter gains nothing from the hull
        # of box u {0} (it is only a cheaper bound), so it is skipped there
        if not (self.mixed and math.isfinite(best) and not x0
                and sum(max(a, -b, 0.0) ** 2 for a, b in zip(xl, xh))
                > sum((b - a) ** 2 for a, b in zip(xl, xh))):
            best = min(best, self._hull_ratio(
                xl, xh, bx.vals if x0 and not self.frame else None))
        return best

    def value(self, x: np.ndarray) -> float:
        ne = float(np.linalg.norm(self.palm.error(self.slab, x)))
        nx = float(np.linalg.norm(x))
        return ne / nx if nx > 0 else 0.0

    def values(self, xs: np.ndarray) -> np.ndarray:
        e = np.linalg.norm(self.palm.error(self.slab, xs), axis=1)
        r = np.linalg.norm(xs, axis=1)
        return np.divide(e, r, out=np.zeros_like(e), where=r > 0)

    def _exact_lower(self, xs: list, ne) -> float:
        nx = self._exact_norm(xs)
        if round_down(nx) <= 0:
            return 0.0
        return round_down(ne / nx)
