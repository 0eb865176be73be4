"""``sup ||e(xbar)|| - a ||xbar|| - b`` on a slab (:mod:`ismpc_gen.bounds.objectives`): the
certification of a trade-off pair, with its slope and vertex forms."""

from __future__ import annotations

import math

import numpy as np
from flint import arb

from ...model import Palm
from ..enclosure import Enclosure, ipow, raise_floor, round_down, round_up
from ..geometry import Region
from ..slopes import vertex_excess
from .base import BoxTerms, Objective


class PairExcess(Objective):
    """``sup ||e(xbar)|| - a ||xbar|| - b`` on the slab: (a, b) is a valid (eps_f, eps_g) pair
    there when it is <= 0 (the certification of the trade-off pair).

    Parameters
    ----------
    palm, enc, region
        As for :class:`Objective`.
    a, b
        The pair.
    """

    kind = "pair"
    slope_steers = True

    def __init__(self, palm: Palm, enc: Enclosure, region: Region, a: float = 0.0,
                 b: float = 0.0):
        super().__init__(palm, enc, region)
        self.a, self.b = arb(float(a)), arb(float(b))
        self.af, self.bf = float(a), float(b)

    def _upper(self, bx: BoxTerms) -> float:
        eup, r, cx, gS, Xg = self._norm_terms(bx)
        e, N = bx.e, self.N
        best = round_up(eup - self.a * r - self.b)
        ebox = sum((ipow(v, 2) for v in e), arb(0)).sqrt()
        rbox = sum((ipow(v, 2) for v in Xg), arb(0)).sqrt()
        if bx.dmv > 0:
            rbox = raise_floor(rbox, arb(bx.dmv))
        if ebox > 0 and rbox > 0:
            hc = (sum((v * v for v in bx.ec), arb(0)).sqrt()
                  - self.a * sum((v * v for v in cx), arb(0)).sqrt() - self.b)
            grads = [bx.ds[j] / ebox - self.a * gS[j] / rbox for j in range(N)]
            mv = self._mv(hc, grads, bx.dx, bx.c, bx.lo, bx.hi, bx.cut)
            if mv.is_finite():
                best = min(best, round_up(mv))
        if self.slopes and best > 0 and self._slope_due():  # certification asks for <= 0
            best = self._slope_won(best, self._slope_pair(bx, r), 0.0)
        return best

    def _slope_pair(self, bx: BoxTerms, r) -> float:
        """``||e|| - a ||xbar|| - b <= sigma ||x_P|| + tau - a ||xbar|| - b`` (see
        :meth:`_slope_terms`), with ``||x_P|| <= ||xbar||``: at most ``(sigma - a) ||xbar|| +
        tau - b`` over ``||xbar||`` in ``[r, ||xbar||_up]``, and at most ``sigma ||x_P||_up +
        tau - a r - b``; and the vertex form's ``max_v G_v - a omega^T v - b``."""
        rl = max(round_down(r), 0.0)
        sigma, tau, _, pn, vf = self._slope_terms(bx, rl)
        if not (math.isfinite(sigma) and math.isfinite(tau)):
            return math.inf
        s, t = arb(sigma), arb(tau)
        ru = round_up(self._norm_up(bx.X))
        d = s - self.a
        lin = d * arb(rl) if d < 0 else d * arb(ru)
        out = min(round_up(lin + t - self.b),
                  round_up(s * arb(pn) + t - self.a * arb(rl) - self.b))
        if out > 0:
            vx = self._vertex(bx, vf)
            if vx is not None:
                out = min(out, vertex_excess(*vx, self.af, self.bf))
        return out

    def value(self, x: np.ndarray) -> float:
        ne = float(np.linalg.norm(self.palm.error(self.slab, x)))
        nx = float(np.linalg.norm(x))
        return ne - self.af * nx - self.bf

    def values(self, xs: np.ndarray) -> np.ndarray:
        e = np.linalg.norm(self.palm.error(self.slab, xs), axis=1)
        r = np.linalg.norm(xs, axis=1)
        return e - self.af * r - self.bf

    def _exact_lower(self, xs: list, ne) -> float:
        nx = self._exact_norm(xs)
        return round_down(ne - self.a * nx - self.b)
