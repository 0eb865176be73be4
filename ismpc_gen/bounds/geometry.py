"""Geometry of a slab: the bounding box of slab ∩ box, its shrinking, a certified lower bound
of ||xbar|| on it, projections onto a hyperplane, and the coordinates e does not depend on."""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass
from itertools import product

import numpy as np
import sympy as sp
from flint import arb

from ..errors import InputError
from ..model import Palm, Slab
from .enclosure import round_down, round_up
from .records import SEED


@dataclass(frozen=True, eq=False)
class Region:
    """Bounding box [lo, hi] of slab ∩ box, and the slab itself."""

    lo: np.ndarray
    hi: np.ndarray
    slab: Slab

    def inside(self, x: np.ndarray) -> bool:
        s = float(self.slab.theta @ x)
        return bool(all(a <= v <= b for a, v, b in zip(self.lo, x, self.hi))
                    and self.slab.lower - 1e-12 * (1 + abs(s)) <= s
                    <= self.slab.upper + 1e-12 * (1 + abs(s)))

    def vertices(self) -> np.ndarray:
        N = len(self.lo)
        if N <= 8:
            return np.array([np.where(np.array(bits) == 1, self.hi, self.lo)
                             for bits in product((0, 1), repeat=N)], dtype=float)
        rng = np.random.default_rng(SEED)
        bits = rng.integers(0, 2, size=(256, N))
        return np.where(bits == 1, self.hi, self.lo)


    def slab_points(self) -> np.ndarray:
        """For a slab cut by several coordinates: the vertices of box ∩ slab on the two slab
        faces (box edges through a face) and the point of each face nearest to 0 (where
        ||e|| / ||xbar|| often peaks); empty (0, N) for an axis-aligned slab."""
        th = np.asarray(self.slab.theta, dtype=float)
        N = len(self.lo)
        nz = np.flatnonzero(th)
        if len(nz) < 2:
            return np.zeros((0, N))
        pts = []
        for t in (self.slab.lower, self.slab.upper):
            pts.append(hyper_point(np.zeros(N), self.lo, self.hi, th, t)[0])
            for j in nz:
                others = [k for k in range(N) if k != j]
                combos = (product((0, 1), repeat=N - 1) if N <= 7 else
                          np.random.default_rng(SEED + 2).integers(0, 2, size=(64, N - 1)))
                for bits in combos:
                    x = np.empty(N)
                    for k, bit in zip(others, bits):
                        x[k] = self.hi[k] if bit else self.lo[k]
                    x[j] = (t - float(th[others] @ x[others])) / th[j]
                    if self.lo[j] <= x[j] <= self.hi[j]:
                        pts.append(x)
        return np.array(pts, dtype=float).reshape(-1, N)

    def face_centres(self) -> np.ndarray:
        """The 3^N grid {lo, mid, hi}^N: vertices, edge and face centres, the centre."""
        N = len(self.lo)
        axes = [(a, 0.5 * (a + b), b) for a, b in zip(self.lo, self.hi)]
        if N <= 6:
            return np.array(list(product(*axes)), dtype=float)
        rng = np.random.default_rng(SEED + 1)
        pick = rng.integers(0, 3, size=(729, N))
        return np.array([[axes[j][k] for j, k in enumerate(row)] for row in pick], dtype=float)


def slab_region(palm: Palm, slab: Slab) -> Region:
    """Bounding box of {xbar in box: sigma_lo <= theta^T xbar <= sigma_hi} (closed form); for a
    cell, of that slab on the box cut to the cell's added directions."""
    lo, hi = slab.box(palm.lower, palm.upper)
    theta = np.asarray(slab.theta, dtype=float)
    nz = np.flatnonzero(theta)
    if len(nz) == 1:
        j = nz[0]
        ends = sorted((slab.lower / theta[j], slab.upper / theta[j]))
        lo[j], hi[j] = max(lo[j], ends[0]), min(hi[j], ends[1])
    elif len(nz) > 1:
        box = shrink_box([arb(float(t)) for t in theta], theta, (slab.lower, slab.upper), lo, hi)
        if box is None:
            lo[0], hi[0] = 1.0, 0.0     # empty: reported below
        else:
            lo, hi = box
    if np.any(lo > hi):
        raise InputError(f"slab {slab.index} [{slab.lower}, {slab.upper}] does not meet the box",
                         field="partition.breakpoints", hint="Check the breakpoints and theta")
    return Region(lo, hi, slab)


def shrink_box(theta: Sequence, thf: np.ndarray, sig: tuple[float, float], lo: np.ndarray,
            hi: np.ndarray) -> tuple[np.ndarray, np.ndarray] | None:
    """The bounding box of box ∩ {sig[0] <= theta^T x <= sig[1]}, outward rounded; None when
    empty. For theta_j != 0, ``theta_j x_j`` lies in ``[sigma_lo - sum_{k!=j} max theta_k x_k,
    sigma_hi - sum_{k!=j} min theta_k x_k]`` (ball arithmetic); one pass is exact for one slab.
    ``theta`` holds the entries as balls, ``thf`` as floats."""
    sl, sh = arb(sig[0]), arb(sig[1])
    mins, maxs = [], []
    for t, tf, a, b in zip(theta, thf, lo, hi):
        p, q = t * arb(float(a)), t * arb(float(b))
        mins.append(p if tf >= 0 else q)
        maxs.append(q if tf >= 0 else p)
    smin, smax = sum(mins, arb(0)), sum(maxs, arb(0))
    if smax < sl or smin > sh:
        return None
    nlo, nhi = lo.copy(), hi.copy()
    for j, tf in enumerate(thf):
        if tf == 0:
            continue
        top = (sh - (smin - mins[j])) / theta[j]     # theta_j x_j <= sh - rest_min
        bot = (sl - (smax - maxs[j])) / theta[j]     # theta_j x_j >= sl - rest_max
        if tf < 0:
            top, bot = bot, top
        if bot.is_finite():
            nlo[j] = max(nlo[j], round_down(bot))
        if top.is_finite():
            nhi[j] = min(nhi[j], round_up(top))
        if nlo[j] > nhi[j]:
            return None
    return nlo, nhi


def dist_low_bound(lo: np.ndarray, hi: np.ndarray, thf: np.ndarray, theta: Sequence,
              sig: tuple[float, float]) -> float:
    """A certified lower bound of ||xbar|| on box ∩ slab (0 when the box's own bound, the
    distance from 0 to the box, is as good).

    Lagrange duality: for lam >= 0 (constraint theta^T x >= t = sigma_lo) or lam <= 0
    (theta^T x <= t = sigma_hi), ``g(lam) = 2 lam t + sum_j min_{x_j in [lo_j, hi_j]}
    (x_j^2 - 2 lam theta_j x_j) <= min ||x||^2`` on box ∩ slab. lam comes from the float
    projection of 0 (the optimum, so the bound is tight); g is evaluated in ball arithmetic,
    so any lam gives a sound bound.
    """
    x0 = np.clip(0.0, lo, hi)
    t0 = float(thf @ x0)
    sl, sh = sig
    if sl <= t0 <= sh:
        return 0.0
    t = sl if t0 < sl else sh
    _, lam = hyper_point(np.zeros_like(lo), lo, hi, thf, t)
    lam = max(lam, 0.0) if t0 < sl else min(lam, 0.0)
    if lam == 0.0 or not math.isfinite(lam):
        return 0.0
    la = arb(lam)
    g = 2 * la * arb(t)
    for th, a, b in zip(theta, lo, hi):
        c = la * th
        A, B = arb(float(a)), arb(float(b))
        if c < A:
            g = g + A * A - 2 * c * A
        elif c > B:
            g = g + B * B - 2 * c * B
        else:                       # the unconstrained minimum: below the box's minimum
            g = g - c * c
    d2 = round_down(g)
    return round_down(arb(d2).sqrt()) if d2 > 0 else 0.0


def hyper_point(c: np.ndarray, lo: np.ndarray, hi: np.ndarray, theta: np.ndarray,
                 t: float) -> tuple[np.ndarray, float]:
    """The projection of c onto box ∩ {theta^T x = t}: ``(clip(c + lam theta, lo, hi), lam)``.

    ``theta^T clip(c + lam theta)`` is nondecreasing and piecewise linear in lam, with kinks
    where a coordinate reaches a face; lam is solved on the piece that holds t (floats: the
    callers only use it as a good guess, never as a certificate). When the hyperplane misses
    the box, the nearest end.
    """
    nz = theta != 0
    bp = np.unique(np.concatenate([(lo[nz] - c[nz]) / theta[nz], (hi[nz] - c[nz]) / theta[nz]]))
    v = np.maximum.accumulate(np.clip(c[None, :] + bp[:, None] * theta[None, :], lo, hi) @ theta)
    if t <= v[0]:
        lam = float(bp[0])
    elif t >= v[-1]:
        lam = float(bp[-1])
    else:
        k = int(np.searchsorted(v, t))
        dv = v[k] - v[k - 1]
        lam = float(bp[k] if dv <= 0 else bp[k - 1] + (t - v[k - 1]) * (bp[k] - bp[k - 1]) / dv)
    return np.clip(c + lam * theta, lo, hi), lam



def inert_coordinates(palm: Palm, slab: Slab) -> list[int]:
    """The coordinates j with theta_j = 0 that e does not depend on: every df_k/dxbar_j is a
    number equal (exactly) to the slab's [A B]_kj. A decimal constant counts only when the
    double is its exact value (the ball evaluator keeps both, e.g. 0.3 and its double)."""
    out = []
    for j in range(palm.N):
        if float(slab.theta[j]) != 0:
            continue
        ok = True
        for k in range(palm.n):
            d = palm.jacobian[k, j]
            ab = sp.Rational(float(slab.Abar[k, j]))
            if not (d.is_Number and sp.Rational(d) == ab
                    and (not d.is_Float or sp.Rational(str(d)) == ab)):
                ok = False
                break
        if ok:
            out.append(j)
    return out
