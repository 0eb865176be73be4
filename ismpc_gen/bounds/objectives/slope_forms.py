"""The slope forms of the sups of :mod:`ismpc_gen.bounds.objectives` (``enclosures =
"slopes"``): the slope of e about the slab's operating point charged to the coordinates where
it vanishes, the vertex form, and their budget on one sup."""

from __future__ import annotations

import math
from typing import TYPE_CHECKING

import numpy as np
from flint import arb, ctx

from ..enclosure import round_down, round_up
from ..slopes import spectral_up, unit_below, vertex_form, vertex_ratio

if TYPE_CHECKING:
    from .base import BoxTerms

#: the slope forms' budget on one sup (see Objective._slope_due): the initial credit, its decay
#: per try and the period of the tries once the credit is spent
SLOPE_CREDIT, SLOPE_DECAY, SLOPE_PROBE = 8.0, 0.97, 16
#: a slope bound counts as a win when it settles the box or lowers its bound by this fraction
SLOPE_GAIN = 0.25


def _mid_rad(x) -> tuple[float, float]:
    """Floats ``(m, r)`` with the ball x inside ``[m - r, m + r]`` (inf when not finite)."""
    if not x.is_finite():
        return math.inf, math.inf
    m = float(x.mid())
    if ctx.prec != 53:          # a mid of more bits than a double: round outward
        return m, math.nextafter(max(round_up(x) - m, m - round_down(x), 0.0), math.inf)
    # the ball is exactly [mid - rad, mid + rad]: mid a 53-bit float, rad a 30-bit magnitude
    # (both exact as doubles); the slack covers a mid outside the normal range of doubles
    return m, float(x.rad()) * (1.0 + 2.0 ** -40) + 1e-300


class SlopeForms:
    """The slope forms of an :class:`~.base.Objective` on one box (axis-aligned slabs, see
    :mod:`ismpc_gen.bounds.slopes`): the slope of e about the operating point, the vertex form,
    the ratio's bound from them, and the budget that decides when to try them."""

    def _slope_due(self) -> bool:
        """Whether to try the slope forms on this box: while they pay (their credit, +1 per
        win of :meth:`_slope_won`, decays by SLOPE_DECAY per try, is above 1/2), and on every
        SLOPE_PROBE-th box otherwise (a sup where only the classic forms work pays for the
        slope forms rarely; deterministic: a function of the sequence of boxes)."""
        return self._credit > 0.5 or self.boxes % SLOPE_PROBE == 0

    def _slope_won(self, classic: float, slope: float, level: float | None) -> float:
        """min(classic, slope), counting a win when the slope forms settle the box (reach
        ``level``: the probe or the target) or lower its bound by SLOPE_GAIN of it. The guide
        of the bisections stays the classic bound; for a pair's certification
        (``slope_steers``) the slope bound when it removes at least half of the box's excess
        over the target (the vertex form does the work there: measured on the tank cascade,
        170 bisections instead of more than 3000; steering a ratio sup by the slope bound made
        one of pendulum_paper's 6 times longer)."""
        won = slope < classic and ((level is not None and slope <= level)
                                   or classic - slope >= SLOPE_GAIN * abs(classic))
        self._credit = SLOPE_DECAY * self._credit + (1.0 if won else 0.0)
        self.slope_tries += 1
        self.slope_wins += won
        self.guide = classic
        if self.slope_steers and level is not None and \
                slope - level <= 0.5 * (classic - level):
            self.guide = min(classic, slope)
        return min(classic, slope)

    def _slope_terms(self, bx: BoxTerms, r: float) -> tuple:
        """The slope form of e on the box about the operating point p (see :mod:`.slopes`):
        ``(sigma, tau, q, pn, vf)`` with ``||e(x)|| <= sigma ||x_P|| + tau`` for every x of the
        box (P the coordinates where ``p_j = 0``, Q the others), ``q`` a lower bound of
        ``||x_Q||`` and ``pn`` an upper bound of ``||x_P||`` on the box, and ``vf`` the
        slope as floats for the vertex form (``(smid, srad, emid, erad)``, or None).

        ``r`` is a lower bound of ``||xbar||`` on the box: the slope of each product is
        charged to a coordinate of P (weight 1) rather than of Q (weight ``max |x_j - p_j| /
        r``) when that makes it narrower. On the origin slab ``e(0) = 0`` (Assumption 2.1, as
        for the hull bound; checked by the stage). Computed once per box."""
        if bx.slope is not None:
            return bx.slope
        n, N, P, Q = self.n, self.N, self._P, self._Q
        xs = bx.xs
        w = [1.0] * N
        for j in Q:
            d = max(abs(float(bx.lo[j]) - self._p[j]), abs(float(bx.hi[j]) - self._p[j]))
            w[j] = d / r if r > 0 else 1e6
        res = self.enc.slope.slopes(xs, self._pc, w)
        origin = self.slab.contains_origin
        mags = np.zeros((n, len(P)))
        smid, srad = np.zeros((n, N)), np.zeros((n, N))
        emid, erad = np.zeros(n), np.zeros(n)
        tau2 = arb(0)
        finite = True
        for k in range(n):
            fc, sk, _ = res[k]
            row = self.Ab[k]
            ep = fc - self.C[k]
            for j in Q:
                ep = ep - row[j] * self._pc[j]
            if origin and ep.contains(0):
                ep = arb(0)
            emid[k], erad[k] = _mid_rad(ep)
            t = ep
            for j in range(N):
                g = sk.get(j, arb(0)) - row[j]
                smid[k, j], srad[k, j] = _mid_rad(g)
                if j in self._Qset:
                    t = t + g * (xs[j] - self._pc[j])
            if not t.is_finite():
                finite = False
                break
            tau2 = tau2 + t.abs_upper() ** 2
        if not finite or not (np.all(np.isfinite(smid)) and np.all(np.isfinite(srad))):
            bx.slope = (math.inf, math.inf, 0.0, math.inf, None)
            return bx.slope
        if P:
            mags = np.abs(smid[:, P]) + srad[:, P]
            mags = np.nextafter(mags, math.inf)
        sigma = spectral_up(mags)
        tau = round_up(tau2.sqrt())
        q = round_down(self._norm_low([xs[j] for j in Q])) if Q else 0.0
        pn = round_up(self._norm_up([xs[j] for j in P])) if P else 0.0
        bx.slope = (sigma, tau, q, pn, (smid, srad, emid, erad))
        return bx.slope

    def _vertex(self, bx: BoxTerms, vf):
        """The vertex form on the box (:func:`.slopes.vertex_form`), omega along the box's
        centre: ``(G, L)`` per vertex, or None."""
        if vf is None:
            return None
        om = unit_below((bx.lo + bx.hi) / 2)
        if om is None:
            return None
        smid, srad, emid, erad = vf
        return vertex_form(smid, srad, emid, erad, self._pa, bx.lo, bx.hi, om)

    def _slope_ratio(self, bx: BoxTerms, r: float, level: float | None = None) -> float:
        """An upper bound of ``||e|| / ||xbar||`` on the box from :meth:`_slope_terms`: the
        smallest of ``sigma + tau / r``, ``(sigma ||x_P||_up + tau) / r``, (Cauchy-Schwarz
        over ``||xbar||^2 = ||x_P||^2 + ||x_Q||^2``) ``sqrt(sigma^2 + (tau / q)^2)`` and, on a
        box away from 0, the vertex form's ``max_v G_v / omega^T v``."""
        sigma, tau, q, pn, vf = self._slope_terms(bx, r)
        if not (math.isfinite(sigma) and math.isfinite(tau)):
            return math.inf
        if tau == 0.0:
            out = sigma
        else:
            out = math.inf
            s, t = arb(sigma), arb(tau)
            if r > 0:
                out = min(round_up(s + t / arb(r)), round_up((s * arb(pn) + t) / arb(r)))
            if q > 0:
                out = min(out, round_up((s * s + (t / arb(q)) ** 2).sqrt()))
        if r > 0 and not (level is not None and out <= level):
            vx = self._vertex(bx, vf)
            if vx is not None:
                out = min(out, vertex_ratio(*vx))
        return out
