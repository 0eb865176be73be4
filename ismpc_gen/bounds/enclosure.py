"""Interval enclosures in ``arb`` ball arithmetic (python-flint): outward rounding to doubles,
sharp extensions of the smooth functions, the expression tape, the enclosures of f and its
Jacobian, and the slab coordinates of a mixed theta."""

from __future__ import annotations

import math
from collections.abc import Sequence

import numpy as np
import sympy as sp
from flint import arb

from ..errors import InputError
from ..model import Palm
from ..walker import SympyWalker


def round_up(x) -> float:
    """The smallest double >= every point of the ball ``x`` (inf when not finite)."""
    if not x.is_finite():
        return math.inf
    u = x.upper()
    v = float(u)
    while not arb(v) >= u:
        v = math.nextafter(v, math.inf)
    return v


def round_down(x) -> float:
    """The largest double <= every point of the ball ``x`` (-inf when not finite)."""
    if not x.is_finite():
        return -math.inf
    lo = x.lower()
    v = float(lo)
    while not arb(v) <= lo:
        v = math.nextafter(v, -math.inf)
    return v


def ball(lo: float, hi: float):
    return arb(lo) if lo == hi else arb.union(arb(lo), arb(hi))


def raise_floor(x, m):
    """The ball x with its lower end raised to the lower end of m (a known lower bound)."""
    lo = max(round_down(x), round_down(m))
    hi = round_up(x)
    return ball(min(lo, hi), hi) if math.isfinite(hi) else x


def ipow(x, n: int):
    """x**n for an integer n, sharp on balls (even powers stay nonnegative)."""
    if n == 0:
        return arb(1)
    if n < 0:
        return 1 / ipow(x, -n)
    if n == 1:
        return x
    if not x.is_finite():
        return arb.nan()
    if n % 2 == 0 and x.contains(0):
        return arb.union(arb(0), x.abs_upper() ** n)
    return arb.union(x.lower() ** n, x.upper() ** n)


_DOMAIN = {"sqrt": (0, None), "log": (0, None), "asin": (-1, 1), "acos": (-1, 1)}


def _monotone(name: str):
    """A monotone function evaluated at the two ends of the ball (sharp)."""
    dlo, dhi = _DOMAIN.get(name, (None, None))

    def fn(x):
        if x.rad() == 0:
            return getattr(x, name)()
        lo, hi = x.lower(), x.upper()
        # a ball's radius is rounded up (30-bit): an end a hair outside the domain is an
        # artefact when the box itself ends on the domain boundary
        slack = arb(1e-8) * x.rad()
        if dlo is not None and lo < dlo and lo + slack >= dlo:
            lo = arb(dlo)
        if dhi is not None and hi > dhi and hi - slack <= dhi:
            hi = arb(dhi)
        return arb.union(getattr(lo, name)(), getattr(hi, name)())

    return fn


def _rpow(x, p: sp.Rational):
    """x**p for a positive non-integer rational p: increasing on x >= 0, sharp at the ends."""
    pe = arb(int(p.p)) / arb(int(p.q))
    if not x.is_finite():
        return arb.nan()
    if x.rad() == 0:
        return x ** pe
    lo, hi = x.lower(), x.upper()
    if lo < 0 and lo + arb(1e-8) * x.rad() >= 0:     # radius rounding at a boundary 0
        lo = arb(0)
    return arb.union(lo ** pe, hi ** pe)


def _periodic(name: str, phase: float):
    """sin (phase pi/2) or cos (phase 0): endpoint values plus the extrema inside the ball."""

    def fn(x):
        if not x.is_finite():
            return arb.nan()
        if x.rad() == 0:
            return getattr(x, name)()
        lo, hi = float(x.lower()), float(x.upper())
        if hi - lo >= 2 * math.pi:
            return arb.union(arb(-1), arb(1))
        out = arb.union(getattr(x.lower(), name)(), getattr(x.upper(), name)())
        slack = 1e-9 * (1.0 + abs(lo) + abs(hi))
        k0 = math.floor((lo - slack - phase) / math.pi)
        k1 = math.ceil((hi + slack - phase) / math.pi)
        for k in range(k0, k1 + 1):
            c = phase + k * math.pi
            if lo - slack <= c <= hi + slack:
                out = arb.union(out, arb(1 if k % 2 == 0 else -1))
        return out

    return fn


def _cosh(x):
    out = _monotone("cosh")(x) if x.rad() == 0 else arb.union(x.lower().cosh(), x.upper().cosh())
    if x.rad() != 0 and x.contains(0):
        out = arb.union(out, arb(1))
    return out


_UNARY: dict = {
    sp.sin: _periodic("sin", math.pi / 2),
    sp.cos: _periodic("cos", 0.0),
    sp.tan: lambda x: x.tan(),
    sp.exp: _monotone("exp"),
    sp.log: _monotone("log"),
    sp.tanh: _monotone("tanh"),
    sp.sinh: _monotone("sinh"),
    sp.cosh: _cosh,
    sp.atan: _monotone("atan"),
    sp.asin: _monotone("asin"),
    sp.acos: _monotone("acos"),
}


class ArbTape(SympyWalker):
    """A SymPy expression DAG flattened into ball-arithmetic operations (tree walk, no strings).

    Identical subexpressions (as SymPy sees them) are evaluated once. Calling the tape on a
    list of balls (one per symbol) evaluates the operations in order.

    Parameters
    ----------
    exprs
        The expressions (the tape's outputs).
    symbols
        The inputs, in order.
    """

    def __init__(self, exprs: Sequence[sp.Expr], symbols: Sequence[sp.Symbol]):
        super().__init__({s: i for i, s in enumerate(symbols)})
        self.nin = len(symbols)
        self.ops: list[tuple] = []
        self.consts: list = []
        self.outputs = [self.walk(sp.sympify(e)) for e in exprs]

    def _slot(self, op: tuple, key) -> int:
        idx = self.nin + len(self.ops)
        self.ops.append(op)
        self.memo[key] = idx
        return idx

    def _const(self, value, key) -> int:
        return self._slot(("c", value), key)

    def unsupported(self, e):
        raise InputError(f"function {type(e).__name__} is not supported by the interval "
                         "evaluator", field="dynamics",
                         hint="Use sin, cos, tan, exp, log, sqrt, tanh, sinh, cosh, atan, "
                              "asin, acos or powers")

    def Symbol(self, e):
        raise InputError(f"symbol {e} is not a state or input", field="dynamics")

    def Integer(self, e):
        return self._const(arb(int(e)), e)

    def Rational(self, e):
        return self._const(arb(int(e.p)) / arb(int(e.q)), e)

    def Float(self, e):
        v = float(e)
        return self._const(arb.union(arb(v), arb(str(e))), e)

    def Pi(self, e):
        return self._const(arb.pi(), e)

    def Exp1(self, e):
        return self._const(arb(1).exp(), e)

    def _fold(self, e, kind: str) -> int:
        """A sum or product, its arguments in SymPy's canonical order, one operation each."""
        args = [self.walk(a) for a in sorted(e.args, key=sp.default_sort_key)]
        acc = args[0]
        for k, a in enumerate(args[1:]):
            key = e if k == len(args) - 2 else ("partial", e, k)
            acc = self._slot((kind, acc, a), key)
        return acc

    def Add(self, e):
        return self._fold(e, "+")

    def Mul(self, e):
        return self._fold(e, "*")

    def Pow(self, e):
        base, ex = e.args
        b = self.walk(base)
        if ex.is_Integer:
            return self._slot(("ipow", b, int(ex)), e)
        if ex == sp.Rational(1, 2):
            return self._slot(("f", _monotone("sqrt"), b), e)
        if ex == sp.Rational(-1, 2):
            s = self._slot(("f", _monotone("sqrt"), b), ("sqrt", e))
            return self._slot(("inv", s), e)
        if ex.is_Rational:      # x**(p/q): monotone on x >= 0, evaluated at the ends
            r = self._slot(("rpow", b, abs(ex)), ("rpow", e))
            return self._slot(("inv", r), e) if ex < 0 else self.memo.setdefault(e, r)
        return self._slot(("pow", b, self.walk(ex)), e)

    def function(self, e, name):
        return self._slot(("f", _UNARY[type(e)], self.walk(e.args[0])), e)

    def __call__(self, xs: Sequence) -> list:
        s = list(xs)
        ap = s.append
        for op in self.ops:
            k = op[0]
            if k == "+":
                ap(s[op[1]] + s[op[2]])
            elif k == "*":
                ap(s[op[1]] * s[op[2]])
            elif k == "f":
                ap(op[1](s[op[2]]))
            elif k == "ipow":
                ap(ipow(s[op[1]], op[2]))
            elif k == "c":
                ap(op[1])
            elif k == "inv":
                ap(1 / s[op[1]])
            elif k == "rpow":
                ap(_rpow(s[op[1]], op[2]))
            else:  # "pow": real exponent, base must be positive
                ap(s[op[1]] ** s[op[2]])
        return [s[i] for i in self.outputs]


# =============================================================================== objectives

class Enclosure:
    """Ball-arithmetic enclosures of f and its Jacobian on boxes (shared by every slab)."""

    def __init__(self, palm: Palm):
        n, N = palm.n, palm.N
        self.n, self.N = n, N
        exprs = list(palm.f) + [palm.jacobian[k, j] for k in range(n) for j in range(N)]
        self.fj = ArbTape(exprs, palm.symbols)
        self.f = ArbTape(list(palm.f), palm.symbols)
        self.palm = palm
        self._frames: dict = {}
        self._slope = None

    @property
    def slope(self):
        """The slope tape of f (:class:`~ismpc_gen.bounds.slopes.SlopeTape`, built on first
        use)."""
        if self._slope is None:
            from .slopes import SlopeTape

            self._slope = SlopeTape(list(self.palm.f), self.palm.symbols)
        return self._slope

    def frame(self, theta: np.ndarray) -> SlabFrame:
        """The slab coordinates of a mixed theta (built once per theta)."""
        key = tuple(float(t) for t in theta)
        fr = self._frames.get(key)
        if fr is None:
            fr = self._frames[key] = SlabFrame(self.palm, np.asarray(theta, dtype=float))
        return fr


class SlabFrame:
    """Slab coordinates for a theta with several non-zero entries.

    ``y_k = theta^T xbar`` for a pivot k and ``y_j = xbar_j`` otherwise,
    so ``xbar = T y`` with ``xbar_k = (y_k - sum_{j != k} theta_j y_j) / theta_k``. The slab is
    then the box side ``sigma_lo <= y_k <= sigma_hi`` and the box bound on ``xbar_k`` becomes
    the one cut ``theta_k xbar_k = y_k - sum_{j != k} theta_j y_j`` in ``[theta_k lo_k, theta_k
    hi_k]``. f is substituted symbolically (theta's floats as exact rationals), so an f that
    depends on theta^T xbar (the direction the partition follows) is evaluated on y_k itself:
    no dependency between the coordinates the slab cuts. The pivot is the k whose substitution
    leaves the Jacobian depending on the fewest coordinates (ties: the largest |theta_k|).
    """

    def __init__(self, palm: Palm, theta: np.ndarray):
        N = palm.N
        syms = list(palm.symbols)
        s = sp.Dummy("s")
        rat = [sp.Rational(float(t)) for t in theta]
        best = None
        for k in (j for j in range(N) if theta[j] != 0):
            xk = (s - sum((rat[j] * syms[j] for j in range(N) if j != k), sp.Integer(0))) / rat[k]
            ys = syms.copy()
            ys[k] = s
            f = [sp.sympify(e).subs(syms[k], xk) for e in palm.f]
            jac = [sp.diff(fe, y) for fe in f for y in ys]
            # the pivot whose substitution leaves the Jacobian depending on the fewest
            # coordinates (e.g. f a function of theta^T xbar, or of a coordinate that stays),
            # then the largest |theta_k|
            key = (sum(len(d.free_symbols) for d in jac), -abs(float(theta[k])), k)
            if best is None or key < best[0]:
                best = (key, k, ys, f, jac)
        _, k, ys, f, jac = best
        self.f = ArbTape(f, ys)
        self.fj = ArbTape(f + jac, ys)
        self.k, self.N = k, N
        self.theta = np.asarray(theta, dtype=float)
        self.th = [arb(float(t)) for t in theta]
        # xbar = T y (balls): identity rows, and row k
        T = [[arb(1) if i == j else arb(0) for j in range(N)] for i in range(N)]
        T[k] = [(-self.th[j] if j != k else arb(1)) / self.th[k] for j in range(N)]
        self.T = T
        # T^T T: the gradient of ||xbar||^2 in y is 2 T^T T y (a linear form: exact ranges)
        self.M = [[sum((T[i][a] * T[i][b] for i in range(N)), arb(0)) for b in range(N)]
                  for a in range(N)]
        # the cut in y: theta_k xbar_k = cut^T y (exact floats)
        self.cut = np.array([1.0 if j == k else -float(theta[j]) for j in range(N)])

    def to_x(self, y: np.ndarray) -> np.ndarray:
        """xbar of a point y (floats)."""
        x = np.array(y, dtype=float)
        k = self.k
        x[k] = (y[k] - sum(float(self.theta[j]) * float(y[j]) for j in range(self.N)
                           if j != k)) / float(self.theta[k])
        return x

    def xbox(self, ys: list) -> list:
        """Balls of xbar over the y-box (exact ranges of the linear forms)."""
        k = self.k
        xs = list(ys)
        v = ys[k]
        for j in range(self.N):
            if j != k:
                v = v - self.th[j] * ys[j]
        xs[k] = v / self.th[k]
        return xs
