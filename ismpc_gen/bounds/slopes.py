"""Interval slopes of f about a point, and the bounds built on them (ball arithmetic).

A slope of a function g about a point p over a box X is an interval vector S with: for every
x in X there is an s in S with ``g(x) - g(p) = s^T (x - p)`` (Krawczyk & Neumaier, "Interval
slopes for rational functions and associated centered forms", SIAM J. Numer. Anal. 22, 1985).
Unlike the mean-value form, the slope is not unique: ``a b - a_p b_p`` is ``(a - a_p) b +
a_p (b - b_p)`` or ``a (b - b_p) + (a - a_p) b_p``, so a product's slope can be charged to
either factor. :class:`SlopeTape` evaluates slopes forward along the expression tape, choosing
at each product the split whose slope has the smaller weighted width ``sum_j w_j rad(S_j)``:
the caller's weights say which coordinates a slope may be charged to cheaply.

Why it matters for the ratio ``||e|| / ||xbar||``: with p the slab's operating point (where
``e(p) = 0``) and P the coordinates where ``p_j = 0``, every x of the box satisfies
``e(x) = e(p) + S_P x_P + S_Q (x_Q - p_Q)``, so ``||e(x)|| <= ||S_P||_2 ||x_P|| + tau`` with
``tau`` the natural enclosure of the rest, and ``||x_P|| <= ||x||``:
``||e|| / ||xbar|| <= ||S_P||_2 + tau / ||xbar||_low`` (or, by Cauchy-Schwarz,
``sqrt(||S_P||^2 + (tau / ||x_Q||_low)^2)``). For a bilinear error such as the glucose model's
``(x - x0) g``, charged to g, ``||S_P||`` is ``max |x - x0|``: the sup itself, on the whole
slab, where the quotient of two enclosures (``max ||e|| / min ||xbar||``) is off by the ratio
of the box's ends. The matrix norm is enclosed by :func:`spectral_up` (Collatz-Wielandt).
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import numpy as np
import sympy as sp
from flint import arb

from .enclosure import _UNARY, ArbTape, _monotone, _rpow, ipow

_SQRT = _monotone("sqrt")
_U = 2.0 ** -53


def _deriv(kind, x):
    """The derivative of the unary function ``kind`` over the ball x (an enclosure)."""
    if kind is sp.sin:
        return _UNARY[sp.cos](x)
    if kind is sp.cos:
        return -_UNARY[sp.sin](x)
    if kind is sp.tan:
        return 1 + ipow(x.tan(), 2)
    if kind is sp.exp:
        return _UNARY[sp.exp](x)
    if kind is sp.log:
        return 1 / x
    if kind is sp.tanh:
        return 1 - ipow(_UNARY[sp.tanh](x), 2)
    if kind is sp.sinh:
        return _UNARY[sp.cosh](x)
    if kind is sp.cosh:
        return _UNARY[sp.sinh](x)
    if kind is sp.atan:
        return 1 / (1 + ipow(x, 2))
    if kind is sp.asin:
        return 1 / (1 - ipow(x, 2)).sqrt()
    if kind is sp.acos:
        return -1 / (1 - ipow(x, 2)).sqrt()
    if kind == "sqrt":
        return 1 / (2 * _SQRT(x))
    return arb.nan()        # pragma: no cover - every tape function is listed above


def _scale(S: dict, k) -> dict:
    return {j: k * v for j, v in S.items()}


def _add(A: dict, B: dict) -> dict:
    out = dict(A)
    for j, v in B.items():
        out[j] = out[j] + v if j in out else v
    return out


class SlopeTape(ArbTape):
    """The expression tape (see :class:`ArbTape`) evaluated as slopes about a point.

    ``slopes(xs, cs, w)`` returns, per output, ``(g(c), S, g(X))``: the value at the point
    ``cs`` (balls), the slope about it over the box ``xs`` as a dict ``{j: ball}`` (absent
    entries are exactly 0) and an enclosure of the output over the box (the natural one
    intersected with the slope form's).
    """

    def function(self, e, name):
        return self._slot(("f", _UNARY[type(e)], self.walk(e.args[0]), type(e)), e)

    def Pow(self, e):
        base, ex = e.args
        if ex == sp.Rational(1, 2):
            return self._slot(("f", _SQRT, self.walk(base), "sqrt"), e)
        if ex == sp.Rational(-1, 2):
            s = self._slot(("f", _SQRT, self.walk(base), "sqrt"), ("sqrt", e))
            return self._slot(("inv", s), e)
        return super().Pow(e)

    def _read(self) -> frozenset:
        """The slots whose enclosure over the box is read (products, functions, powers)."""
        out = set()
        for op in self.ops:
            if op[0] in ("*", "pow"):
                out.update((op[1], op[2]))
            elif op[0] in ("f",):
                out.add(op[2])
            elif op[0] in ("ipow", "inv", "rpow"):
                out.add(op[1])
        return frozenset(out)

    def slopes(self, xs: Sequence, cs: Sequence, w: Sequence[float]) -> list[tuple]:
        N = self.nin
        read = self.__dict__.get("_reads")
        if read is None:
            read = self._reads = self._read()
        dx = [x - c for x, c in zip(xs, cs)]
        V = list(xs)
        C = list(cs)
        S: list[dict] = [{j: arb(1)} for j in range(N)]

        def tighten(v, vc, s):
            if not s:
                return v
            r = vc
            for j, sj in s.items():
                r = r + sj * dx[j]
            if not (r.is_finite() and v.is_finite()):
                return v if v.is_finite() else r
            try:
                return v.intersection(r)
            except ValueError:      # pragma: no cover - both enclose the range
                return v

        def cost(s: dict) -> tuple:
            rad = mag = 0.0
            for j, v in s.items():
                if not v.is_finite():
                    return (math.inf, math.inf)
                rad += w[j] * float(v.rad())
                mag += w[j] * float(v.abs_upper())
            return (rad, mag)

        for op in self.ops:
            k = op[0]
            if k == "c":
                v = vc = op[1]
                s = {}
            elif k == "+":
                a, b = op[1], op[2]
                v, vc, s = V[a] + V[b], C[a] + C[b], _add(S[a], S[b])
            elif k == "*":
                a, b = op[1], op[2]
                vc = C[a] * C[b]
                v = V[a] * V[b]
                sa, sb = S[a], S[b]
                if not sa:
                    s = _scale(sb, C[a])
                elif not sb:
                    s = _scale(sa, C[b])
                else:
                    # a b - a_c b_c = (a - a_c) b + a_c (b - b_c) = a (b - b_c) + (a - a_c) b_c
                    s1 = _add(_scale(sa, V[b]), _scale(sb, C[a]))
                    s2 = _add(_scale(sb, V[a]), _scale(sa, C[b]))
                    s = s1 if cost(s1) <= cost(s2) else s2
            elif k == "f":
                fn, a, kind = op[1], op[2], op[3]
                v, vc = fn(V[a]), fn(C[a])
                d = _deriv(kind, arb.union(V[a], C[a]))
                s = _scale(S[a], d)
            elif k == "ipow":
                a, n = op[1], op[2]
                v, vc = ipow(V[a], n), ipow(C[a], n)
                s = _scale(S[a], _pow_slope(V[a], C[a], n, vc, v))
            elif k == "inv":
                a = op[1]
                v, vc = 1 / V[a], 1 / C[a]
                s = _scale(S[a], -1 / (V[a] * C[a]))
            elif k == "rpow":
                a, p = op[1], op[2]
                v, vc = _rpow(V[a], p), _rpow(C[a], p)
                pe = arb(int(p.p)) / arb(int(p.q))
                h = arb.union(V[a], C[a])
                d = pe * h ** (pe - 1) if h > 0 else arb.nan()
                s = _scale(S[a], d)
            else:           # "pow": a ** b, a > 0
                a, b = op[1], op[2]
                v, vc = V[a] ** V[b], C[a] ** C[b]
                ha, hb = arb.union(V[a], C[a]), arb.union(V[b], C[b])
                if ha > 0:
                    da, db = hb * ha ** (hb - 1), ha ** hb * ha.log()
                else:
                    da = db = arb.nan()
                s = _add(_scale(S[a], da), _scale(S[b], db))
            V.append(tighten(v, vc, s) if len(V) in read else v)
            C.append(vc)
            S.append(s)
        return [(C[i], S[i], V[i]) for i in self.outputs]      # V: natural for outputs


def _pow_slope(x, c, n: int, cn, xn):
    """The slope of t -> t**n between c and the points of x: ``sum_k x^k c^(n-1-k)``."""
    if n == 0:
        return arb(0)
    if n == 1:
        return arb(1)
    if n < 0:        # x^n - c^n = -(x^m - c^m) / (x^m c^m), m = -n
        m = -n
        return -_pow_slope(x, c, m, 1 / cn, 1 / xn) / (ipow(x, m) * ipow(c, m))
    if n == 2:
        return x + c
    out = 0
    for k in range(n):
        out = out + ipow(x, k) * ipow(c, n - 1 - k)
    return out


def spectral_up(M: np.ndarray) -> float:
    """A certified upper bound of the spectral norm of every matrix A with ``|A| <= M``
    entrywise (M nonnegative floats; ``||A||_2 <= || |A| ||_2 <= ||M||_2``).

    The smallest of the Frobenius norm, ``sqrt(||M||_1 ||M||_inf)`` and the Collatz-Wielandt
    bound ``lambda_max(M^T M) <= max_i (M^T M v)_i / v_i`` for any v > 0 (v the float singular
    vector, so the bound is tight), each computed in floats and enlarged by a bound on its
    rounding error (sums and products of nonnegative numbers: relative error at most
    ``(n + m + 2) u / (1 - (n + m + 2) u)``).
    """
    M = np.asarray(M, dtype=float)
    if M.size == 0 or not np.all(np.isfinite(M)):
        return 0.0 if M.size == 0 else math.inf
    n, m = M.shape
    if not np.any(M):
        return 0.0
    grow = 1.0 + 4.0 * (n + m + 4) * _U
    fro = math.sqrt(float(np.sum(M * M)))
    if np.count_nonzero(M.any(axis=1)) == 1 or np.count_nonzero(M.any(axis=0)) == 1:
        return math.nextafter(fro * grow, math.inf)     # rank one: the Frobenius norm
    alt = math.sqrt(float(np.max(M.sum(axis=0))) * float(np.max(M.sum(axis=1))))
    best = min(fro, alt)
    # v: the float Perron vector of M^T M (any v > 0 gives a bound; this one a tight one)
    B = M.T @ M
    try:
        v = np.abs(np.linalg.eigh(B)[1][:, -1])
    except np.linalg.LinAlgError:   # pragma: no cover - then the column sums
        v = M.sum(axis=0)
    v = np.maximum(v / max(float(v.max()), 1e-300), 1e-6)
    z = B @ v
    cw = math.sqrt(float(np.max(z / v)))
    best = min(best, cw * (1.0 + 4.0 * (n + m + 4) * _U))
    return math.nextafter(best * grow, math.inf)


#: the vertex form enumerates at most 2**VERTEX_DIMS vertices of a box
VERTEX_DIMS = 8


def vertex_form(smid: np.ndarray, srad: np.ndarray, emid: np.ndarray, erad: np.ndarray,
                p: np.ndarray, lo: np.ndarray, hi: np.ndarray, omega: np.ndarray,
                ) -> tuple[np.ndarray, np.ndarray] | None:
    """The vertex form of a slope enclosure: per vertex v of the box [lo, hi], an upper bound
    ``G_v`` of ``sup_{s in S} ||s (v - p) + e_p||`` and a lower bound ``L_v`` of
    ``omega^T v``; None when the box has more than ``VERTEX_DIMS`` non-degenerate sides.

    With ``e(x) = e_p + s(x) (x - p)``, ``s(x)`` in the interval matrix S = ``smid +- srad``
    (``e_p`` in ``emid +- erad``) for every x of the box, ``||e(x)|| <= G(x) := sup_{s in S}
    ||s (x - p) + e_p||``, a supremum of convex functions of x: convex. So ``G(x) - a
    omega^T x`` is convex and attains its maximum over the box at a vertex, and for
    ``omega^T x > 0`` on the box ``G(x) / omega^T x`` is quasi-convex (its sublevel sets
    ``G <= t omega^T x`` are convex): its maximum is at a vertex too. With ``||omega|| <= 1``,
    ``omega^T x <= ||xbar||``: these bound ``||e|| - a ||xbar||`` and ``||e|| / ||xbar||``
    from above (a bilinear error is exactly such a slope form, with S as narrow as the box's
    range of the other factor).

    Floats throughout, each result enlarged by an a-priori bound of its rounding error:
    every sum and product of the k-term dot products errs by at most ``gamma_k`` times the
    sum of the magnitudes of its terms (``gamma_k = k u / (1 - k u)``, u = 2^-53).
    """
    free = np.flatnonzero(hi > lo)
    if len(free) > VERTEX_DIMS:
        return None
    N = len(lo)
    k = len(free)
    bits = ((np.arange(2 ** k)[:, None] >> np.arange(k)[None, :]) & 1).astype(bool)
    V = np.tile(lo, (2 ** k, 1))
    V[:, free] = np.where(bits, hi[free], lo[free])
    Y = V - p                                               # rounded: |err| <= u |Y|
    aY = np.abs(Y)
    A = np.abs(emid[None, :] + Y @ smid.T)                  # (2^k, n)
    R = erad[None, :] + aY @ srad.T
    T = np.abs(emid)[None, :] + aY @ np.abs(smid).T + R     # the magnitudes of every term
    g = 4.0 * (N + 8) * _U
    mag = A + R + g * T
    n = smid.shape[0]
    G = np.sqrt(np.sum(mag * mag, axis=1)) * (1.0 + 4.0 * (n + 4) * _U)
    L = V @ omega
    L = L - 4.0 * (N + 4) * _U * (np.abs(V) @ np.abs(omega))
    if not (np.all(np.isfinite(G)) and np.all(np.isfinite(L))):
        return None
    return G, L


def unit_below(c: np.ndarray) -> np.ndarray | None:
    """c / ||c||, scaled down so that its norm is certainly at most 1 (None for c = 0)."""
    nc = float(np.linalg.norm(c))
    if not (nc > 0 and math.isfinite(nc)):
        return None
    return (np.asarray(c, dtype=float) / nc) * (1.0 - 8.0 * (len(c) + 4) * _U)


def _up(x: float) -> float:
    return math.nextafter(x, math.inf)


def vertex_ratio(G: np.ndarray, L: np.ndarray) -> float:
    """``max_v G_v / L_v`` rounded up (inf unless every L_v > 0)."""
    if not np.all(L > 0):
        return math.inf
    return _up(float(np.max(G / L)) * (1.0 + 4.0 * _U))


def vertex_excess(G: np.ndarray, L: np.ndarray, a: float, b: float) -> float:
    """``max_v G_v - a L_v - b`` rounded up (a, b >= 0)."""
    v = G - a * L - b
    mag = G + a * np.abs(L) + b
    k = int(np.argmax(v + 8.0 * _U * mag))
    return _up(float(v[k] + 8.0 * _U * mag[k]))
