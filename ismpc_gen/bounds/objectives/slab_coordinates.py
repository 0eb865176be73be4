"""A sup of :mod:`ismpc_gen.bounds.objectives` in slab coordinates, for a theta with several
non-zero entries: the branch and bound over y, the slab a side of the y-box."""

from __future__ import annotations

import numpy as np
from flint import arb

from ...model import Palm
from ..enclosure import Enclosure, ball, round_down, round_up
from ..geometry import Region, dist_low_bound, inert_coordinates, shrink_box
from .base import Objective


class SlabCoordinates(Objective):
    """A sup in slab coordinates (:class:`SlabFrame`), for a theta with several non-zero
    entries: the branch and bound runs over y, the slab is a side of the y-box and the box
    bound on xbar_k the one cut. Values and lower bounds stay in xbar (``to_x``). Combined
    with a sup class (``SlabErrorRatio`` = ``SlabCoordinates`` + ``ErrorRatio``, ...).
    """

    def __init__(self, palm: Palm, enc: Enclosure, region: Region, *pair: float):
        super().__init__(palm, enc, region, *pair)
        fr = enc.frame(self.thf)
        self.fr, self.frame = fr, True
        self.xthf, self.xtheta, self.xsig = self.thf, self.theta, self.sig
        n, N, k = self.n, self.N, fr.k
        self.Ae = [[sum((self.Ab[r][i] * fr.T[i][j] for i in range(N)), arb(0))
                    for j in range(N)] for r in range(n)]
        p = fr.th[k] * arb(float(region.lo[k]))
        q = fr.th[k] * arb(float(region.hi[k]))
        # the cut's interval rounded outward (a superset of box ∩ slab: pruning and the sups)
        # and inward (points and boxes certainly in box ∩ slab)
        self.sig = (min(round_down(p), round_down(q)), max(round_up(p), round_up(q)))
        self.sig_in = (max(round_up(p) if p < q else round_up(q), self.sig[0]),
                       min(round_down(q) if p < q else round_down(p), self.sig[1]))
        self.thf = fr.cut
        self.thl = [float(t) for t in fr.cut]
        self.theta = [arb(float(t)) for t in fr.cut]
        self.mixed = True
        self._xk = ball(float(region.lo[k]), float(region.hi[k]))

    def root(self) -> tuple[np.ndarray, np.ndarray]:
        reg, k = self.region, self.fr.k
        lo, hi = reg.lo.copy(), reg.hi.copy()
        s = 0
        for t, a, b in zip(self.xtheta, reg.lo, reg.hi):
            s = s + t * ball(float(a), float(b))
        lo[k] = max(self.xsig[0], round_down(s))
        hi[k] = min(self.xsig[1], round_up(s))
        # a coordinate the slab does not involve and e does not depend on: every sup (of
        # ||e||, ||e||/||xbar||, ||e|| - a ||xbar|| - b with a >= 0) is attained where
        # |xbar_j| is smallest, so the root fixes it there (one dimension less)
        for j in inert_coordinates(self.palm, self.slab):
            lo[j] = hi[j] = min(max(0.0, lo[j]), hi[j])
        box = shrink_box(self.theta, self.thf, self.sig, lo, hi)
        return box if box is not None else (lo, hi)

    def to_x(self, y: np.ndarray) -> np.ndarray:
        return self.fr.to_x(y)

    def _tapes(self, xs, cs):
        return self.fr.fj(xs), self.fr.f(cs)

    def _xbox(self, xs, clip: bool = True):
        X = self.fr.xbox(xs)
        if clip:    # on box ∩ cut, xbar_k is within the region's side: its ball is clipped
            k = self.fr.k
            try:
                X[k] = X[k].intersection(self._xk)
            except ValueError:
                pass
        return X

    def _xpoint(self, cs):
        return self.fr.xbox(cs)

    def _grad_sq(self, xs, X):
        M = self.fr.M
        return [sum((M[j][m] * xs[m] for m in range(self.N)), arb(0)) for j in range(self.N)]

    def dist_low(self, lo: np.ndarray, hi: np.ndarray, X=None) -> float:
        """||xbar|| on the y-box ∩ cut: xbar lies in the xbar-box of X and theta^T xbar in the
        box's side [lo_k, hi_k]."""
        if X is None:
            X = self._xbox([ball(a, b) for a, b in zip(lo, hi)])
        xl = np.array([round_down(v) for v in X])
        xh = np.array([round_up(v) for v in X])
        k = self.fr.k
        return dist_low_bound(xl, xh, self.xthf, self.xtheta, (float(lo[k]), float(hi[k])))
