"""Independent interval proof of the PALM error bounds, from ``system.dynamics`` alone.

:mod:`ismpc_gen.certify` re-checks every LMI of a design.json, but the eps those LMIs use are
numbers in the same file. This module proves them again from the model text: it re-parses
``system.parameters`` and ``system.dynamics`` with the project's safe parser, re-derives the
PALM (eq. ``pls``) and the slab ellipsoids (eq. ``par3``) and proves, slab by slab, by interval
branch and bound in outward-rounded ball arithmetic (python-flint ``arb``)::

    ||e_i(xbar)||_2 <= a_i ||xbar||_2 + b_i   on  {sigma_i <= theta^T xbar <= sigma_i+1} ∩ X×U

with ``e_i = f(x, u) - A_i x - B_i u - C_i`` (eq. ``erro1``) of the *stored* A_i, B_i, C_i and
``(a_i, b_i) = certificate.theorem2.eps[i]``, the pair the LMIs used. It imports no solver, no
CasADi and none of the bounds or synthesis stages: only SymPy, NumPy, python-flint and the
expression parser.

What is proved, exactly
-----------------------
The model is the parsed SymPy expression. Every floating-point constant in it (and every stored
matrix entry) is converted to the exact rational it denotes, so all symbolic work (subtracting
the affine model, expanding polynomials, differentiating) is exact, and every constant enters
the interval evaluation as an exact value or an outward-rounded ball (pi, e, p/q).

On a sub-box ``B`` of the slab the claim is decided by, whichever succeeds:

- *direct form*: ``ub ||e(B)|| - a lb ||B|| - b <= 0``, with ``e(B)`` the intersection of the
  natural interval extension and the mean-value (centred) form ``e(c) + J_e(B)(B - c)``;
- *origin slab* (``b = 0``, ``e_0(0) = 0`` checked exactly): the mean-value form
  ``e_0(xbar) = int_0^1 J_e(s xbar) ds xbar`` gives ``||e_0(xbar)|| <= sup_{xi in hull(B u {0})}
  ||J(xi) - [A_0 B_0]||_F ||xbar||``; the box is decided if that sup is ``<= a``;
- *level form* (``a, b >= 0``): ``g = ||e||^2 - (a ||xbar|| + b)^2 <= 0`` on ``B`` (no
  division; P = ``||e||^2 - a^2 ||xbar||^2 - b^2`` expanded exactly when e is polynomial, its
  natural extension intersected with its mean-value form, the gradient's with the exact
  Hessian's), with the *monotonicity test*: where the gradient enclosure of g has one sign in
  x_j on the whole of ``B``, sup g over ``B`` is its sup over the face x_j = hi_j (lo_j), and the
  claim proved on the whole face (any of these forms, no slab pruning) holds on ``B``.

Sub-boxes whose ``theta^T xbar`` enclosure misses the slab are pruned; the rest are bisected
along the coordinate of the largest smear (``width x ||column of J_e||``), best box first, up to
``budget`` boxes per slab. When that budget is spent with boxes left, the same search goes on
(the adaptive budget): ``GROWTH`` x the boxes per round while a round cuts the undecided count
or the worst box's bound, up to ``max_boxes`` (``certify --max-boxes``). A box left undecided
is a failure, never rounded up, and its row says how many boxes were spent and left, how close
the eps are to the sup, and what to do; a box centre that violates the claim in rigorous
arithmetic is a counterexample (the claim is false).

Rows (``certify.LmiCheck``): ``proof.partition`` (None), ``proof.palm`` (slab i: A/B/C re-derived
at the operating point, Q/f and lower/upper from the breakpoints), ``proof.eps`` (slab i: the
pair used is proved; value = the largest relative slack over the decided boxes, <= 0, or the
attained relative shortfall / the undecided box's bound when it fails).
"""

from __future__ import annotations

import heapq
import math
import operator
import time
from collections.abc import Sequence
from dataclasses import dataclass
from functools import reduce

import numpy as np
import sympy as sp
from flint import arb, fmpz

from .checks import LmiCheck
from .errors import SpecError
from .expr import rational_text

__all__ = [
    "BoundResult",
    "Prover",
    "RecordPalm",
    "SlabTask",
    "check_max_boxes",
    "design_proof",
    "exact",
    "palm_checks",
    "palm_from_record",
    "prove_bound",
    "prove_design",
    "suggested_max_boxes",
]

PALM_RTOL = 1e-9          # stored A/B/C/Q/f against the re-derivation
DEFAULT_BUDGET = 20_000   # boxes per slab, first round
DEFAULT_MAX_BOXES = 1_000_000   # boxes per slab, the adaptive budget's cap (``certify``)
GROWTH = 4                # the budget's factor from one round to the next
STALL = 0.99              # a round must cut the undecided count or the worst bound by 1 %
LEVEL_FORM = True         # the level form and the monotonicity test (see Prover._level)
LEVEL_TERMS = 4000        # the level form's P is expanded when sum (terms of e_k)^2 is below


# ============================================================================ exact constants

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


# ============================================================================ interval tape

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


# ============================================================================ rounding helpers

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


# ============================================================================ the prover

@dataclass(frozen=True)
class BoundResult:
    """Outcome of one ``||e|| <= a ||xbar|| + b`` proof on one slab.

    ``status``: ``"proved"``, ``"disproved"`` (a rigorous counterexample: the claim is false)
    or ``"undecided"`` (budget spent, or a box too small to split: a failure).
    ``slack``: proved: the largest relative slack over the decided boxes (<= 0; ``||e|| <= (1
    + slack)(a ||xbar|| + b)`` on the slab); otherwise the relative bound of the worst box left.
    ``attained``: the largest ``||e|| / (a ||xbar|| + b)`` seen at a point of the slab (box
    centres; on failure also a sampled search), with its point.
    ``level_boxes``: proved: the boxes decided by the level form (with the monotonicity test).
    Undecided by the budget (the adaptive budget's last round): ``undecided`` boxes were left,
    ``upper`` bounds the sup of that ratio on the slab (1 + the largest relative bound of the
    boxes left; inf when a box left has no finite one), ``rounds`` holds ``(boxes, undecided,
    worst bound)`` at the end of each round, and ``stop`` says why it did not go on:
    ``"cap"`` (``max_boxes`` reached), ``"stalled"`` (neither the undecided count nor the
    worst bound shrank over a round) or ``"attained"`` (a sampled point exceeds the bound).
    """

    status: str
    boxes: int
    mean_value_boxes: int
    slack: float
    attained: float
    attained_at: tuple[float, ...] | None
    point: tuple[float, ...] | None          # counterexample or undecided box centre
    seconds: float
    reason: str = ""
    undecided: int = 0
    upper: float = math.nan
    rounds: tuple[tuple[int, int, float], ...] = ()
    stop: str = ""
    max_boxes: int = 0
    level_boxes: int = 0

    @property
    def proved(self) -> bool:
        return self.status == "proved"


@dataclass(frozen=True)
class SlabTask:
    """One slab to prove: a picklable work item (SymPy expressions, arrays, floats)."""

    f: tuple                     # SymPy rows of f, exact rationals
    jac: tuple                   # SymPy rows of df/dxbar, exact rationals (n x N)
    symbols: tuple
    Abar: np.ndarray             # (n, N) stored [A_i, B_i]
    C: np.ndarray                # (n,)
    lower: np.ndarray            # (N,) box
    upper: np.ndarray
    theta: np.ndarray
    sigma: tuple[float, float]
    a: float
    b: float
    origin: bool
    budget: int                  # boxes of the first round
    max_boxes: int = 0           # the adaptive budget's cap (<= budget: no second round)


def _residual(task: SlabTask) -> tuple[list[sp.Expr], list[list[sp.Expr]]]:
    """e_k = f_k - Abar_k xbar - C_k and J_e = J - Abar, exactly (rationals), expanded when
    polynomial (so that the affine parts cancel before the interval evaluation)."""
    syms = task.symbols
    n, N = task.Abar.shape
    e, je = [], []
    for k in range(n):
        ek = task.f[k] - sum((_rat(task.Abar[k, j]) * syms[j] for j in range(N)),
                             sp.Integer(0)) - _rat(task.C[k])
        if ek.is_polynomial(*syms):
            ek = sp.expand(ek)
        e.append(ek)
        row = []
        for j in range(N):
            d = task.jac[k][j] - _rat(task.Abar[k, j])
            if d.is_polynomial(*syms):
                d = sp.expand(d)
            row.append(d)
        je.append(row)
    return e, je


class _Forms:
    """The enclosures of one box (see :meth:`Prover._forms`)."""

    __slots__ = ("lo", "hi", "X", "Xc", "D", "ec", "E", "JE", "lbx", "bound", "rel", "how")

    def __init__(self, lo, hi, X, Xc, D, ec, E, JE, lbx, bound, rel, how):
        self.lo, self.hi, self.X, self.Xc, self.D = lo, hi, X, Xc, D
        self.ec, self.E, self.JE, self.lbx = ec, E, JE, lbx
        self.bound, self.rel, self.how = bound, rel, how


def _meet(x: arb, y: arb) -> arb:
    """The intersection of two enclosures of one quantity (either one if they do not meet in
    floating point, or when one is not finite)."""
    if not y.is_finite():
        return x
    if not x.is_finite():
        return y
    try:
        return x.intersection(y)
    except ValueError:
        return x


def _level_rel(gub: float, rmax: float) -> float:
    """The relative slack (<= 0, for the report) that ``g <= gub <= 0`` on a box gives:
    ||e|| <= sqrt(1 + gub / rhs^2) rhs <= sqrt(1 + gub / rmax^2) rhs, rmax >= rhs on the box."""
    if rmax <= 0:
        return -1.0
    return math.sqrt(max(0.0, 1.0 + gub / (rmax * rmax))) - 1.0


class Prover:
    def __init__(self, task: SlabTask):
        self.t = task
        self.n, self.N = task.Abar.shape
        e, je = _residual(task)
        self.e_exprs = e
        flat = [d for row in je for d in row]
        self.tape_e = _Tape(e, task.symbols)
        self.tape_ej = _Tape(e + flat, task.symbols)
        self.tape_j = _Tape(flat, task.symbols)
        self.A = _const(_rat(task.a))
        self.B = _const(_rat(task.b))
        self.theta = [_const(_rat(v)) for v in task.theta]
        self.sig = (_const(_rat(task.sigma[0])), _const(_rat(task.sigma[1])))
        self.scale = np.asarray(task.upper, float) - np.asarray(task.lower, float)
        self.scale[self.scale <= 0] = 1.0
        self.zero_ok = False
        if task.origin:
            z = [sp.Integer(0)] * self.N
            vals = [ek.subs(dict(zip(task.symbols, z))) for ek in e]
            self.zero_ok = all(sp.simplify(v) == 0 for v in vals)
        self.best = (-math.inf, None)       # attained ratio at a box centre in the slab
        self.oblique = np.count_nonzero(task.theta) > 1
        self._level_tapes(e)

    # ------------------------------------------------------------------ geometry
    def initial_box(self) -> tuple[np.ndarray, np.ndarray] | None:
        lo = np.array(self.t.lower, float)
        hi = np.array(self.t.upper, float)
        nz = np.flatnonzero(self.t.theta)
        if nz.size == 1:                      # a slab on one coordinate: clip that axis
            k = int(nz[0])
            q1, q2 = self.sig[0] / self.theta[k], self.sig[1] / self.theta[k]
            e1, e2 = (q1, q2) if self.t.theta[k] > 0 else (q2, q1)
            lo[k] = max(lo[k], _lo(e1))
            hi[k] = min(hi[k], _hi(e2))
            if lo[k] > hi[k]:
                return None
        return lo, hi

    def contract(self, lo: np.ndarray, hi: np.ndarray):
        """The box shrunk to the slab's hull along each theta coordinate (one pass, outward
        rounded); None if it misses the slab. A no-op when theta has one nonzero entry (the
        initial box is clipped)."""
        nz = np.flatnonzero(self.t.theta)
        if nz.size <= 1:
            return lo, hi
        lo, hi = lo.copy(), hi.copy()
        X = [_ball(float(lo[k]), float(hi[k])) for k in range(self.N)]
        for k in nz:
            rest = arb(0)
            for j in nz:
                if j != k:
                    rest = rest + self.theta[j] * X[j]
            q1 = (self.sig[0] - rest) / self.theta[k]
            q2 = (self.sig[1] - rest) / self.theta[k]
            e1, e2 = (q1, q2) if self.t.theta[k] > 0 else (q2, q1)
            a, b = max(lo[k], _lo(e1)), min(hi[k], _hi(e2))
            if a > b:
                return None
            lo[k], hi[k] = a, b
            X[k] = _ball(float(a), float(b))
        return lo, hi

    def _theta_of(self, X: Sequence[arb]) -> arb:
        s = arb(0)
        for th, x, tv in zip(self.theta, X, self.t.theta):
            if tv != 0:
                s = s + th * x
        return s

    def _outside(self, X) -> bool:
        s = self._theta_of(X)
        return bool(s < self.sig[0]) or bool(s > self.sig[1])

    def _inside(self, X) -> bool:
        s = self._theta_of(X)
        return bool(s >= self.sig[0]) and bool(s <= self.sig[1])

    # ------------------------------------------------------------------ one box
    def _forms(self, lo: np.ndarray, hi: np.ndarray) -> _Forms:
        """The enclosures of e and J_e on the box and the bound of the direct form and (origin
        slab) the mean-value form: the claim holds on the *whole* box if ``bound <= 0`` (no
        slab pruning here)."""
        N = self.N
        X = [_ball(float(lo[k]), float(hi[k])) for k in range(N)]
        c = 0.5 * (lo + hi)
        Xc = [arb(float(v)) for v in c]
        vals = self.tape_ej(X)
        nat, JE = vals[:self.n], vals[self.n:]
        ec = self.tape_e(Xc)
        D = [X[j] - Xc[j] for j in range(N)]
        E = []
        for k in range(self.n):
            cen = ec[k]
            row = JE[k * N:(k + 1) * N]
            for j in range(N):
                if lo[j] != hi[j]:
                    cen = cen + row[j] * D[j]
            if nat[k].is_finite() and cen.is_finite():
                try:
                    E.append(nat[k].intersection(cen))
                    continue
                except ValueError:
                    pass
            E.append(cen if cen.is_finite() else nat[k])
        dist = [0.0 if lo[k] <= 0.0 <= hi[k] else min(abs(lo[k]), abs(hi[k])) for k in range(N)]
        lbx = arb(0)
        for d in dist:
            lbx = lbx + arb(d) * arb(d)
        lbx = lbx.sqrt()
        ub_e = _norm_up(E)
        bound = _hi(ub_e - self.A * lbx - self.B)
        rhs = float(self.t.a) * math.sqrt(sum(d * d for d in dist)) + float(self.t.b)
        rel = bound / rhs if rhs > 0 else (math.inf if bound > 0 else -math.inf)
        how = ""
        if bound > 0 and self.zero_ok:
            H = [_ball(min(float(lo[k]), 0.0), max(float(hi[k]), 0.0)) for k in range(N)]
            F = _norm_up(self.tape_j(H))
            gap = _hi(F - self.A)
            ubx = math.sqrt(sum(max(abs(lo[k]), abs(hi[k])) ** 2 for k in range(N)))
            mv_bound = gap * ubx if gap > 0 else gap
            mv_rel = gap / self.t.a if self.t.a > 0 else (math.inf if gap > 0 else -math.inf)
            if mv_bound <= 0 or mv_bound < bound:
                bound, rel, how = mv_bound, mv_rel, "mv"
        return _Forms(lo, hi, X, Xc, D, ec, E, JE, lbx, bound, rel, how)

    def evaluate(self, lo: np.ndarray, hi: np.ndarray):
        """None if the box misses the slab; else (bound, rel, how, split) with ``bound`` an
        upper bound of sup (||e|| - a||xbar|| - b) on the box (or a number <= 0 when the
        level form decided it), ``rel`` relative to the bound's right-hand side, ``how`` what
        decided it: "" (the direct form), "mv" (the mean-value form) or "level" (the level form
        with the monotonicity test, :meth:`_level`)."""
        N = self.N
        X = [_ball(float(lo[k]), float(hi[k])) for k in range(N)]
        if self._outside(X):
            return None
        fm = self._forms(lo, hi)
        bound, rel, how = fm.bound, fm.rel, fm.how
        ec, JE, Xc = fm.ec, fm.JE, fm.Xc
        c = 0.5 * (lo + hi)
        if bound > 0 and self.level:
            lv = self._level(fm)
            if lv is not None:
                bound, rel, how = lv, lv, "level"
        # the centre: a counterexample in rigorous arithmetic, or an attained ratio
        if self._inside(Xc):
            nc = math.sqrt(sum(float(v) ** 2 for v in c))
            ne = math.sqrt(sum(float(v.mid()) ** 2 for v in ec))
            den = self.t.a * nc + self.t.b
            r = ne / den if den > 0 else (math.inf if ne > 0 else 0.0)
            if r > self.best[0]:
                self.best = (r, tuple(float(v) for v in c))
            if bound > 0:
                lb_e = arb(0)
                for v in ec:
                    m = arb(v.abs_lower())
                    lb_e = lb_e + m * m
                ncx = arb(0)
                for v in Xc:
                    ncx = ncx + v * v
                if _lo(lb_e.sqrt() - self.A * ncx.sqrt() - self.B) > 0:
                    return bound, rel, how, -1       # counterexample
        # split: the coordinate of the largest smear
        best_k, best_s = -1, 0.0
        for k in range(N):
            w = float(hi[k] - lo[k])
            if w <= 0:
                continue
            col = [_mag(JE[r * N + k]) for r in range(self.n)]
            s = 0.0
            for m in col:
                mf = _hi(m)
                s += mf * mf
            s = math.sqrt(s) * w
            if not (lo[k] <= 0.0 <= hi[k]):
                s += float(self.t.a) * w
            if not math.isfinite(s):
                s = math.inf
            if s > best_s:
                best_k, best_s = k, s
        if best_k < 0:                           # flat: the widest scaled coordinate
            widths = (hi - lo) / self.scale
            best_k = int(np.argmax(widths)) if float(np.max(widths)) > 0 else -2
        return bound, rel, how, best_k

    # ------------------------------------------------------------------ level form
    def _level_tapes(self, e: list[sp.Expr]) -> None:
        """The level form g = ||e||^2 - (a ||xbar|| + b)^2 = P - 2 a b ||xbar|| with
        P = ||e||^2 - a^2 ||xbar||^2 - b^2: the claim holds at a point iff g <= 0 there (its
        right-hand side is >= 0), and g has no division. P and its gradient are expanded
        exactly when e is polynomial (the terms cancel before the interval evaluation);
        otherwise they are composed from the enclosures of e and J_e."""
        syms = self.t.symbols
        self.level = LEVEL_FORM
        self.a2, self.b2 = self.A * self.A, self.B * self.B
        self.ab2 = 2 * self.A * self.B
        self.tape_p = self.tape_pg = None
        if not all(ek.is_polynomial(*syms) for ek in e):
            return
        if sum(len(sp.Add.make_args(ek)) ** 2 for ek in e) > LEVEL_TERMS:
            return
        try:                        # exact rational polynomials (fast, no assumptions)
            polys = [sp.Poly(ek, *syms, domain="QQ") for ek in e]
        except (sp.PolynomialError, sp.CoercionFailed, sp.GeneratorsError):
            return
        a, b = _rat(self.t.a), _rat(self.t.b)
        P = sp.Poly(-(a * a) * sum((x * x for x in syms), sp.Integer(0)) - b * b, *syms,
                    domain="QQ")
        for q in polys:
            P = P + q * q
        grad = [P.diff(x) for x in syms]
        N = len(syms)
        hess = [grad[i].diff(syms[j]).as_expr() for i in range(N) for j in range(N)]
        first = [P.as_expr()] + [g.as_expr() for g in grad]
        self.tape_p = _Tape(first, syms)               # P and its gradient at the centre
        self.tape_pg = _Tape(first + hess, syms)       # ... and the Hessian, on the box

    def _g(self, fm: _Forms) -> tuple[float, list[arb]]:
        """An upper bound of g on the box of ``fm`` (the natural extension of P intersected with
        its mean-value form, minus 2 a b min ||xbar||) and an enclosure of its gradient there
        (for the b ||xbar|| term, of its generalised gradient: x_j / ||xbar|| has the sign of
        x_j and modulus <= 1, also where ||xbar|| = 0)."""
        N = self.N
        if self.tape_pg is not None:
            vals = self.tape_pg(fm.X)
            Pn, G, H = vals[0], list(vals[1:N + 1]), vals[N + 1:]
            cv = self.tape_p(fm.Xc)
            Pc = cv[0]
            for j in range(N):             # the gradient's mean-value form (exact Hessian)
                cen = cv[1 + j]
                for i in range(N):
                    if fm.lo[i] != fm.hi[i]:
                        cen = cen + H[j * N + i] * fm.D[i]
                G[j] = _meet(G[j], cen)
        else:
            JE = fm.JE
            Pn = -self.b2
            Pc = -self.b2
            for k in range(self.n):
                Pn = Pn + _even_pow(fm.E[k], 2)
                Pc = Pc + _even_pow(fm.ec[k], 2)
            G = []
            for j in range(N):
                Pn = Pn - self.a2 * _even_pow(fm.X[j], 2)
                Pc = Pc - self.a2 * fm.Xc[j] * fm.Xc[j]
                s = arb(0)
                for k in range(self.n):
                    s = s + fm.E[k] * JE[k * N + j]
                G.append(2 * s - 2 * self.a2 * fm.X[j])
        cen = Pc
        for j in range(N):
            if fm.lo[j] != fm.hi[j]:
                cen = cen + G[j] * fm.D[j]
        ub = min(_hi(Pn), _hi(cen))
        if self.t.a > 0 and self.t.b > 0:
            ub = _hi(arb(ub) - self.ab2 * fm.lbx) if math.isfinite(ub) else ub
            nx = arb(0)
            for x in fm.X:
                nx = nx + _even_pow(x, 2)
            nx = nx.sqrt()
            for j in range(N):
                lo, hi = float(fm.lo[j]), float(fm.hi[j])
                q = _ball(0.0 if lo >= 0 else -1.0, 0.0 if hi <= 0 else 1.0)
                if nx > 0:
                    try:
                        q = q.intersection(fm.X[j] / nx)
                    except ValueError:
                        pass
                G[j] = G[j] - self.ab2 * q
        return ub, G

    def _level(self, fm: _Forms) -> float | None:
        """The level form and the monotonicity test on the box of ``fm``: a relative slack
        (<= 0) when ``sup g <= 0`` on the box is proved, else None.

        Where the gradient enclosure of g over the whole box has one sign in x_j, g is largest
        on the face x_j = hi_j (>= 0) or lo_j (<= 0): ``sup_box g = sup_face g``, over the whole
        box, so proving the claim on the whole face (the direct, mean-value or level form, no
        slab pruning) proves it on the box, whatever the slab. The test repeats on the face.
        A coordinate of theta is fixed only when the slab is axis-aligned (the box is clipped
        to it, so the face stays on the slab's boundary) or the face is inside the slab; on an
        oblique slab a face outside it would carry error the slab does not have (a proof on
        such a face would still be sound, but would rarely succeed)."""
        lo0, hi0 = fm.lo, fm.hi
        ubx = math.sqrt(sum(max(abs(lo0[k]), abs(hi0[k])) ** 2 for k in range(self.N)))
        rmax = float(self.t.a) * ubx + float(self.t.b)
        for _ in range(self.N + 1):
            gub, G = self._g(fm)
            if gub <= 0:
                return _level_rel(gub, rmax)
            lo, hi = fm.lo.copy(), fm.hi.copy()
            moved = []
            for j in range(self.N):
                if lo[j] < hi[j]:
                    if G[j] >= 0:           # certain: every point of the ball is >= 0
                        lo[j] = hi[j]
                        moved.append(j)
                    elif G[j] <= 0:
                        hi[j] = lo[j]
                        moved.append(j)
            if self.oblique and any(self.t.theta[j] != 0 for j in moved):
                if not self._inside([_ball(float(lo[k]), float(hi[k])) for k in range(self.N)]):
                    for j in moved:
                        if self.t.theta[j] != 0:
                            lo[j], hi[j] = fm.lo[j], fm.hi[j]
                    moved = [j for j in moved if self.t.theta[j] == 0]
            if not moved:
                return None
            fm = self._forms(lo, hi)
            if fm.bound <= 0:               # the claim on the whole face (report: its slack)
                if fm.how == "mv":          # ||e|| <= (a + gap) ||xbar||, gap = rel * a
                    gap = fm.rel * float(self.t.a)
                    lb = float(fm.lbx.mid())
                    gub = gap * (2.0 * float(self.t.a) + gap) * lb * lb
                else:                       # ||e|| <= rhs + bound: g <= bound * min rhs
                    gub = fm.bound * (float(self.t.a) * float(fm.lbx.mid()) + float(self.t.b))
                return _level_rel(min(gub, 0.0), rmax)
        return None

    # ------------------------------------------------------------------ branch and bound
    def run(self) -> BoundResult:
        t0 = time.perf_counter()
        box = self.initial_box()
        if box is None:
            return BoundResult("proved", 0, 0, -math.inf, -math.inf, None, None,
                               time.perf_counter() - t0, "the slab misses the box")
        heap: list = []
        count = 0
        mv_count = 0
        level_count = 0
        worst_rel = -math.inf
        seq = 0

        def push(lo, hi) -> BoundResult | None:
            nonlocal count, mv_count, level_count, worst_rel, seq
            count += 1
            box = self.contract(lo, hi)
            if box is None:
                return None
            lo, hi = box
            res = self.evaluate(lo, hi)
            if res is None:
                return None
            bound, rel, how, k = res
            if bound <= 0:
                mv_count += how == "mv"
                level_count += how == "level"
                worst_rel = max(worst_rel, rel)
                return None
            c = tuple(float(v) for v in 0.5 * (lo + hi))
            if k == -1:
                return self._result("disproved", count, mv_count, rel, c, t0,
                                    "a box centre violates the bound in rigorous arithmetic")
            if k == -2 or not _splittable(lo[k], hi[k]):
                return self._result("undecided", count, mv_count, rel, c, t0,
                                    "a box too small to split is not decided" + self._why())
            seq += 1
            heapq.heappush(heap, (-bound, seq, lo, hi, k, rel))
            return None

        out = push(*box)
        if out is not None:
            return out
        # the adaptive budget: rounds of GROWTH x the boxes while the boxes left shrink (in
        # number or in their worst bound); every round continues the same best-first search,
        # so a proof is a proof of the same claim and nothing is ever rounded up
        cap = max(int(self.t.budget), int(self.t.max_boxes or 0))
        limit = min(int(self.t.budget), cap)
        rounds: list[tuple[int, int, float]] = []
        last = (len(heap), -heap[0][0]) if heap else (0, 0.0)
        while heap:
            if count >= limit:
                und, worst = len(heap), -heap[0][0]
                stop = ""
                if count >= cap:
                    stop = "cap"
                elif not (und < last[0] or worst < STALL * last[1]):
                    stop = "stalled"
                elif self.best[0] > 1.0 or (not rounds and self.sampled()[0] > 1.0):
                    stop = "attained"
                rounds.append((count, und, float(worst)))
                if stop:
                    return self._undecided(heap, count, mv_count, t0, rounds, stop, cap)
                last = (und, worst)
                limit = min(cap, GROWTH * limit)
            _, _, lo, hi, k, _ = heapq.heappop(heap)
            mid = 0.5 * (lo[k] + hi[k])
            hi1, lo2 = hi.copy(), lo.copy()
            hi1[k] = mid
            lo2[k] = mid
            for a, b in ((lo, hi1), (lo2, hi)):
                out = push(a, b)
                if out is not None:
                    return out
        return BoundResult("proved", count, mv_count, worst_rel, self.best[0], self.best[1],
                           None, time.perf_counter() - t0, level_boxes=level_count)

    def _undecided(self, heap, count, mv_count, t0, rounds, stop, cap) -> BoundResult:
        """The budget's failure: the worst box left, how many are left, and the sup's bracket."""
        _, _, lo, hi, _, rel = heap[0]
        c = tuple(float(v) for v in 0.5 * (lo + hi))
        upper = 1.0 + max(e[5] for e in heap)
        why = {"cap": f"the cap of {cap} boxes reached",
               "stalled": "the boxes left stopped shrinking (neither fewer nor a smaller worst "
                          "bound over the last round)",
               "attained": "a point of the slab exceeds the bound in floating point"}[stop]
        grown = f" in {len(rounds)} rounds" if len(rounds) > 1 else ""
        res = self._result("undecided", count, mv_count, rel, c, t0,
                           f"budget of {count} boxes spent{grown}, {len(heap)} undecided "
                           f"({why})" + self._why())
        return BoundResult(res.status, res.boxes, res.mean_value_boxes, res.slack, res.attained,
                           res.attained_at, res.point, time.perf_counter() - t0, res.reason,
                           len(heap), float(upper), tuple(rounds), stop, int(cap))

    def _why(self) -> str:
        if self.t.origin and not self.zero_ok:
            return ("; f(0) - C_0 is not exactly 0, so ||e_0|| <= a ||xbar|| cannot hold at "
                    "xbar = 0 (no mean-value form)")
        return ""

    def _result(self, status, count, mv_count, rel, point, t0, reason) -> BoundResult:
        ratio, at = self.best
        r2, at2 = self.sampled()
        if r2 > ratio:
            ratio, at = r2, at2
        slack = ratio - 1.0 if ratio > 1.0 else rel
        return BoundResult(status, count, mv_count, float(slack), float(ratio), at, point,
                           time.perf_counter() - t0, reason)

    # ------------------------------------------------------------------ attained ratio
    def sampled(self, points: int = 4096, seed: int = 0) -> tuple[float, tuple | None]:
        """The largest ||e|| / (a ||xbar|| + b) at sampled points of the slab (floats; a
        lower bound of the sup, for the report), refined by a pattern search."""
        box = self.initial_box()
        if box is None:
            return -math.inf, None
        lo, hi = box
        N = self.N
        fn = sp.lambdify(self.t.symbols, self.e_exprs, modules="numpy")
        rng = np.random.default_rng(seed)
        pts = [lo + (hi - lo) * rng.random((points, N))]
        if N <= 10:
            corners = np.array([[hi[k] if (mask >> k) & 1 else lo[k] for k in range(N)]
                                for mask in range(2 ** N)])
            pts.append(corners)
            for k in range(N):      # the face centres and the centre
                p = np.tile(0.5 * (lo + hi), (2, 1))
                p[0, k], p[1, k] = lo[k], hi[k]
                pts.append(p)
            # along the axes (the ratio is often worst where the other coordinates vanish)
            ax = np.clip(np.zeros(N), lo, hi)
            for k in range(N):
                p = np.tile(ax, (65, 1))
                p[:, k] = np.linspace(lo[k], hi[k], 65)
                pts.append(p)
        P = np.vstack(pts)
        th = np.asarray(self.t.theta, float)
        a, b = float(self.t.a), float(self.t.b)

        def ratio(Z):
            s = Z @ th
            ok = (s >= self.t.sigma[0]) & (s <= self.t.sigma[1])
            with np.errstate(all="ignore"):
                cols = fn(*Z.T)
                E = np.stack([np.broadcast_to(np.asarray(v, float), (Z.shape[0],))
                              for v in cols], axis=1)
                ne = np.linalg.norm(E, axis=1)
                den = a * np.linalg.norm(Z, axis=1) + b
                r = np.where(den > 0, ne / np.where(den > 0, den, 1.0),
                             np.where(ne > 0, np.inf, 0.0))
            r = np.where(ok & np.isfinite(ne), r, -np.inf)
            return r

        r = ratio(P)
        order = np.argsort(-r)[:5]
        best_r, best_p = -math.inf, None
        for i in order:
            p, v = P[i].copy(), float(r[i])
            step = 0.25 * (hi - lo)
            for _ in range(40):
                cand = []
                for k in range(N):
                    for sgn in (-1.0, 1.0):
                        q = p.copy()
                        q[k] = min(max(q[k] + sgn * step[k], lo[k]), hi[k])
                        cand.append(q)
                C = np.array(cand)
                rc = ratio(C)
                j = int(np.argmax(rc))
                if rc[j] > v:
                    p, v = C[j], float(rc[j])
                else:
                    step = 0.5 * step
            if v > best_r:
                best_r, best_p = v, tuple(float(x) for x in p)
        return best_r, best_p


def _splittable(lo: float, hi: float) -> bool:
    mid = 0.5 * (lo + hi)
    return lo < mid < hi


def _run_task(task: SlabTask) -> BoundResult:
    """Module-level entry point (picklable by reference) for one slab."""
    if not (math.isfinite(task.a) and math.isfinite(task.b) and task.a >= 0 and task.b >= 0):
        # the forms bound sup (||e|| - a ||xbar||) with min ||xbar|| (a >= 0) and the level
        # form squares the right-hand side (>= 0): a negative or NaN pair is never decided
        return BoundResult("undecided", 0, 0, math.inf, math.nan, None, None, 0.0,
                           f"the pair (a, b) = ({task.a:.6g}, {task.b:.6g}) is not finite and "
                           ">= 0: the interval proof decides ||e|| <= a ||xbar|| + b only then")
    try:
        return Prover(task).run()
    except (ValueError, TypeError, ZeroDivisionError) as exc:
        return BoundResult("undecided", 0, 0, math.inf, math.nan, None, None, 0.0,
                           f"cannot evaluate the error in interval arithmetic: {exc}")


def prove_bound(f: Sequence[sp.Expr], symbols: Sequence[sp.Symbol], Abar, C, lower, upper,
                theta, sigma: tuple[float, float], a: float, b: float, *,
                origin: bool = False, budget: int = DEFAULT_BUDGET,
                max_boxes: int | None = None) -> BoundResult:
    """Prove ``||f(xbar) - Abar xbar - C||_2 <= a ||xbar||_2 + b`` on the slab
    ``sigma[0] <= theta^T xbar <= sigma[1]`` of the box ``[lower, upper]``.

    ``budget`` boxes first; with ``max_boxes`` above it, the adaptive budget goes on in rounds
    of :data:`GROWTH` x the boxes while the boxes left shrink, up to ``max_boxes`` (None: one
    round of ``budget``).

    ``origin``: the slab holds the origin and ``b = 0`` (the mean-value form is used near 0;
    it needs ``f(0) - C = 0`` exactly). Floats (in ``f`` and the arrays) are taken as the exact
    binary values they hold.
    """
    syms = tuple(symbols)
    fx = tuple(exact(sp.sympify(e)) for e in f)
    jac = tuple(tuple(sp.diff(e, s) for s in syms) for e in fx)
    task = SlabTask(fx, jac, syms, np.atleast_2d(np.asarray(Abar, float)),
                    np.atleast_1d(np.asarray(C, float)), np.asarray(lower, float),
                    np.asarray(upper, float), np.asarray(theta, float),
                    (float(sigma[0]), float(sigma[1])), float(a), float(b), bool(origin),
                    int(budget), int(max_boxes or 0))
    return _run_task(task)


# ============================================================================ the record

@dataclass(frozen=True, eq=False)
class RecordPalm:
    """The model of a design.json re-derived from its text, next to what the record stores.

    ``f`` and ``jacobian`` are exact (every float of the parsed expression as its rational).
    ``derived[i]`` holds the re-derived ``A, B, C`` (at ``slabs[i].operating_point``) and
    ``Q, f`` (eq. ``par3``, from ``partition``); ``stored[i]`` the record's.
    """

    states: tuple[str, ...]
    inputs: tuple[str, ...]
    symbols: tuple[sp.Symbol, ...]
    f: tuple[sp.Expr, ...]
    jacobian: tuple[tuple[sp.Expr, ...], ...]
    lower: np.ndarray
    upper: np.ndarray
    theta: np.ndarray
    breakpoints: np.ndarray
    stored: tuple[dict, ...]
    derived: tuple[dict, ...]
    eps: tuple[tuple[float, float], ...]
    rows: tuple[int, ...] | None
    mode: str

    @property
    def n(self) -> int:
        return len(self.states)

    @property
    def N(self) -> int:
        return len(self.symbols)


def _eval30(e: sp.Expr, subs: dict) -> float:
    v = e.xreplace(subs) if subs else e
    return float(sp.N(v, 30))




def palm_from_record(data: dict) -> RecordPalm:
    """Re-parse ``system.parameters``/``system.dynamics`` and re-derive every slab's PALM
    (eq. ``pls``) at its stored operating point, and its (Q_i, f_i) (eq. ``par3``) from
    ``partition``. Raises KeyError/ValueError/TypeError or a SpecError on a malformed record."""
    from .spec import parse_dynamics

    system = data["system"]
    states = tuple(str(s) for s in system["states"])
    inputs = tuple(str(s) for s in system["inputs"])
    params = [(str(p["name"]), p["expr"]) for p in system["parameters"]]
    dyn = system["dynamics"]
    texts = [dyn[s] for s in states] if isinstance(dyn, dict) else list(dyn)
    if len(texts) != len(states):
        raise ValueError(f"system.dynamics has {len(texts)} entries for {len(states)} states")
    # decimal literals as exact rationals *before* SymPy evaluates anything, so that a
    # parameter defined as an expression of others (an equilibrium input, say) stays exact
    # and f(0) = 0 holds exactly where the spec's algebra makes it so
    symbols, exprs = parse_dynamics(states, inputs,
                                    [(k, rational_text(str(v))) for k, v in params],
                                    [rational_text(str(t)) for t in texts])
    f = tuple(exact(e) for e in exprs)
    jac = tuple(tuple(sp.diff(e, s) for s in symbols) for e in f)
    n, N = len(states), len(symbols)
    lower = np.asarray(data["region"]["lower"], float)
    upper = np.asarray(data["region"]["upper"], float)
    theta = np.asarray(data["partition"]["theta"], float)
    bps = np.asarray(data["partition"]["breakpoints"], float).ravel()
    raw = data["slabs"]
    t2 = data["certificate"]["theorem2"]
    eps = tuple((float(p[0]), float(p[1])) for p in t2["eps"])
    rows = t2.get("rows")
    rows = None if rows is None else tuple(int(r) for r in rows)
    stored, derived = [], []
    for i, s in enumerate(raw):
        op = np.asarray(s["operating_point"], float).ravel()
        if op.shape != (N,):
            raise ValueError(f"slabs[{i}].operating_point has {op.size} entries, expected {N}")
        subs = {sym: _rat(v) for sym, v in zip(symbols, op)}
        J = np.array([[_eval30(jac[k][j], subs) for j in range(N)] for k in range(n)])
        fo = np.array([_eval30(f[k], subs) for k in range(n)])
        # C = f(op) - J op, in 30 digits before rounding
        Cs = [_eval30(f[k].xreplace(subs) - sum((jac[k][j].xreplace(subs) * subs[symbols[j]]
                                                for j in range(N)), sp.Integer(0)), {})
              for k in range(n)]
        entry = {"A": J[:, :n], "B": J[:, n:], "C": np.array(Cs), "f(op)": fo,
                 "Jop": J @ op, "op": op}
        if i + 1 < bps.size:
            lo, hi = float(bps[i]), float(bps[i + 1])
            w = hi - lo
            entry.update({"Q": (2.0 * theta / w).reshape(1, -1), "f": -(hi + lo) / w,
                          "lower": lo, "upper": hi, "contains_origin": lo < 0.0 < hi})
        derived.append(entry)
        stored.append({"A": np.asarray(s["A"], float).reshape(n, n),
                       "B": np.asarray(s["B"], float).reshape(n, N - n),
                       "C": np.asarray(s["C"], float).reshape(n),
                       "Q": np.asarray(s["Q"], float).reshape(1, -1), "f": float(s["f"]),
                       "lower": float(s["lower"]), "upper": float(s["upper"]),
                       "theta": np.asarray(s.get("theta", theta), float).ravel(),
                       "contains_origin": bool(s["contains_origin"])})
    mode = str((data.get("bounds") or {}).get("mode"))
    return RecordPalm(states, inputs, tuple(symbols), f, jac, lower, upper, theta, bps,
                      tuple(stored), tuple(derived), eps, rows, mode)


def _gap(stored: np.ndarray, derived: np.ndarray, scale: float) -> float:
    stored = np.asarray(stored, float)
    derived = np.asarray(derived, float)
    if stored.shape != derived.shape:
        return math.inf
    d = float(np.max(np.abs(stored - derived))) if stored.size else 0.0
    if d == 0.0:
        return 0.0
    return d / scale if scale > 0 else math.inf


def palm_checks(rp: RecordPalm) -> list[LmiCheck]:
    """``proof.partition`` and one ``proof.palm`` row per slab (value: the largest relative
    gap between stored and re-derived numbers; ok when <= PALM_RTOL)."""
    out = []
    L = len(rp.stored)
    bps, theta, lower, upper = rp.breakpoints, rp.theta, rp.lower, rp.upper
    lo_box = float(np.sum(np.minimum(theta * lower, theta * upper)))
    hi_box = float(np.sum(np.maximum(theta * lower, theta * upper)))
    scale = max(1.0, abs(lo_box), abs(hi_box))
    why = []
    if bps.size != L + 1:
        why.append(f"{bps.size} breakpoints for {L} slabs")
    if not np.all(np.isfinite(bps)) or not np.all(np.diff(bps) > 0):
        why.append("breakpoints do not strictly increase")
    if theta.shape != lower.shape or not np.any(theta != 0):
        why.append("theta must be a nonzero vector over xbar")
    gap = math.inf
    if not why:
        gap = max(float(bps[0]) - lo_box, hi_box - float(bps[-1])) / scale
        if gap > PALM_RTOL:
            why.append(f"breakpoints [{bps[0]:.6g}, {bps[-1]:.6g}] do not cover theta^T xbar "
                       f"over the box [{lo_box:.6g}, {hi_box:.6g}]")
    origins = sum(1 for s in rp.stored if s["contains_origin"])
    if origins != 1:
        why.append(f"{origins} slabs marked contains_origin (exactly one must be)")
    out.append(LmiCheck("proof.partition", None, float(gap if not why else max(gap, 1.0)),
                        not why, None,
                        "; ".join(why) or f"{L + 1} increasing breakpoints cover theta^T xbar "
                        f"over the box [{lo_box:.6g}, {hi_box:.6g}]"))
    names = rp.symbols
    for i, (s, d) in enumerate(zip(rp.stored, rp.derived)):
        gaps: dict[str, float] = {}
        sAB = max(float(np.max(np.abs(d["A"]))), float(np.max(np.abs(d["B"])))
                  if d["B"].size else 0.0)
        sAB = sAB if sAB > 0 else 1.0
        gaps["A"] = _gap(s["A"], d["A"], sAB)
        gaps["B"] = _gap(s["B"], d["B"], sAB)
        sC = max(float(np.max(np.abs(d["C"]))), float(np.max(np.abs(d["f(op)"]))),
                 float(np.max(np.abs(d["Jop"]))))
        gaps["C"] = _gap(s["C"], d["C"], sC)
        if "Q" in d:
            gaps["Q"] = _gap(s["Q"], d["Q"], max(1.0, float(np.max(np.abs(d["Q"])))))
            gaps["f"] = _gap(s["f"], d["f"], max(1.0, abs(d["f"])))
            gaps["lower/upper"] = max(_gap(s["lower"], d["lower"], max(1.0, abs(d["lower"]))),
                                      _gap(s["upper"], d["upper"], max(1.0, abs(d["upper"]))))
            gaps["theta"] = _gap(s["theta"], theta, max(1.0, float(np.max(np.abs(theta)))))
            gaps["contains_origin"] = 0.0 if s["contains_origin"] == d["contains_origin"] \
                else math.inf
        else:
            gaps["partition"] = math.inf
        bad = {k: v for k, v in gaps.items() if not v <= PALM_RTOL}
        worst = max(gaps.values())
        at = ", ".join(f"{nm}={v:.6g}" for nm, v in zip(names, d["op"]))
        if bad:
            detail = (f"slabs[{i}]: " + "; ".join(
                f"{k} differs from the re-derivation by {v:.3g} (relative)" for k, v in bad.items())
                + f" (A/B/C = df/dx, df/du, f - J xbar* of system.dynamics at {at}; Q/f/lower/"
                "upper from partition, eq. par3)")
        else:
            detail = (f"A/B/C re-derived from system.dynamics at {at} (eq. pls), Q/f from the "
                      "breakpoints (eq. par3): agree")
        out.append(LmiCheck("proof.palm", i, float(worst), not bad, None, detail))
    return out


#: An excluded row's residual counts as the rounding of the stored coefficients (not as model
#: error) when every coefficient is within this relative size of the coefficient it rounds.
ROUNDING_RESIDUAL = 1e-12


def _affine_residual(ek: sp.Expr, symbols, Abar_row, C_k) -> tuple[float, float] | None:
    """``(delta, beta)`` with ``|e_k| <= delta ||xbar|| + beta`` when the residual is affine with
    coefficients at the level of the stored floats' rounding; None otherwise."""
    if not ek.is_polynomial(*symbols) or sp.Poly(ek, *symbols).total_degree() > 1:
        return None
    coeffs = [sp.Rational(ek.coeff(x)) for x in symbols]
    beta = abs(sp.Rational(ek.subs({x: 0 for x in symbols})))
    refs = [abs(float(v)) for v in Abar_row] + [abs(float(C_k))]
    for c, ref in zip(coeffs + [beta], refs):
        if abs(float(c)) > ROUNDING_RESIDUAL * max(1.0, ref):
            return None
    delta = math.sqrt(float(sum(c * c for c in coeffs))) * (1.0 + 1e-12)
    return delta, float(beta) * (1.0 + 1e-12)


def _zero_rows(rp: RecordPalm, i: int) -> tuple[list[int], tuple[float, float]]:
    """Rows outside ``theorem2.rows`` whose error e_i is not identically 0 (exactly), and the
    summed ``(delta, beta)`` of those whose residual is only the rounding of the stored A/B/C
    (an affine ``1/5`` stored as the double ``0.2``): :func:`_rounding_covered` decides those."""
    if rp.rows is None:
        return [], (0.0, 0.0)
    s = rp.stored[i]
    Abar = np.hstack([s["A"], s["B"]])
    bad = []
    delta = beta = 0.0
    for k in sorted(set(range(rp.n)) - set(rp.rows)):
        ek = rp.f[k] - sum((_rat(Abar[k, j]) * rp.symbols[j] for j in range(rp.N)),
                           sp.Integer(0)) - _rat(s["C"][k])
        ek = sp.expand(ek) if ek.is_polynomial(*rp.symbols) else ek
        if ek == 0 or sp.simplify(ek) == 0:
            continue
        try:
            X = [_ball(float(a), float(b)) for a, b in zip(rp.lower, rp.upper)]
            v = _Tape([ek], rp.symbols)(X)[0]
            if v.is_zero():
                continue
        except (ValueError, TypeError, ZeroDivisionError):
            pass
        rounding = _affine_residual(ek, rp.symbols, Abar[k], s["C"][k])
        if rounding is None:
            bad.append(k)
        else:
            delta, beta = math.hypot(delta, rounding[0]), beta + rounding[1]
    return bad, (delta, beta)


def _rounding_covered(data: dict, rp: RecordPalm, delta: float, beta: float) -> str | None:
    """Whether the LMI margin and gamma absorb a rounding residual ``|e| <= delta ||xbar|| +
    beta`` in the rows left out of the error channel; None if so, else why not.

    Theorem 2's blocks hold with ``block <= -margin I`` (scaled), so the sliding motion has
    ``Vdot <= -margin (||xbar_z||^2 + 1)`` (the Schur complement keeps the margin); the residual
    adds at most ``2 ||T P R1|| (delta ||T|| + beta) (||xbar_z||^2 + 1)``. In Theorem 1 it adds
    ``||S_x|| (delta r + beta)`` to ``sdot``, which gamma must dominate (r = max ||xbar||).
    """
    cert = data["certificate"]
    h = np.asarray(cert["scaling"], float)
    P = np.asarray(cert["theorem2"]["P"], float)
    S = np.asarray(data["gains"]["S"], float)
    margin, gamma = float(cert["margin"]), float(data["gains"]["gamma"])
    n = rp.n
    T = np.diag(h)
    lmi = 2.0 * float(np.linalg.norm(T @ P[:, :n], 2)) * (delta * float(np.max(h)) + beta)
    r = float(np.linalg.norm(np.maximum(np.abs(rp.lower), np.abs(rp.upper))))
    reach = float(np.linalg.norm(S[:, :n], 2)) * (delta * r + beta)
    if lmi < margin and reach < gamma:
        return None
    return (f"the residual adds {lmi:.3g} to the LMIs (margin {margin:.3g}) and {reach:.3g} to "
            f"sdot (gamma {gamma:g})")


def _fmt(p) -> str:
    return "(" + ", ".join(f"{v:.6g}" for v in p) + ")"


def _eps_row(rp: RecordPalm, i: int, res: BoundResult, bad_rows: list[int],
             rounding: str = "") -> LmiCheck:
    a, b = rp.eps[i]
    s = rp.stored[i]
    names = [str(x) for x in rp.symbols]
    origin = bool(s["contains_origin"])
    if origin:
        where = f"||e_0|| <= {a:.6g} ||xbar|| (origin slab, eps_f0; b = 0)"
        pair = f"eps_f0 {a:.6g}"
    else:
        where = f"||e|| <= {a:.6g} ||xbar|| + {b:.6g}"
        pair = f"eps pair ({a:.6g}, {b:.6g})"
    method = (f"interval branch and bound (arb), {res.boxes} boxes"
              + (f", {res.mean_value_boxes} by the mean-value form" if res.mean_value_boxes
                 else "")
              + (f", {res.level_boxes} by the level form and the monotonicity test"
                 if res.level_boxes else ""))
    att = ""
    if res.attained_at is not None and math.isfinite(res.attained):
        pt = ", ".join(f"{nm}={v:.4g}" for nm, v in zip(names, res.attained_at))
        rhs = "eps_f0 ||xbar||" if origin else "a ||xbar|| + b"
        att = f"||e|| reaches {res.attained:.4g}x {rhs} at ({pt})"
    if bad_rows:
        return LmiCheck("proof.eps", i, math.inf, False, None,
                        f"rows {bad_rows} are outside theorem2.rows {list(rp.rows or ())} but "
                        f"e_{i} does not vanish there identically{rounding}")
    if res.proved:
        slack = res.slack if math.isfinite(res.slack) else 0.0
        detail = (f"proved {where} on slab {i} from system.dynamics ({method}; the enclosure "
                  f"stays {100 * -slack:.3g} % below the bound)")
        if att:
            detail += f"; {att}"
        detail += rounding
        return LmiCheck("proof.eps", i, float(min(slack, 0.0)), True, None, detail)
    mode = "" if rp.mode == "certified" else f" ({rp.mode} eps, not bounds)"
    if res.status == "disproved" or res.attained > 1.0:
        detail = f"the {pair} of slab {i}{mode} is below the error: {att}"
        if res.status == "disproved" and res.point is not None:
            detail += f"; counterexample (rigorous) at the box centre {_fmt(res.point)}"
        detail += f"; {method}"
    else:
        detail = (f"not proved{mode}: {res.reason}; {where} on slab {i} is undecided at the "
                  f"box centre {_fmt(res.point) if res.point is not None else '?'} (its "
                  f"enclosure exceeds the bound by up to {res.slack:.3g} relative)")
        if att:
            detail += f"; {att}"
        detail += f"; {method}"
        if res.undecided:
            detail += _budget_advice(res, "eps_f0" if origin else "the eps pair")
    return LmiCheck("proof.eps", i, float(res.slack), False, None, detail)


def _round_up(n: float) -> int:
    """``n`` rounded up to two significant digits."""
    n = max(1, math.ceil(n))
    step = 10 ** max(0, len(str(n)) - 2)
    return -(-n // step) * step


def suggested_max_boxes(res: BoundResult) -> int:
    """A ``--max-boxes`` for a slab the cap left undecided: the rounds the undecided count's
    last-round shrink needs to reach 0 (two more rounds when it did not shrink), at most four
    more rounds, above the cap."""
    more = 2
    if len(res.rounds) >= 2:
        (_, u0, _), (_, u1, _) = res.rounds[-2], res.rounds[-1]
        if 0 < u1 < u0:
            more = min(4, max(1, math.ceil(math.log(u1) / -math.log(u1 / u0))))
    return _round_up(max(res.boxes, res.max_boxes) * GROWTH ** more)


def _budget_advice(res: BoundResult, name: str) -> str:
    """How close the eps are to the sup, and what to do, for a slab the budget left undecided."""
    out = ""
    if math.isfinite(res.attained) and res.attained > 0:
        out = (f"; {name} is {1.0 / res.attained:.4g}x the largest error found on the slab "
               f"(attained {res.attained:.4g}x the bound)")
        if math.isfinite(res.upper):
            out += (f" and the {res.undecided} boxes left bound the error by {res.upper:.4g}x "
                    f"the bound: the sup of the error is within [{res.attained:.4g}, "
                    f"{res.upper:.4g}] x the bound")
        out += ", too close for this budget"
    redesign = ("re-design so the eps leave more room above the error (`ismpc-gen design` with "
                "more slabs, or a smaller box)")
    if res.stop == "cap":
        out += (f"; to go on: `ismpc-gen certify DIR --max-boxes {suggested_max_boxes(res)}` "
                "(the time grows with the boxes), or " + redesign)
    elif res.stop == "stalled":
        out += ("; more boxes will not help (the enclosure stopped tightening over a round of "
                f"{GROWTH}x the boxes): " + redesign)
    else:
        out += "; " + redesign
    return out


def _tasks(rp: RecordPalm, budget: int, max_boxes: int) -> list[SlabTask]:
    out = []
    for i, s in enumerate(rp.stored):
        a, b = rp.eps[i]
        lo = float(rp.breakpoints[i])
        hi = float(rp.breakpoints[i + 1])
        origin = bool(s["contains_origin"])
        # Theorem 2's origin block uses eps_f0 alone: there the claim is ||e_0|| <= a ||xbar||
        out.append(SlabTask(rp.f, rp.jacobian, rp.symbols, np.hstack([s["A"], s["B"]]),
                            s["C"], rp.lower, rp.upper, rp.theta, (lo, hi), a,
                            0.0 if origin else b, origin, int(budget), int(max_boxes)))
    return out


def check_max_boxes(max_boxes) -> int:
    """``max_boxes`` as a positive int (None: :data:`DEFAULT_MAX_BOXES`); ValueError if not."""
    if max_boxes is None:
        return DEFAULT_MAX_BOXES
    if isinstance(max_boxes, bool) or not isinstance(max_boxes, (int, np.integer)) \
            or max_boxes <= 0:
        raise ValueError(f"max_boxes must be a positive integer, got {max_boxes!r}")
    return int(max_boxes)


def prove_design(data: dict, *, progress=None, budget: int = DEFAULT_BUDGET,
                 executor=None, max_boxes: int | None = None) -> tuple[LmiCheck, ...]:
    """Prove the error model of a design.json from ``system.dynamics`` alone.

    Returns ``proof.partition``, ``proof.palm`` (per slab) and ``proof.eps`` (per slab) rows;
    see the module docstring. A malformed record gives one failing ``proof.palm`` row.
    ``executor``: anything with ``map(fn, items)`` in item order (e.g.
    :class:`ismpc_gen.executor.LocalExecutor`); serial when None (results are identical).
    ``budget``: boxes per slab in the first round; ``max_boxes``: the adaptive budget's cap per
    slab (None: :data:`DEFAULT_MAX_BOXES`; a cap below ``budget`` lowers the first round): a
    slab left undecided goes on with :data:`GROWTH` x the boxes while the boxes left shrink.
    """
    from .progress import SILENT

    progress = progress or SILENT
    cap = check_max_boxes(max_boxes)
    budget = min(int(budget), cap)
    try:
        rp = palm_from_record(data)
        rows = palm_checks(rp)
        L = len(rp.stored)
        if len(rp.eps) != L or rp.breakpoints.size != L + 1:
            raise ValueError(f"{len(rp.eps)} eps pairs and {rp.breakpoints.size} breakpoints "
                             f"for {L} slabs")
        if rp.rows is not None and (not rp.rows or any(r < 0 or r >= rp.n for r in rp.rows)):
            raise ValueError(f"theorem2.rows {list(rp.rows)} are not row indices")
        tasks = _tasks(rp, budget, cap)
    except (KeyError, ValueError, TypeError, IndexError, AttributeError, SpecError) as exc:
        # a malformed record is a failing row, not a crash
        what = f"missing key {exc.args[0]!r}" if isinstance(exc, KeyError) else str(exc)
        return (LmiCheck("proof.palm", None, math.inf, False, None,
                         f"the model cannot be re-derived from the record: {what}"),)
    results: list[BoundResult] = []
    with progress.task("interval proof of the eps", total=len(tasks)) as bar:
        it = map(_run_task, tasks) if executor is None else executor.map(_run_task, tasks)
        for i, res in enumerate(it):
            results.append(res)
            bar.update(f"interval proof of the eps: slab {i} {res.status}")
            bar.advance()
    for i, res in enumerate(results):
        bad, (delta, beta) = _zero_rows(rp, i)
        note = ""
        if delta > 0.0 or beta > 0.0:
            why = _rounding_covered(data, rp, delta, beta)
            if why is None and beta > 0.0 and rp.stored[i]["contains_origin"]:
                why = "an offset on the origin slab, whose block has no constant term"
            if why is None:
                note = (f"; the rows left out of the error channel are exact up to the rounding "
                        f"of the stored coefficients (|e| <= {delta:.3g} ||xbar|| + {beta:.3g}), "
                        "which the LMI margin and gamma absorb")
            else:
                bad, note = bad or sorted(set(range(rp.n)) - set(rp.rows or ())), f" ({why})"
        rows.append(_eps_row(rp, i, res, bad, note))
    return tuple(rows)


def _jsonable(obj):
    if isinstance(obj, np.ndarray):
        return obj.tolist()
    if isinstance(obj, np.generic):
        return obj.item()
    raise TypeError(f"{type(obj).__name__} is not JSON serialisable")


def design_proof(tree: dict, progress=None) -> tuple[LmiCheck, ...]:
    """Exactly the interval proof ``ismpc-gen certify DIR`` runs (same rows, same default
    budget and cap: :func:`prove_design` on the tree as design.json holds it, which is what
    :func:`ismpc_gen.certify.prove` runs): a design whose rows all hold here passes
    ``certify``'s proof. For the design stage, before
    it records "certified for the plant". ``tree``: the design.json tree (numpy values are
    taken as the JSON numbers they are written as)."""
    import json

    data = json.loads(json.dumps(tree, default=_jsonable))
    return tuple(prove_design(data, progress=progress))
