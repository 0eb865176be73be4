"""The sups to bracket on one slab, enclosed from above on boxes (ball arithmetic)."""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
from flint import arb, ctx

from ..model import Palm
from .enclosure import Enclosure, ball, ipow, raise_floor, round_down, round_up
from .geometry import Region, dist_low_bound, hyper_point, inert_coordinates, shrink_box
from .records import DEFAULT_ENCLOSURES
from .slopes import spectral_up, unit_below, vertex_excess, vertex_form, vertex_ratio

#: the slope forms' budget on one sup (see Objective._slope_due): the initial credit, its decay
#: per try and the period of the tries once the credit is spent
SLOPE_CREDIT, SLOPE_DECAY, SLOPE_PROBE = 8.0, 0.97, 16
#: a slope bound counts as a win when it settles the box or lowers its bound by this fraction
SLOPE_GAIN = 0.25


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


class Objective:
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



class SlabErrorRatio(SlabCoordinates, ErrorRatio):
    """:class:`ErrorRatio` in slab coordinates."""


class SlabErrorNorm(SlabCoordinates, ErrorNorm):
    """:class:`ErrorNorm` in slab coordinates."""


class SlabPairExcess(SlabCoordinates, PairExcess):
    """:class:`PairExcess` in slab coordinates."""


#: kind -> (the class over xbar, the class in slab coordinates)
OBJECTIVES: dict[str, tuple[type, type]] = {
    "ratio": (ErrorRatio, SlabErrorRatio),
    "abs": (ErrorNorm, SlabErrorNorm),
    "pair": (PairExcess, SlabPairExcess),
}


def make_objective(palm: Palm, enc: Enclosure, region: Region, kind: str, a: float = 0.0,
                   b: float = 0.0, enclosures: str = DEFAULT_ENCLOSURES) -> Objective:
    """The objective of one sup (``kind`` "ratio", "abs" or "pair", the latter with its pair
    (a, b)): in slab coordinates for a theta with several non-zero entries, else in xbar.
    ``enclosures`` "slopes" adds the slope and vertex forms (axis-aligned slabs; see
    :data:`~.records.ENCLOSURES`)."""
    mixed = int(np.count_nonzero(np.asarray(region.slab.theta, dtype=float))) > 1
    cls = OBJECTIVES[kind][1 if mixed else 0]
    obj = cls(palm, enc, region, a, b) if kind == "pair" else cls(palm, enc, region)
    obj.slopes = enclosures == "slopes" and not obj.mixed
    return obj
