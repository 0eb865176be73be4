"""The common part of the sups of :mod:`ismpc_gen.bounds.objectives`: the terms every
enclosure of a sup on one box starts from (:class:`BoxTerms`), and :class:`Objective`: the
geometry of box ∩ slab, the mean-value forms (their linear part over box ∩ slab by LP
duality), e and its Jacobian in ball arithmetic, and the hooks of the coordinate frame."""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
from flint import arb

from ...model import Palm
from ..enclosure import Enclosure, ball, round_down, round_up
from ..geometry import Region, dist_low_bound, hyper_point, shrink_box
from .slope_forms import SLOPE_CREDIT, SlopeForms


@dataclass(eq=False)
class BoxTerms:
    """What every enclosure of a sup on one branch-and-bound box starts from (ball arithmetic).

    ``xs`` the box as balls; ``cut`` whether the box only meets the slab (mixed theta);
    ``c``/``cs`` the centre of the mean-value forms (floats/balls), ``inside`` whether it is
    certainly in box ∩ slab; ``X`` xbar over the box; ``dlow``/``dmv`` lower bounds of ||xbar||
    on box ∩ slab and on the mean-value segments; ``vals`` f and its Jacobian on the box;
    ``ec`` e at the centre; ``e`` e along the segments; ``eup`` an upper bound of ||e|| on
    box ∩ slab; ``dx`` the box minus the centre; ``ds`` half the gradient of ||e||^2.
    """

    lo: np.ndarray
    hi: np.ndarray
    xs: list
    cut: bool
    c: np.ndarray
    inside: bool
    X: list
    dlow: float
    dmv: float
    cs: list
    vals: list
    ec: list
    e: list
    eup: object
    dx: list
    ds: list
    slope: tuple | None = None      # the slope form (Objective._slope_terms), once computed


class Objective(SlopeForms):
    """One sup to bracket on one slab, over xbar: the common part of the three sups.

    A subclass per sup, named after its function of xbar: :class:`ErrorRatio`
    (``||e|| / ||xbar||``), :class:`ErrorNorm` (``||e||``) and :class:`PairExcess`
    (``||e|| - a ||xbar|| - b``); :class:`SlabCoordinates` runs them in slab coordinates (a
    theta with several non-zero entries, see :func:`make_objective`). ``kind`` names the sup
    for the IPOPT maximiser and the cache ("ratio", "abs", "pair").

    ``upper(lo, hi)`` encloses the sup over a box from above; ``value(x)`` is the float value at
    a point; ``exact_lower(x)`` is a certified lower bound of the value at a point.

    Parameters
    ----------
    palm
        The PALM.
    enc
        Its enclosures of f and the Jacobian (shared by every slab).
    region
        The slab and the bounding box of slab ∩ box.
    """

    kind = ""
    slope_steers = False      # may the slope bound guide the bisections (see _slope_won)?
    uses_norm = True          # does the sup involve ||xbar|| (lower bounds of it are needed)?
    af = bf = 0.0             # (a, b) of ||e|| - a ||xbar|| - b, floats (PairExcess)

    def __init__(self, palm: Palm, enc: Enclosure, region: Region):
        self.palm, self.enc, self.region = palm, enc, region
        slab = region.slab
        self.slab = slab
        self.n, self.N = palm.n, palm.N
        self.Ab = [[arb(float(v)) for v in row] for row in slab.Abar]
        self.Ae = self.Ab           # [A B] in the objective's coordinates
        self.frame = False          # slab coordinates (see SlabCoordinates)
        self.C = [arb(float(v)) for v in slab.C]
        self.origin = False         # ErrorRatio on the origin slab: the hull bound applies
        self.theta = [arb(float(t)) for t in slab.theta]
        self.thf = np.asarray(slab.theta, dtype=float)
        self.thl = [float(t) for t in self.thf]
        self.sig = (slab.lower, slab.upper)
        self.sig_in = self.sig      # an inner interval: "certainly in the set" tests use it
        # a slab cut by more than one coordinate: the box of a branch-and-bound node is no
        # longer inside the slab, so nodes are shrunk to box ∩ slab and ||xbar|| is bounded
        # below on box ∩ slab (an axis-aligned slab is a box: nothing to do)
        self.mixed = int(np.count_nonzero(self.thf)) > 1
        self.influence: np.ndarray | None = None   # mixed: |d objective / dx_j| * width_j
        self.monotone: list[int] | None = None   # axis slab: sign of d objective / dx_j on the
        #                                          last box (+1 >= 0, -1 <= 0, 0 unknown)
        self.probe: float | None = None   # ratio: a level t to try ||e||^2 <= t^2 ||x||^2
        self.guide: float | None = None   # the last box's classic bound (guides bisections)
        self._credit = SLOPE_CREDIT       # see _slope_due
        self.slope_tries = self.slope_wins = 0
        self.boxes = 0
        # the slope forms (axis-aligned slab, see :mod:`.slopes`; set by make_objective):
        # slopes of e about the operating point p (e(p) = 0 up to rounding), charged to the
        # coordinates where p_j = 0
        self.slopes = False
        op = np.asarray(slab.operating_point, dtype=float)
        self._p = [float(v) for v in op]
        self._pc = [arb(v) for v in self._p]
        self._pa = op
        self._P = [j for j in range(self.N) if self._p[j] == 0.0]
        self._Q = [j for j in range(self.N) if self._p[j] != 0.0]
        self._Qset = frozenset(self._Q)
        # absolute tolerance: rounding-level values (e.g. a PALM that is exact on the slab)
        big = np.maximum(np.abs(region.lo), np.abs(region.hi))
        amat = float(np.linalg.norm(slab.Abar)) + 1.0
        self.atol = 1e-10 * self._atol_scale(amat, big)

    def _atol_scale(self, amat: float, big: np.ndarray) -> float:
        """The magnitude of the objective's values (for the absolute tolerance)."""
        return amat * float(np.linalg.norm(big)) + float(np.linalg.norm(self.slab.C))

    # ---- geometry of box ∩ slab (mixed theta only)
    def _in_slab(self, x: np.ndarray) -> bool:
        """Is the point x in the slab, certainly (ball arithmetic)?"""
        s = 0
        for t, v in zip(self.theta, x):
            s = s + t * arb(float(v))
        return bool(s >= self.sig_in[0] and s <= self.sig_in[1])

    def shrink(self, lo: np.ndarray, hi: np.ndarray):
        """An outer box of box ∩ slab, ``(lo, hi)`` (outward rounded), or None when empty."""
        if not self.mixed:
            return lo, hi
        return shrink_box(self.theta, self.thf, self.sig, lo, hi)

    def dist_low(self, lo: np.ndarray, hi: np.ndarray, xs=None) -> float:
        """A certified lower bound of ||xbar|| on box ∩ slab (0 when the box's own bound, the
        distance from 0 to the box, is as good); see :func:`dist_low_bound`."""
        return dist_low_bound(lo, hi, self.thf, self.theta, self.sig)

    def centre(self, lo: np.ndarray, hi: np.ndarray) -> tuple[np.ndarray, bool]:
        """A point of box ∩ slab near the box centre and True, or the centre and False.

        The projection of the centre onto the hyperplane through the middle of the part of
        [sigma_lo, sigma_hi] the box reaches, checked in ball arithmetic.
        """
        c = (lo + hi) / 2
        if not self.mixed or self._in_slab(c):
            return c, True
        tl = float(np.sum(np.minimum(self.thf * lo, self.thf * hi)))
        th = float(np.sum(np.maximum(self.thf * lo, self.thf * hi)))
        a, b = max(self.sig_in[0], tl), min(self.sig_in[1], th)
        if a > b:
            return c, False
        x, _ = hyper_point(c, lo, hi, self.thf, 0.5 * (a + b))
        if np.all(x >= lo) and np.all(x <= hi) and self._in_slab(x):
            return x, True
        return c, False

    def cut_frame(self, lo: np.ndarray, hi: np.ndarray, c: np.ndarray) -> tuple:
        """What :meth:`lin_sup` needs of a box and a centre c: the ranges ``[a_j, b_j]`` of
        ``d_j = x_j - c_j``, ``w_j = max |d_j|``, the range ``[ls, hs]`` of ``theta^T d`` on the
        slab, and the magnitude of the slab terms (for the rounding-error bound)."""
        th = self.thl
        N = len(th)
        a = [float(lo[j]) - float(c[j]) for j in range(N)]
        b = [float(hi[j]) - float(c[j]) for j in range(N)]
        w = [max(abs(a[j]), abs(b[j])) for j in range(N)]
        tcs = [th[j] * float(c[j]) for j in range(N)]
        tc = sum(tcs)
        mag = abs(self.sig[0]) + abs(self.sig[1]) + abs(tc) + sum(abs(v) for v in tcs)
        return a, b, w, self.sig[0] - tc, self.sig[1] - tc, mag

    def lin_sup(self, m: Sequence[float], r: Sequence[float], frame: tuple) -> float:
        """A certified upper bound of ``sup sum_j (m_j d_j + r_j |d_j|)``, ``d = x - c``, over x
        in box ∩ slab (``frame`` from :meth:`cut_frame`): the linear part by LP duality, the
        ``r`` part over the box.

        For any lam, ``m^T d <= sum_j max_{d_j} (m_j - lam theta_j) d_j + lam (sigma -
        theta^T c)`` on the slab, sigma = sigma_hi for lam >= 0 and sigma_lo for lam < 0. The
        dual is convex and piecewise linear with kinks at 0 and m_j / theta_j; lam = 0 (the box
        bound) when the box maximiser lies in the slab, else the best kink. Evaluated in floats
        and rounded up by an a-priori bound on the rounding error (each of the O(N) operations
        errs by at most 2^-53 times the magnitude ``mag`` of the terms it combines).
        """
        a, b, w, ls, hs, smag = frame
        th = self.thl
        N = len(m)

        def dual(lam: float) -> float:
            tot = lam * (hs if lam >= 0 else ls)
            for j in range(N):
                g = m[j] - lam * th[j]
                ga, gb = g * a[j], g * b[j]
                tot += ga if ga > gb else gb
            return tot

        t0 = 0.0
        for j in range(N):
            t0 += th[j] * (b[j] if m[j] > 0 else a[j])
        lam = 0.0
        val = dual(0.0)
        if not ls <= t0 <= hs:
            for j in range(N):
                if th[j] != 0:
                    k = m[j] / th[j]
                    v = dual(k)
                    if v < val:
                        val, lam = v, k
        mag = abs(lam) * smag
        for j in range(N):
            val += r[j] * w[j]
            mag += (abs(m[j]) + abs(lam * th[j]) + r[j]) * w[j]
        if not (math.isfinite(val) and math.isfinite(mag)):
            return math.inf
        return val + 8 * (N + 4) * 2.0 ** -53 * mag + 1e-300

    def _mv(self, base, grads, dx, c, lo, hi, cut: bool):
        """The mean-value form ``base + sum_j grads_j dx_j`` (balls) on the box; on a box that
        only meets the slab, its sup over box ∩ slab: with ``grads_j`` in ``m_j +- r_j``,
        ``base + sup_{box ∩ slab} m^T (x - c) + sum_j r_j |x_j - c_j|``, so that the part of
        the box outside the slab costs only second order (returned as a point ball).
        """
        if not cut:
            if self.mixed:
                self.influence = np.array(
                    [round_up(gj.abs_upper()) * float(h - l) if gj.is_finite() else math.inf
                     for gj, l, h in zip(grads, lo, hi)], dtype=float)
            else:
                self.monotone = [0 if not gj.is_finite() else 1 if round_down(gj) >= 0
                                 else -1 if round_up(gj) <= 0 else 0 for gj in grads]
            mv = base
            for gj, d in zip(grads, dx):
                mv = mv + gj * d
            return mv
        if not (base.is_finite() and all(gj.is_finite() for gj in grads)):
            self.influence = np.full(len(grads), math.inf)
            return arb.nan()
        m, r, infl = [], [], []
        for gj, l, h in zip(grads, lo, hi):
            gu, gd = round_up(gj), round_down(gj)
            mj = float(gj.mid())
            m.append(mj)
            r.append(math.nextafter(max(gu - mj, mj - gd, 0.0), math.inf))
            infl.append(max(abs(gu), abs(gd)) * float(h - l))
        self.influence = np.array(infl, dtype=float)
        return arb(math.nextafter(round_up(base) + self.lin_sup(m, r, self._frame), math.inf))

    # ---- ball arithmetic on a box
    def _e(self, xs, vals, cs, fc, cut=None):
        """e on the box (mean-value form ∩ natural form), e at the centre, J_e on the box, and
        e on box ∩ slab.

        ``cut`` (a :meth:`cut_frame`) for a box that only meets the slab: e on box ∩ slab is
        then the mean-value form taken over box ∩ slab (its linear part by :meth:`lin_sup`),
        its range there up to second order; valid at the points of box ∩ slab only.
        """
        n, N, Ab, C = self.n, self.N, self.Ae, self.C
        out, ecs, jes, out_set = [], [], [], []
        for k in range(n):
            row = Ab[k]
            nat = vals[k] - C[k]
            ec = fc[k] - C[k]
            mv = 0
            jrow = []
            for j in range(N):
                nat = nat - row[j] * xs[j]
                ec = ec - row[j] * cs[j]
                jkj = vals[n + k * N + j] - row[j]
                jrow.append(jkj)
                mv = mv + jkj * (xs[j] - cs[j])
            mv = ec + mv
            ecs.append(ec)
            jes.append(jrow)
            ek = mv if mv.is_finite() else nat
            if nat.is_finite() and mv.is_finite():
                try:
                    ek = mv.intersection(nat)
                except ValueError:  # pragma: no cover - both enclose the true range
                    pass
            out.append(ek)
            if cut is None:
                continue
            if ek.is_finite() and ec.is_finite():
                m, r = [], []
                for g in jrow:
                    gu, gd = round_up(g), round_down(g)
                    mj = float(g.mid())
                    m.append(mj)
                    r.append(math.nextafter(max(gu - mj, mj - gd, 0.0), math.inf))
                if not (any(m) or any(r)):      # e_k is affine with the PALM's slope
                    up = dn = 0.0
                else:
                    up = self.lin_sup(m, r, cut)
                    dn = self.lin_sup([-v for v in m], r, cut)
                if math.isfinite(up) and math.isfinite(dn):
                    a = math.nextafter(round_down(ec) - dn, -math.inf)
                    b = math.nextafter(round_up(ec) + up, math.inf)
                    try:
                        ek = ek.intersection(ball(a, max(a, b)))
                    except ValueError:  # pragma: no cover - both enclose e on box ∩ slab
                        pass
            out_set.append(ek)
        return out, ecs, jes, (out if cut is None else out_set)

    def _norm_up(self, vec):
        s = 0
        for v in vec:
            s = s + v.abs_upper() ** 2
        return s.sqrt()

    def _norm_low(self, xs):
        s = 0
        for v in xs:
            s = s + v.abs_lower() ** 2
        return s.sqrt()

    def _hull_ratio(self, lo, hi, vals=None):
        """sup over hull(box u {0}) of ||J(z) - Abar||_2 (Frobenius / sqrt(norm1 norminf))."""
        n, N = self.n, self.N
        if vals is None:
            hl, hh = np.minimum(lo, 0.0), np.maximum(hi, 0.0)
            vals = self.enc.fj([ball(a, b) for a, b in zip(hl, hh)])
        ent = [[(vals[n + k * N + j] - self.Ab[k][j]).abs_upper() for j in range(N)]
               for k in range(n)]
        fro = 0
        for row in ent:
            for v in row:
                fro = fro + v ** 2
        fro = fro.sqrt()
        n1 = max((sum(ent[k][j] for k in range(n)) for j in range(N)), key=round_up)
        ninf = max((sum(row) for row in ent), key=round_up)
        alt = (n1 * ninf).sqrt()
        return min(round_up(fro), round_up(alt))

    # ---- hooks of the coordinate frame (slab coordinates override them, see SlabCoordinates)
    def root(self) -> tuple[np.ndarray, np.ndarray]:
        """The branch-and-bound root box, in the objective's coordinates."""
        return self.region.lo.copy(), self.region.hi.copy()

    def to_x(self, y: np.ndarray) -> np.ndarray:
        """xbar of a point in the objective's coordinates."""
        return y

    def _tapes(self, xs, cs):
        return self.enc.fj(xs), self.enc.f(cs)

    def _xbox(self, xs, clip: bool = True):
        """Balls of xbar over the box; ``clip``: over its part in box ∩ slab only."""
        return xs

    def _xpoint(self, cs):
        """xbar at a point (balls)."""
        return cs

    def _grad_sq(self, xs, X):
        """Half the gradient of ||xbar||^2 over the box."""
        return X

    def upper(self, lo: np.ndarray, hi: np.ndarray) -> float:
        """An upper bound of the objective on the box [lo, hi] (-inf when outside the slab).

        The minimum of the natural bound (||e||_up and ||xbar||_low decoupled) and a mean-value
        form of the objective itself (||e||^2, ||e||^2/||xbar||^2 or ||e|| - a||xbar|| - b),
        whose overestimation shrinks quadratically with the box.
        """
        self.boxes += 1
        self.influence = None
        self.monotone = None
        self.guide = None
        bx = self.box_terms(lo, hi)
        if bx is None:
            self.guide = -math.inf
            return -math.inf
        u = self._upper(bx)
        if self.guide is None:
            self.guide = u
        return u

    def _upper(self, bx: BoxTerms) -> float:
        raise NotImplementedError

    def box_terms(self, lo: np.ndarray, hi: np.ndarray) -> BoxTerms | None:
        """The :class:`BoxTerms` of the box [lo, hi], or None when it misses the slab."""
        xs = [ball(a, b) for a, b in zip(lo, hi)]
        s = 0
        for t, x in zip(self.theta, xs):
            s = s + t * x
        if s < self.sig[0] or s > self.sig[1]:
            return None
        # a box that only meets the slab (mixed theta): ||xbar|| is bounded below on box ∩
        # slab, and the mean-value forms that divide by ||xbar|| expand around a point of box ∩
        # slab, so that the segments they integrate along stay in box ∩ slab
        cut = self.mixed and not (s >= self.sig_in[0] and s <= self.sig_in[1])
        dlow = dmv = 0.0        # lower bounds of ||xbar||: on box ∩ slab; on the MV segments
        c = (lo + hi) / 2
        inside = not cut        # is c (certainly) in box ∩ slab?
        if cut:
            # expand around a point of box ∩ slab: the segments the mean-value forms integrate
            # along then stay in box ∩ slab (convex), where e's sharper enclosure holds
            c2, ok = self.centre(lo, hi)
            if ok:
                c, inside = c2, True
        X = self._xbox(xs)
        if self.uses_norm and (cut or self.frame):
            dlow = self.dist_low(lo, hi, X)
            if inside:
                dmv = dlow
        cs = [arb(float(v)) for v in c]
        vals, fc = self._tapes(xs, cs)
        self._frame = self.cut_frame(lo, hi, c) if cut else None
        e_box, ec, je, e_set = self._e(xs, vals, cs, fc, self._frame)
        # gradients are enclosed along the segments [c, x]: on box ∩ slab when c is in it
        e = e_set if inside else e_box
        n, N = self.n, self.N
        eup = self._norm_up(e_set)
        dx = [x - y for x, y in zip(xs, cs)]
        ds = []                 # d_j = sum_k (J - Abar)_kj e_k: half the gradient of ||e||^2
        for j in range(N):
            d = 0
            for k in range(n):
                d = d + je[k][j] * e[k]
            ds.append(d)
        return BoxTerms(lo, hi, xs, cut, c, inside, X, dlow, dmv, cs, vals, ec, e, eup, dx, ds)

    def _norm_mv(self, bx: BoxTerms) -> float:
        """sup ||e|| on box ∩ slab: ||e||_up and the mean-value form of ||e||^2 (on box ∩ slab
        for a box that only meets the slab)."""
        qc = sum((v * v for v in bx.ec), arb(0))
        mv = self._mv(qc, [2 * d for d in bx.ds], bx.dx, bx.c, bx.lo, bx.hi, bx.cut)
        best = round_up(bx.eup)
        if mv.is_finite():
            best = min(best, round_up(mv.nonnegative_part().sqrt()))
        return best

    def _norm_terms(self, bx: BoxTerms) -> tuple:
        """For the sups that involve ||xbar||: ``(eup, r, cx, gS, Xg)`` with ``eup`` an upper
        bound of ||e|| on box ∩ slab, ``r`` a lower bound of ||xbar|| there, ``cx`` xbar at the
        centre, ``gS`` half the gradient of ||xbar||^2 and ``Xg`` xbar along the segments."""
        eup = bx.eup
        if bx.cut:
            # a box that only meets the slab: sup ||e|| over box ∩ slab (mean-value form on
            # box ∩ slab) for the natural bounds, instead of ||e|| over the whole box
            best = self._norm_mv(bx)
            eup = arb(best) if math.isfinite(best) else eup
        r = self._norm_low(bx.X)
        if bx.dlow > round_down(r):
            r = arb(bx.dlow)
        cx = self._xpoint(bx.cs)
        gS = self._grad_sq(bx.xs, bx.X)
        Xg = bx.X if bx.inside else self._xbox(bx.xs, clip=False)    # xbar along the segments
        return eup, r, cx, gS, Xg

    def value(self, x: np.ndarray) -> float:
        """The float value at the point x."""
        raise NotImplementedError

    def values(self, xs: np.ndarray) -> np.ndarray:
        """Float values at many points (K, N)."""
        raise NotImplementedError

    def exact_lower(self, x: np.ndarray) -> float:
        """A certified lower bound of the objective at the point x (ball arithmetic)."""
        if not self.region.inside(x):
            return -math.inf
        xs = [arb(float(v)) for v in x]
        fx = self.enc.f(xs)
        e = []
        for k in range(self.n):
            v = fx[k] - self.C[k]
            for j in range(self.N):
                v = v - self.Ab[k][j] * xs[j]
            e.append(v)
        s = 0
        for v in e:
            s = s + v.abs_lower() ** 2
        return self._exact_lower(xs, s.sqrt())

    def _exact_lower(self, xs: list, ne) -> float:
        """The certified lower bound at a point from ``ne``, a ball below ||e|| there."""
        raise NotImplementedError

    @staticmethod
    def _exact_norm(xs: list):
        """||xbar|| at a point (a ball)."""
        s2 = 0
        for v in xs:
            s2 = s2 + v ** 2
        return s2.sqrt()
