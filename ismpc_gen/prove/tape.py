"""The exact constants and the interval tape of :mod:`ismpc_gen.prove`: every float as the exact
rational it holds, a straight-line arb evaluation of SymPy expressions (constants folded to
outward-rounded balls), and the floats just outside a ball."""

from __future__ import annotations

import math
import operator
from collections.abc import Sequence
from functools import reduce

import sympy as sp
from flint import arb, fmpz


def exact(e: sp.Expr) -> sp.Expr:
    """``e`` with every Float replaced by the exact rational it holds."""
    floats = e.atoms(sp.Float)
    if not floats:
        return e
    return e.xreplace({fl: _rat(fl) for fl in floats})


def _rat(v) -> sp.Rational:
    """The exact rational of a float or SymPy Float (no rounding)."""
    if isinstance(v, sp.Float):
        sign, man, exp, _ = v._mpf_
        if man == 0:
            return sp.Integer(0)
        r = sp.Integer(man) * sp.Integer(2) ** exp
        return -r if sign else r
    fv = float(v)
    if not math.isfinite(fv):
        raise ValueError(f"non-finite number {fv!r}")
    p, q = fv.as_integer_ratio()
    return sp.Rational(p, q)


def _const(e: sp.Expr) -> arb:
    """An arb ball that contains the constant ``e``."""
    if e.is_Integer:
        return arb(fmpz(int(e)))
    if e.is_Rational:
        return arb(fmpz(int(e.p))) / arb(fmpz(int(e.q)))
    if isinstance(e, sp.Float):
        return _const(_rat(e))
    if e == sp.pi:
        return arb.pi()
    if e == sp.E:
        return arb(1).exp()
    raise ValueError(f"no interval form for the constant {sp.sstr(e)[:40]}")


def _even_pow(x: arb, n: int) -> arb:
    """x**n for even n >= 2, with the lower end >= 0 (ball powers are symmetric about 0)."""
    hi = arb(x.abs_upper()) ** n
    if x.contains(0):
        return arb(0).union(hi)
    return (arb(x.abs_lower()) ** n).union(hi)


def _ipow(n: int):
    if n >= 2 and n % 2 == 0:
        return lambda x: _even_pow(x, n)
    if n < 0 and n % 2 == 0:
        return lambda x: 1 / _even_pow(x, -n)
    return lambda x: x ** n


_FUNCS = {
    "sin": arb.sin, "cos": arb.cos, "tan": arb.tan, "exp": arb.exp, "log": arb.log,
    "tanh": arb.tanh, "sinh": arb.sinh, "cosh": arb.cosh, "atan": arb.atan,
    "asin": arb.asin, "acos": arb.acos, "Abs": abs,
}


def _add(*a):
    return reduce(operator.add, a)


def _mul(*a):
    return reduce(operator.mul, a)


class _Tape:
    """Straight-line arb evaluation of several SymPy expressions (shared subexpressions once).

    Constant subexpressions are folded to balls at build time; ``__call__(xs)`` takes one arb
    per symbol and returns one arb per expression.
    """

    def __init__(self, exprs: Sequence[sp.Expr], symbols: Sequence[sp.Symbol]):
        self.symbols = tuple(symbols)
        self.init: list = [None] * len(self.symbols)
        self.ops: list[tuple[int, object, tuple[int, ...]]] = []
        self._memo: dict = {s: k for k, s in enumerate(self.symbols)}
        self.out = [self._node(e) for e in exprs]

    def _slot(self, value=None) -> int:
        self.init.append(value)
        return len(self.init) - 1

    def _node(self, e: sp.Expr) -> int:
        hit = self._memo.get(e)
        if hit is not None:
            return hit
        if not e.free_symbols:
            k = self._slot(self._fold(e))
        elif e.is_Add or e.is_Mul:
            args = tuple(self._node(a) for a in e.args)
            k = self._slot()
            self.ops.append((k, _add if e.is_Add else _mul, args))
        elif e.is_Pow:
            base, ex = e.args
            b = self._node(base)
            k = self._slot()
            if ex.is_Integer:
                self.ops.append((k, _ipow(int(ex)), (b,)))
            elif ex == sp.Rational(1, 2):
                self.ops.append((k, arb.sqrt, (b,)))
            elif ex == sp.Rational(-1, 2):
                self.ops.append((k, arb.rsqrt, (b,)))
            else:
                x = self._node(ex)
                self.ops.append((k, lambda bb, xx: (xx * bb.log()).exp(), (b, x)))
        else:
            name = e.func.__name__
            fn = _FUNCS.get(name)
            if fn is None or len(e.args) != 1:
                raise ValueError(f"no interval form for {name}")
            a = self._node(e.args[0])
            k = self._slot()
            self.ops.append((k, fn, (a,)))
        self._memo[e] = k
        return k

    def _fold(self, e: sp.Expr) -> arb:
        if e.is_Number or e in (sp.pi, sp.E):
            return _const(e)
        if e.is_Add or e.is_Mul:
            vals = [self._fold(a) for a in e.args]
            return _add(*vals) if e.is_Add else _mul(*vals)
        if e.is_Pow:
            base, ex = e.args
            b = self._fold(base)
            if ex.is_Integer:
                return _ipow(int(ex))(b)
            return (self._fold(ex) * b.log()).exp()
        fn = _FUNCS.get(e.func.__name__)
        if fn is None or len(e.args) != 1:
            raise ValueError(f"no interval form for {e.func.__name__}")
        return fn(self._fold(e.args[0]))

    def __call__(self, xs: Sequence[arb]) -> list[arb]:
        v = list(self.init)
        v[:len(xs)] = xs
        for k, fn, args in self.ops:
            v[k] = fn(*[v[a] for a in args])
        return [v[k] for k in self.out]


def _hi(x: arb) -> float:
    """A float >= every point of ``x`` (inf if none is known)."""
    if not x.is_finite():
        return math.inf
    v = float(x.upper())
    while not (arb(v) >= x):
        v = math.nextafter(v, math.inf)
    return v


def _lo(x: arb) -> float:
    """A float <= every point of ``x`` (-inf if none is known)."""
    if not x.is_finite():
        return -math.inf
    v = float(x.lower())
    while not (arb(v) <= x):
        v = math.nextafter(v, -math.inf)
    return v


def _ball(lo: float, hi: float) -> arb:
    return arb(lo) if lo == hi else arb(lo).union(arb(hi))


def _mag(x: arb) -> arb:
    """An exact (radius 0) upper bound of |x| as an arb, inf-safe."""
    return arb(x.abs_upper()) if x.is_finite() else arb.pos_inf()


def _norm_up(vals: Sequence[arb]) -> arb:
    """A ball whose upper end bounds the 2-norm of a vector of enclosures."""
    s = arb(0)
    for v in vals:
        m = _mag(v)
        s = s + m * m
    return s.sqrt()
