"""Approximation-error bounds of the PALM (paper eq. ``erro1``).

For the origin slab, eps_f0 >= sup ||e_0(xbar)|| / ||xbar||. For the other slabs j, a pair
(eps_f, eps_g) with ||e_j(xbar)|| <= eps_f ||xbar|| + eps_g on every slab. All sups are over the
slab intersected with the box, with ``e_i(xbar) = f(x, u) - A_i x - B_i u - C_i``.

- lower bounds: CasADi + IPOPT maximisation, multistart from the vertices, the operating point,
  the slab centre and seeded random points; the best point is re-evaluated in ball arithmetic
  (python-flint ``arb``) and the lower end of that enclosure is reported;
- upper bounds: interval branch and bound in ``arb`` ball arithmetic, with the mean-value
  (centred) form against the dependency effect. On the origin slab the ratio's singularity at 0
  is handled through ``e_0(xbar) = int_0^1 (J(t xbar) - [A_0 B_0]) dt . xbar``: on a box X,
  ``||e_0||/||xbar|| <= sup_{z in hull(X u {0})} ||J(z) - [A_0 B_0]||_2`` (matrix 2-norm enclosed
  by min(Frobenius, sqrt(||.||_1 ||.||_inf))), which needs ``f(0) = 0`` (Assumption 2.1);
- the (eps_f, eps_g) trade-off curve by cutting planes: the valid set
  ``{(a, b) >= 0: ||e(xbar)|| <= a ||xbar|| + b on every slab}`` is convex; an LP in (a, b)
  solved by piqp keeps one cut per known point, CasADi supplies the most violated point for the
  current (a, b), and the chosen pair is certified by a branch and bound of
  ``max(||e|| - a ||xbar|| - b) <= 0`` after adding a small margin to b.

Choice of the pair (``eps_split = "tradeoff"``): minimise ``a * R + b`` on the valid set with
``R = sup||e|| / sup(||e||/||xbar||)`` over the non-origin slabs (so the objective is
``a / amax + b / bmax`` up to a factor, and the chosen pair is never worse in it than the paper's
split ``(amax/2, bmax/2)``, which lies on ``a / amax + b / bmax = 1``). ``R`` can be overridden
by a ``DesignOptions.eps_weight`` field when the spec has one. ``eps_split = "paper"`` takes the
paper's half/half split (eq. ``norm11``/``re``) of the two certified sups.

Cost: in "sampled" and "explicit" modes the brackets only inform the report, so they use a
tolerance of at least ``CHEAP_TOLERANCE`` and skip the trade-off curve.

CasADi, piqp and flint objects never leave this module.
"""

from __future__ import annotations

import heapq
import math
import time
from collections.abc import Sequence
from dataclasses import dataclass
from itertools import product

import numpy as np
import sympy as sp
from flint import arb

from .errors import InputError
from .model import Palm, Slab
from .progress import SILENT, Progress

MODES = ("certified", "sampled", "explicit")
SPLITS = ("tradeoff", "paper")
SEED = 20240917          # fixed seed of the random multistart points
RANDOM_STARTS = 8        # random IPOPT starts per slab and objective
ASPECT = 8               # largest ratio of relative side lengths of a branch-and-bound box
MAX_SPLITS = 40_000      # branch-and-bound budget (bisections) per sup
SCREEN_POINTS = 400      # random points screened for extra starts
IPOPT_STARTS = 8         # IPOPT starts besides the operating point and the centre
CHEAP_TOLERANCE = 0.05   # bracket tolerance floor in "sampled" and "explicit" modes
SAMPLED_POINTS = 5       # grid points per dimension in "sampled" mode (vertices included)


@dataclass(frozen=True)
class Bracket:
    """lower <= true sup <= upper. ``argmax`` is the xbar that attains ``lower``."""

    lower: float
    upper: float
    argmax: tuple[float, ...] | None = None
    seconds: float = 0.0
    evaluations: int = 0          # CasADi/IPOPT function and derivative evaluations
    boxes: int = 0                # interval boxes evaluated by the branch and bound
    converged: bool = True        # False when the budget ran out before the tolerance

    @property
    def gap(self) -> float:
        """Relative gap (upper - lower) / upper (0 when both are 0)."""
        return 0.0 if self.upper == 0 else (self.upper - self.lower) / self.upper


@dataclass(frozen=True)
class EpsValue:
    """One eps used by the design: ``value`` in use, with its bracket and how it was chosen.

    ``method`` is one of "certified", "sampled", "explicit".
    """

    value: float
    lower: float | None
    upper: float | None
    method: str


@dataclass(frozen=True)
class SlabBounds:
    """The brackets of one slab (eq. ``erro1``) and the (eps_f, eps_g) pair used on it.

    Without ``DesignOptions.per_slab_eps`` the pair is the global one (valid on every slab).
    """

    index: int
    error_ratio: Bracket                 # sup ||e|| / ||xbar|| on the slab
    error_abs: Bracket | None            # sup ||e|| on the slab; None for the origin slab
    eps_f: float                         # the per-slab pair used (certified: on the curve)
    eps_g: float                         # 0 for the origin slab; eps_f is eps_f0 there


@dataclass(frozen=True)
class Bounds:
    """The bounds stage's record: per-slab brackets and the eps values the design will use."""

    palm: Palm
    mode: str                            # "certified" | "sampled" | "explicit"
    slabs: tuple[SlabBounds, ...]
    eps_f0: EpsValue
    eps_f: EpsValue
    eps_g: EpsValue
    tradeoff: tuple[tuple[float, float], ...] = ()   # (eps_f, eps_g) points on the curve
    seconds: float = 0.0
    split: str = "tradeoff"              # how (eps_f, eps_g) was chosen: "tradeoff" | "paper"
    weight: float = 0.0                  # R in "minimise eps_f * R + eps_g"
    tolerance: float = 0.01              # relative gap the brackets were computed to
    evaluations: int = 0                 # CasADi evaluations over the whole stage


# =============================================================================== ball arithmetic

def _up(x) -> float:
    """The smallest double >= every point of the ball ``x`` (inf when not finite)."""
    if not x.is_finite():
        return math.inf
    u = x.upper()
    v = float(u)
    while not arb(v) >= u:
        v = math.nextafter(v, math.inf)
    return v


def _down(x) -> float:
    """The largest double <= every point of the ball ``x`` (-inf when not finite)."""
    if not x.is_finite():
        return -math.inf
    lo = x.lower()
    v = float(lo)
    while not arb(v) <= lo:
        v = math.nextafter(v, -math.inf)
    return v


def _interval(lo: float, hi: float):
    return arb(lo) if lo == hi else arb.union(arb(lo), arb(hi))


def _ipow(x, n: int):
    """x**n for an integer n, sharp on balls (even powers stay nonnegative)."""
    if n == 0:
        return arb(1)
    if n < 0:
        return 1 / _ipow(x, -n)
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


class _ArbTape:
    """A SymPy expression DAG flattened into ball-arithmetic operations (tree walk, no strings).

    Identical subexpressions (as SymPy sees them) are evaluated once.
    """

    def __init__(self, exprs: Sequence[sp.Expr], symbols: Sequence[sp.Symbol]):
        self.nin = len(symbols)
        self.ops: list[tuple] = []
        self.consts: list = []
        self._memo: dict = {s: i for i, s in enumerate(symbols)}
        self.outputs = [self._node(sp.sympify(e)) for e in exprs]

    def _slot(self, op: tuple, key) -> int:
        idx = self.nin + len(self.ops)
        self.ops.append(op)
        self._memo[key] = idx
        return idx

    def _const(self, value, key) -> int:
        return self._slot(("c", value), key)

    def _node(self, e: sp.Expr) -> int:
        if e in self._memo:
            return self._memo[e]
        if e.is_Symbol:
            raise InputError(f"symbol {e} is not a state or input", field="dynamics")
        if e.is_Integer:
            return self._const(arb(int(e)), e)
        if e.is_Rational:
            return self._const(arb(int(e.p)) / arb(int(e.q)), e)
        if e.is_Float:
            v = float(e)
            return self._const(arb.union(arb(v), arb(str(e))), e)
        if e is sp.pi:
            return self._const(arb.pi(), e)
        if e is sp.E:
            return self._const(arb(1).exp(), e)
        if e.is_Add or e.is_Mul:
            args = [self._node(a) for a in sorted(e.args, key=sp.default_sort_key)]
            acc = args[0]
            kind = "+" if e.is_Add else "*"
            for k, a in enumerate(args[1:]):
                key = e if k == len(args) - 2 else ("partial", e, k)
                acc = self._slot((kind, acc, a), key)
            return acc
        if e.is_Pow:
            base, ex = e.args
            b = self._node(base)
            if ex.is_Integer:
                return self._slot(("ipow", b, int(ex)), e)
            if ex == sp.Rational(1, 2):
                return self._slot(("f", _monotone("sqrt"), b), e)
            if ex == sp.Rational(-1, 2):
                s = self._slot(("f", _monotone("sqrt"), b), ("sqrt", e))
                return self._slot(("inv", s), e)
            if ex.is_Rational:      # x**(p/q): monotone on x >= 0, evaluated at the ends
                r = self._slot(("rpow", b, abs(ex)), ("rpow", e))
                return self._slot(("inv", r), e) if ex < 0 else self._memo.setdefault(e, r)
            return self._slot(("pow", b, self._node(ex)), e)
        fn = _UNARY.get(type(e))
        if fn is None or len(e.args) != 1:
            raise InputError(f"function {type(e).__name__} is not supported by the interval "
                             "evaluator", field="dynamics",
                             hint="Use sin, cos, tan, exp, log, sqrt, tanh, sinh, cosh, atan, "
                                  "asin, acos or powers")
        return self._slot(("f", fn, self._node(e.args[0])), e)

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
                ap(_ipow(s[op[1]], op[2]))
            elif k == "c":
                ap(op[1])
            elif k == "inv":
                ap(1 / s[op[1]])
            elif k == "rpow":
                ap(_rpow(s[op[1]], op[2]))
            else:  # "pow": real exponent, base must be positive
                ap(s[op[1]] ** s[op[2]])
        return [s[i] for i in self.outputs]


# =============================================================================== CasADi

def _to_casadi(e: sp.Expr, symmap: dict, memo: dict):
    """SymPy -> CasADi SX by walking the expression tree (no strings, no lambdify)."""
    import casadi as ca

    if e in memo:
        return memo[e]
    if e.is_Symbol:
        out = symmap[e]
    elif e.is_Number or e in (sp.pi, sp.E):
        out = ca.SX(float(e))
    elif e.is_Add:
        out = ca.SX(0)
        for a in e.args:
            out = out + _to_casadi(a, symmap, memo)
    elif e.is_Mul:
        out = ca.SX(1)
        for a in e.args:
            out = out * _to_casadi(a, symmap, memo)
    elif e.is_Pow:
        base = _to_casadi(e.args[0], symmap, memo)
        ex = e.args[1]
        if ex == sp.Rational(1, 2):
            out = ca.sqrt(base)
        elif ex.is_Integer:
            out = ca.constpow(base, int(ex))
        else:
            out = base ** _to_casadi(ex, symmap, memo)
    else:
        table = {sp.sin: ca.sin, sp.cos: ca.cos, sp.tan: ca.tan, sp.exp: ca.exp,
                 sp.log: ca.log, sp.tanh: ca.tanh, sp.sinh: ca.sinh, sp.cosh: ca.cosh,
                 sp.atan: ca.atan, sp.asin: ca.asin, sp.acos: ca.acos}
        fn = table.get(type(e))
        if fn is None:
            raise InputError(f"function {type(e).__name__} is not supported by the CasADi "
                             "converter", field="dynamics")
        out = fn(_to_casadi(e.args[0], symmap, memo))
    memo[e] = out
    return out


class _Maximiser:
    """IPOPT maximisation of ||e||^2/||xbar||^2, ||e||^2 and ||e|| - a||xbar|| - b on a slab.

    Three ``nlpsol`` objects are built once per PALM; the slab's matrices are parameters.
    Variables are scaled to the box: ``xbar = mid + half * z``.
    """

    KINDS = ("ratio", "abs", "pair")

    def __init__(self, palm: Palm):
        import casadi as ca

        n, N = palm.n, palm.N
        self.mid = (palm.upper + palm.lower) / 2
        self.half = (palm.upper - palm.lower) / 2
        z = ca.SX.sym("z", N)
        xb = [self.mid[j] + self.half[j] * z[j] for j in range(N)]
        memo: dict = {}
        symmap = dict(zip(palm.symbols, xb))
        f = [_to_casadi(palm.f[k], symmap, memo) for k in range(n)]
        p = ca.SX.sym("p", n * N + n + 2)
        abar = ca.reshape(p[: n * N], n, N)
        cvec = p[n * N: n * N + n]
        a, b = p[n * N + n], p[n * N + n + 1]
        x = ca.vertcat(*xb)
        e = ca.vertcat(*f) - ca.mtimes(abar, x) - cvec
        ee, xx = ca.dot(e, e), ca.dot(x, x)
        objectives = {
            "ratio": -ee / (xx + 1e-300),
            "abs": -ee,
            "pair": -(ca.sqrt(ee + 1e-24) - a * ca.sqrt(xx + 1e-24) - b),
        }
        g = ca.dot(ca.DM(palm.theta), x)
        opts = {"ipopt.print_level": 0, "print_time": False, "ipopt.sb": "yes",
                "show_eval_warnings": False,
                "ipopt.max_iter": 200, "ipopt.tol": 1e-10, "error_on_fail": False}
        self.solvers = {k: ca.nlpsol(f"ismpc_bounds_{k}", "ipopt",
                                     {"x": z, "p": p, "f": obj, "g": g}, opts)
                        for k, obj in objectives.items()}
        self.evaluations = 0

    def maximise(self, kind: str, slab: Slab, region: _Region, starts: np.ndarray,
                 a: float = 0.0, b: float = 0.0) -> list[np.ndarray]:
        """Local maxima (clipped into the slab box) from every start; xbar coordinates."""
        solver = self.solvers[kind]
        p = np.concatenate([slab.Abar.ravel(order="F"), slab.C, [a, b]])
        zlo = (region.lo - self.mid) / self.half
        zhi = (region.hi - self.mid) / self.half
        out = []
        for x0 in starts:
            z0 = np.clip((x0 - self.mid) / self.half, zlo, zhi)
            res = solver(x0=z0, p=p, lbx=zlo, ubx=zhi, lbg=slab.lower, ubg=slab.upper)
            st = solver.stats()
            self.evaluations += sum(int(v) for k, v in st.items() if k.startswith("n_call_nlp"))
            zs = np.clip(np.asarray(res["x"], dtype=float).ravel(), zlo, zhi)
            x = np.clip(self.mid + self.half * zs, region.lo, region.hi)
            if np.all(np.isfinite(x)):
                out.append(x)
        return out


# =============================================================================== geometry

@dataclass(frozen=True, eq=False)
class _Region:
    """Bounding box [lo, hi] of slab ∩ box, and the slab itself."""

    lo: np.ndarray
    hi: np.ndarray
    slab: Slab

    def inside(self, x: np.ndarray) -> bool:
        s = float(self.slab.theta @ x)
        return bool(np.all(x >= self.lo) and np.all(x <= self.hi)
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


    def face_centres(self) -> np.ndarray:
        """The 3^N grid {lo, mid, hi}^N: vertices, edge and face centres, the centre."""
        N = len(self.lo)
        axes = [(a, 0.5 * (a + b), b) for a, b in zip(self.lo, self.hi)]
        if N <= 6:
            return np.array(list(product(*axes)), dtype=float)
        rng = np.random.default_rng(SEED + 1)
        pick = rng.integers(0, 3, size=(729, N))
        return np.array([[axes[j][k] for j, k in enumerate(row)] for row in pick], dtype=float)


def _region(palm: Palm, slab: Slab) -> _Region:
    """Bounding box of {xbar in box: sigma_lo <= theta^T xbar <= sigma_hi} (LP per coordinate)."""
    lo, hi = palm.lower.astype(float).copy(), palm.upper.astype(float).copy()
    theta = np.asarray(slab.theta, dtype=float)
    nz = np.flatnonzero(theta)
    if len(nz) == 1:
        j = nz[0]
        ends = sorted((slab.lower / theta[j], slab.upper / theta[j]))
        lo[j], hi[j] = max(lo[j], ends[0]), min(hi[j], ends[1])
    elif len(nz) > 1:
        from scipy.optimize import linprog

        A = np.vstack([theta, -theta])
        ub = np.array([slab.upper, -slab.lower])
        bnds = list(zip(palm.lower, palm.upper))
        for j in range(len(theta)):
            for sign in (1.0, -1.0):
                c = np.zeros(len(theta))
                c[j] = sign
                r = linprog(c, A_ub=A, b_ub=ub, bounds=bnds, method="highs")
                if r.status == 0:
                    v = r.x[j]
                    if sign > 0:
                        lo[j] = max(lo[j], v - 1e-12 * (1 + abs(v)))
                    else:
                        hi[j] = min(hi[j], v + 1e-12 * (1 + abs(v)))
    if np.any(lo > hi):
        raise InputError(f"slab {slab.index} [{slab.lower}, {slab.upper}] does not meet the box",
                         field="partition.breakpoints", hint="Check the breakpoints and theta")
    return _Region(lo, hi, slab)


# =============================================================================== objectives

class _Enclosure:
    """Ball-arithmetic enclosures of f and its Jacobian on boxes (shared by every slab)."""

    def __init__(self, palm: Palm):
        n, N = palm.n, palm.N
        self.n, self.N = n, N
        exprs = list(palm.f) + [palm.jacobian[k, j] for k in range(n) for j in range(N)]
        self.fj = _ArbTape(exprs, palm.symbols)
        self.f = _ArbTape(list(palm.f), palm.symbols)


class _Objective:
    """One sup to bracket on one slab: ``kind`` in ratio, abs, pair.

    ``upper(lo, hi)`` encloses the sup over a box from above; ``value(x)`` is the float value at
    a point; ``exact_lower(x)`` is a certified lower bound of the value at a point.
    """

    def __init__(self, palm: Palm, enc: _Enclosure, region: _Region, kind: str,
                 a: float = 0.0, b: float = 0.0):
        self.palm, self.enc, self.region, self.kind = palm, enc, region, kind
        slab = region.slab
        self.slab = slab
        self.n, self.N = palm.n, palm.N
        self.Ab = [[arb(float(v)) for v in row] for row in slab.Abar]
        self.C = [arb(float(v)) for v in slab.C]
        self.a, self.b = arb(float(a)), arb(float(b))
        self.af, self.bf = float(a), float(b)
        self.origin = slab.contains_origin and kind == "ratio"
        self.theta = [arb(float(t)) for t in slab.theta]
        self.sig = (slab.lower, slab.upper)
        self.boxes = 0
        # absolute tolerance: rounding-level values (e.g. a PALM that is exact on the slab)
        big = np.maximum(np.abs(region.lo), np.abs(region.hi))
        amat = float(np.linalg.norm(slab.Abar)) + 1.0
        self.atol = 1e-10 * (amat if kind == "ratio"
                             else amat * float(np.linalg.norm(big)) + float(np.linalg.norm(slab.C)))

    # ---- ball arithmetic on a box
    def _e(self, xs, vals, cs, fc):
        """e on the box (mean-value form ∩ natural form), e at the centre, and J_e on the box."""
        n, N, Ab, C = self.n, self.N, self.Ab, self.C
        out, ecs, jes = [], [], []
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
            if nat.is_finite() and mv.is_finite():
                try:
                    out.append(mv.intersection(nat))
                    continue
                except ValueError:  # pragma: no cover - both enclose the true range
                    pass
            out.append(mv if mv.is_finite() else nat)
        return out, ecs, jes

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
            vals = self.enc.fj([_interval(a, b) for a, b in zip(hl, hh)])
        ent = [[(vals[n + k * N + j] - self.Ab[k][j]).abs_upper() for j in range(N)]
               for k in range(n)]
        fro = 0
        for row in ent:
            for v in row:
                fro = fro + v ** 2
        fro = fro.sqrt()
        n1 = max((sum(ent[k][j] for k in range(n)) for j in range(N)), key=_up)
        ninf = max((sum(row) for row in ent), key=_up)
        alt = (n1 * ninf).sqrt()
        return min(_up(fro), _up(alt))

    def upper(self, lo: np.ndarray, hi: np.ndarray) -> float:
        """An upper bound of the objective on the box [lo, hi] (-inf when outside the slab).

        The minimum of the natural bound (||e||_up and ||xbar||_low decoupled) and a mean-value
        form of the objective itself (||e||^2, ||e||^2/||xbar||^2 or ||e|| - a||xbar|| - b),
        whose overestimation shrinks quadratically with the box.
        """
        self.boxes += 1
        xs = [_interval(a, b) for a, b in zip(lo, hi)]
        s = 0
        for t, x in zip(self.theta, xs):
            s = s + t * x
        if s < self.sig[0] or s > self.sig[1]:
            return -math.inf
        vals = self.enc.fj(xs)
        c = (lo + hi) / 2
        cs = [arb(float(v)) for v in c]
        fc = self.enc.f(cs)
        e, ec, je = self._e(xs, vals, cs, fc)
        n, N = self.n, self.N
        eup = self._norm_up(e)
        dx = [x - y for x, y in zip(xs, cs)]
        if self.kind == "abs":
            qc = sum((v * v for v in ec), arb(0))
            mv = qc
            for j in range(N):
                d = 0
                for k in range(n):
                    d = d + je[k][j] * e[k]
                mv = mv + 2 * d * dx[j]
            best = _up(eup)
            if mv.is_finite():
                best = min(best, _up(mv.nonnegative_part().sqrt()))
            return best
        r = self._norm_low(xs)
        if self.kind == "pair":
            best = _up(eup - self.a * r - self.b)
            ebox = sum((_ipow(v, 2) for v in e), arb(0)).sqrt()
            rbox = sum((_ipow(v, 2) for v in xs), arb(0)).sqrt()
            if ebox > 0 and rbox > 0:
                hc = (sum((v * v for v in ec), arb(0)).sqrt()
                      - self.a * sum((v * v for v in cs), arb(0)).sqrt() - self.b)
                mv = hc
                for j in range(N):
                    d = 0
                    for k in range(n):
                        d = d + je[k][j] * e[k]
                    mv = mv + (d / ebox - self.a * xs[j] / rbox) * dx[j]
                if mv.is_finite():
                    best = min(best, _up(mv))
            return best
        best = _up(eup / r) if _down(r) > 0 else math.inf
        if math.isfinite(best):
            S = sum((_ipow(v, 2) for v in xs), arb(0))
            E2 = sum((_ipow(v, 2) for v in e), arb(0))
            Sc = sum((v * v for v in cs), arb(0))
            mv = sum((v * v for v in ec), arb(0)) / Sc
            for j in range(N):
                d = 0
                for k in range(n):
                    d = d + je[k][j] * e[k]
                mv = mv + (2 * d / S - 2 * E2 * xs[j] / (S * S)) * dx[j]
            if mv.is_finite():
                best = min(best, _up(mv.nonnegative_part().sqrt()))
        if self.origin:
            contains0 = bool(np.all(lo <= 0) and np.all(hi >= 0))
            best = min(best, self._hull_ratio(lo, hi, vals if contains0 else None))
        return best

    def value(self, x: np.ndarray) -> float:
        e = self.palm.error(self.slab, x)
        ne = float(np.linalg.norm(e))
        if self.kind == "abs":
            return ne
        nx = float(np.linalg.norm(x))
        if self.kind == "pair":
            return ne - self.af * nx - self.bf
        return ne / nx if nx > 0 else 0.0

    def values(self, xs: np.ndarray) -> np.ndarray:
        """Float values at many points (K, N)."""
        e = np.linalg.norm(self.palm.error(self.slab, xs), axis=1)
        if self.kind == "abs":
            return e
        r = np.linalg.norm(xs, axis=1)
        if self.kind == "pair":
            return e - self.af * r - self.bf
        return np.divide(e, r, out=np.zeros_like(e), where=r > 0)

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
        ne = s.sqrt()
        if self.kind == "abs":
            return _down(ne)
        s2 = 0
        for v in xs:
            s2 = s2 + v ** 2
        nx = s2.sqrt()
        if self.kind == "pair":
            return _down(ne - self.a * nx - self.b)
        if _down(nx) <= 0:
            return 0.0
        return _down(ne / nx)


# =============================================================================== branch and bound

@dataclass
class _BnbResult:
    lower: float
    upper: float
    argmax: np.ndarray | None
    splits: int
    boxes: int
    converged: bool


def _branch_and_bound(obj: _Objective, tol: float, lower: float, argmax: np.ndarray | None,
                      *, target: float | None = None, budget: int = MAX_SPLITS) -> _BnbResult:
    """Best-first interval branch and bound of sup obj over the slab box.

    Without ``target``: stop when (U - L) <= max(tol * U, obj.atol), U the largest box upper
    bound (``atol`` is a rounding-level absolute floor, for errors that vanish).
    With ``target``: stop as soon as U <= target (certified) or L > target (refuted).
    At each split every coordinate is tried and the bisection with the smallest child upper
    bound is kept, unless it lowers the bound by less than 5% of the remaining gap: then the
    widest coordinate (relative to the slab box) is bisected. Coordinates already ``ASPECT``
    times thinner (relative to the slab box) than the widest one are not candidates: a box
    whose bound is dominated by one long side would otherwise be sliced thinner forever.
    """
    reg = obj.region
    scale = np.where(reg.hi > reg.lo, reg.hi - reg.lo, 1.0)
    lo0, hi0 = reg.lo.copy(), reg.hi.copy()
    u0 = obj.upper(lo0, hi0)
    heap = [(-u0, 0, lo0, hi0)]
    count = 1
    pruned = -math.inf
    splits = 0
    best, best_x = lower, argmax
    converged = False
    while heap:
        U = -heap[0][0]
        if target is not None:
            if U <= target or best > target:
                converged = U <= target
                break
        elif U <= best or U - best <= max(tol * abs(U), obj.atol):
            converged = True
            break
        if splits >= budget:
            break
        _, _, lo, hi = heapq.heappop(heap)
        if not math.isfinite(U) and float(((hi - lo) / scale).max()) < 1e-6:
            # the enclosure stays infinite on a box a millionth of the slab: a singularity of
            # f (e.g. a pole on the box edge); the sup is unbounded, stop here (upper = inf)
            heapq.heappush(heap, (-U, count, lo, hi))
            break
        splits += 1
        c = (lo + hi) / 2
        if reg.inside(c):
            v = obj.value(c)
            if v > best:
                best, best_x = v, c
        choice = None
        rel = (hi - lo) / scale
        for j in range(len(lo)):
            if hi[j] <= lo[j] or rel[j] <= 1e-12 or rel[j] * ASPECT < rel.max():
                continue
            m = 0.5 * (lo[j] + hi[j])
            h1 = hi.copy()
            h1[j] = m
            l2 = lo.copy()
            l2[j] = m
            u1, u2 = obj.upper(lo, h1), obj.upper(l2, hi)
            key = (max(u1, u2), u1 + u2 if math.isfinite(u1 + u2) else math.inf,
                   -(hi[j] - lo[j]) / scale[j])
            if choice is None or key < choice[0]:
                choice = (key, ((u1, lo, h1), (u2, l2, hi)))
        if choice is None:      # a box too small to split: keep its bound
            pruned = max(pruned, U)
            continue
        thresh = target if target is not None else best
        if U - choice[0][0] < 0.05 * (U - thresh):
            # myopic choice barely helps (e.g. the bound needs several cuts along one
            # coordinate before it moves): bisect the widest coordinate, relative to the slab
            j = int(np.argmax((hi - lo) / scale))
            m = 0.5 * (lo[j] + hi[j])
            h1 = hi.copy()
            h1[j] = m
            l2 = lo.copy()
            l2[j] = m
            choice = (None, ((obj.upper(lo, h1), lo, h1), (obj.upper(l2, hi), l2, hi)))
        thresh = target if target is not None else best
        for u, bl, bh in choice[1]:
            if u == -math.inf:
                continue
            if u <= thresh:
                pruned = max(pruned, u)
            else:
                heapq.heappush(heap, (-u, count, bl, bh))
                count += 1
    if not heap:                # everything pruned: the bound holds on the whole box
        converged = target is None or best <= target
    upper = max(-heap[0][0] if heap else -math.inf, pruned)
    if target is None:
        upper = max(upper, best) if math.isfinite(upper) else upper
    return _BnbResult(best, upper, best_x, splits, obj.boxes, converged)


# =============================================================================== sups per slab

def _starts(palm: Palm, region: _Region, seed: int, obj: _Objective | None = None,
            ) -> np.ndarray:
    """Multistart points: the operating point, the centre, and the vertices and seeded random
    points of the slab box; with ``obj``, only the ``IPOPT_STARTS`` best (by objective value,
    at least 5% of the box apart) of the vertices, the edge and face centres, and
    ``SCREEN_POINTS`` seeded random points, besides the first two."""
    rng = np.random.default_rng(seed)
    fixed = np.vstack([np.clip(region.slab.operating_point, region.lo, region.hi)[None],
                       ((region.lo + region.hi) / 2)[None]])
    cand = np.vstack([region.vertices(),
                      region.lo + (region.hi - region.lo)
                      * rng.random((RANDOM_STARTS, len(region.lo)))])
    if obj is not None:
        more = region.lo + (region.hi - region.lo) * rng.random((SCREEN_POINTS, len(region.lo)))
        cand = np.vstack([cand, region.face_centres(), more])
        keep = np.array([region.inside(x) for x in cand])
        if np.any(keep):
            cand = cand[keep]
            order = np.argsort(-obj.values(cand), kind="stable")
            width = np.where(region.hi > region.lo, region.hi - region.lo, 1.0)
            chosen: list[np.ndarray] = []
            for k in order:          # the best points, at least 5% of the box apart
                z = cand[k] / width
                if all(np.max(np.abs(z - c / width)) > 0.05 for c in chosen):
                    chosen.append(cand[k])
                if len(chosen) == IPOPT_STARTS:
                    break
            cand = np.array(chosen)
    out = np.vstack([fixed, cand])
    nrm = np.linalg.norm(out, axis=1)
    return out[nrm > 1e-9 * (1 + np.max(np.abs(palm.upper - palm.lower)))]


def _casadi_lower(obj: _Objective, mx: _Maximiser, starts: np.ndarray,
                  ) -> tuple[float, np.ndarray | None, list[np.ndarray]]:
    """Best (float) value over IPOPT local maxima from every start, and all candidate points."""
    pts = list(starts) + mx.maximise(obj.kind, obj.slab, obj.region, starts, obj.af, obj.bf)
    best, best_x = -math.inf, None
    for x in pts:
        if not obj.region.inside(x):
            continue
        v = obj.value(x)
        if v > best:
            best, best_x = v, x
    return best, best_x, pts


def _bracket(obj: _Objective, mx: _Maximiser, tol: float, seed: int,
             ) -> tuple[Bracket, list[np.ndarray]]:
    """Bracket sup obj on its slab: CasADi lower bound, interval B&B upper bound."""
    t0 = time.perf_counter()
    ev0 = mx.evaluations
    lo, x, pts = _casadi_lower(obj, mx, _starts(obj.palm, obj.region, seed, obj))
    res = _branch_and_bound(obj, tol, lo, x)
    lower = -math.inf
    if res.argmax is not None:
        lower = obj.exact_lower(res.argmax)
    lower = max(lower, 0.0)
    upper = max(res.upper, lower)
    gap = 0.0 if upper == 0 else (upper - lower) / upper
    br = Bracket(lower, upper, None if res.argmax is None else tuple(float(v) for v in res.argmax),
                 time.perf_counter() - t0, mx.evaluations - ev0, res.boxes,
                 res.converged and (gap <= tol * (1 + 1e-9) or upper - lower <= obj.atol))
    if res.argmax is not None:
        pts.append(res.argmax)
    return br, pts


# =============================================================================== trade-off curve

def _lp_pair(rs: np.ndarray, es: np.ndarray, w: float, amax: float, bmax: float,
             ) -> tuple[float, float]:
    """min w a + b s.t. a r_k + b >= E_k, 0 <= a <= amax, 0 <= b <= bmax (piqp)."""
    import piqp

    if len(rs) == 0:
        return 0.0, 0.0
    sc = np.maximum(rs, 1.0)
    G = np.asfortranarray(np.column_stack([-rs / sc, -1.0 / sc]))
    hu = -es / sc
    hl = np.full_like(hu, -1e30)
    s = piqp.DenseSolver()
    s.settings.verbose = False
    s.settings.eps_abs = 1e-10
    s.settings.eps_rel = 1e-10
    reg = 1e-12 * max(1.0, w)
    s.setup(np.asfortranarray(np.diag([reg * w, reg])), np.array([w, 1.0]), None, None, G, hl,
            hu, np.zeros(2), np.array([max(amax, 0.0), max(bmax, 0.0)]))
    status = s.solve()
    if status != piqp.PIQP_SOLVED:   # pragma: no cover - bounded, feasible LP
        return float(max(amax, 0.0)), float(max(bmax, 0.0))
    a, b = (float(v) for v in s.result.x)
    a = min(max(a, 0.0), amax)
    # exact feasibility for the known points (piqp tolerances)
    b = min(max(b, float(np.max(es - a * rs)) if len(rs) else 0.0, 0.0), max(bmax, b))
    return a, b


@dataclass
class _PairPoints:
    """Known (||xbar||, ||e||) points per slab: the cuts of the LP."""

    xs: dict

    def arrays(self, slabs: Sequence[int]) -> tuple[np.ndarray, np.ndarray]:
        rs, es = [], []
        for j in slabs:
            for r, e, _ in self.xs[j]:
                rs.append(r)
                es.append(e)
        return np.array(rs), np.array(es)

    def add(self, j: int, palm: Palm, slab: Slab, x: np.ndarray) -> None:
        r = float(np.linalg.norm(x))
        e = float(np.linalg.norm(palm.error(slab, x)))
        self.xs[j].append((r, e, np.asarray(x, dtype=float)))


def _certify_pair(palm: Palm, enc: _Enclosure, regions: dict, mx: _Maximiser,
                  pts: _PairPoints, slabs: Sequence[int], w: float, amax: float, bmax: float,
                  tol: float) -> tuple[float, float, float, int] | None:
    """Cutting planes then a certified pair on the given slabs: (a, b_lower, b_certified, evals).

    ``b_lower`` is max over every known point of ||e|| - a ||xbar||: no valid pair with this
    ``a`` has a smaller b. ``b_certified`` passed the interval branch and bound on every slab.
    None when the certification fails within its budget (the caller falls back to the paper's
    split of the certified sups, which is always valid).
    """
    ev0 = mx.evaluations
    a = b = 0.0
    for _ in range(30):                         # cutting-plane rounds
        rs, es = pts.arrays(slabs)
        a, b = _lp_pair(rs, es, w, amax, bmax)
        worst = 0.0
        for j in slabs:
            reg = regions[j]
            obj = _Objective(palm, enc, reg, "pair", a, b)
            known = sorted(pts.xs[j], key=lambda t: -(t[1] - a * t[0]))[:3]
            starts = np.array([t[2] for t in known])
            for x in mx.maximise("pair", reg.slab, reg, starts, a, b):
                v = obj.value(x)
                if v > 1e-9 * (w * a + b + 1e-300):
                    pts.add(j, palm, reg.slab, x)
                worst = max(worst, v)
        if worst <= 0.1 * tol * (w * a + b):
            break
    margin = max(0.5 * tol * (w * a + b), 1e-12 * (1.0 + bmax))
    for _ in range(8):                          # certification, growing the margin if needed
        rs, es = pts.arrays(slabs)
        b_lo = max(float(np.max(es - a * rs)) if len(rs) else 0.0, 0.0)
        bc = b_lo + margin
        ok = True
        for j in slabs:
            obj = _Objective(palm, enc, regions[j], "pair", a, bc)
            res = _branch_and_bound(obj, tol, -math.inf, None, target=0.0)
            if not res.converged:
                ok = False
                if res.lower > 0 and res.argmax is not None:
                    pts.add(j, palm, regions[j].slab, res.argmax)
                break
        if ok:
            return a, b_lo, bc, mx.evaluations - ev0
        margin *= 2
    return None


def _weight(opts, amax: float, bmax: float) -> float:
    """R in "minimise eps_f R + eps_g": ``DesignOptions.eps_weight`` if set, else bmax / amax.

    With R = sup||e|| / sup(||e||/||xbar||) the objective is a / amax + b / bmax (up to a
    factor), so the chosen pair is never worse in it than the paper's split (amax/2, bmax/2),
    which lies on the line a / amax + b / bmax = 1.
    """
    w = getattr(opts, "eps_weight", None)
    if w is not None:
        return float(w)
    return bmax / amax if amax > 0 else 1.0


def _trace(pts: _PairPoints, slabs: Sequence[int], w: float, amax: float, bmax: float,
           ) -> tuple[tuple[float, float], ...]:
    """Pareto points of the outer trade-off curve from the known cuts, for weights around w.

    Every valid pair lies on or above this curve (it is the lower envelope of cuts through
    points that were actually evaluated); the certified pair is one of its points lifted by the
    certification margin.
    """
    rs, es = pts.arrays(slabs)
    cand = set()
    for k in range(-8, 9):
        a, b = _lp_pair(rs, es, w * 4.0 ** k, amax, bmax)
        cand.add((a, b))
    out: list[tuple[float, float]] = []
    for a, b in sorted(cand):
        if out and a - out[-1][0] <= 1e-9 * (1 + amax):
            if b < out[-1][1]:
                out[-1] = (out[-1][0], b)
            continue
        if not out or b < out[-1][1] - 1e-12 * (1 + bmax):
            out.append((a, b))
    return tuple((float(a), float(b)) for a, b in out)


# =============================================================================== sampled mode

def _sampled(palm: Palm, region: _Region) -> tuple[float, float]:
    """The paper's eq. ``norm11``/``re``: max ratio and max ||e|| over a grid of vertex points."""
    axes = [np.linspace(a, b, SAMPLED_POINTS) if b > a else np.array([a])
            for a, b in zip(region.lo, region.hi)]
    grid = np.array(list(product(*axes)), dtype=float)
    s = grid @ region.slab.theta
    grid = grid[(s >= region.slab.lower) & (s <= region.slab.upper)]
    e = np.linalg.norm(palm.error(region.slab, grid), axis=1)
    nx = np.linalg.norm(grid, axis=1)
    keep = nx > 0
    ratio = float(np.max(e[keep] / nx[keep])) if np.any(keep) else 0.0
    return ratio, float(np.max(e))


# =============================================================================== the stage

def compute_bounds(palm: Palm, *, mode: str | None = None, tolerance: float = 0.01,
                   progress: Progress = SILENT) -> Bounds:
    """Bracket every sup of eq. ``erro1`` and choose (eps_f0, eps_f, eps_g) per the spec's mode.

    Parameters
    ----------
    palm
        The PALM (eq. ``pls``) whose approximation errors are bounded.
    mode
        "certified" (design with certified upper bounds, outward rounded), "sampled" (the paper's
        vertex sampling, eq. ``norm11``/``re``, half/half split; not a bound) or "explicit"
        (``spec.design.eps``). Defaults to ``palm.spec.design.bounds``.
    tolerance
        Target relative gap (upper - lower) / upper of every bracket. In "sampled" and
        "explicit" modes the brackets only inform the report and use
        ``max(tolerance, CHEAP_TOLERANCE)``; ``Bounds.tolerance`` records the one used.
    progress
        Progress reporter.

    Returns
    -------
    Bounds
        Per-slab brackets of sup ||e||/||xbar|| and sup ||e||, the per-slab pairs, the global
        eps values with their brackets, and points on the (eps_f, eps_g) trade-off curve.

    Raises
    ------
    InputError
        Unknown mode or split, missing explicit values, f(0) != 0, or an unsupported function.
    """
    t0 = time.perf_counter()
    opts = palm.spec.design
    mode = opts.bounds if mode is None else mode
    if mode not in MODES:
        raise InputError(f"unknown bounds mode {mode!r}", field="design.bounds",
                         hint="Use one of " + ", ".join(MODES))
    split = getattr(opts, "eps_split", "tradeoff")
    if split not in SPLITS:
        raise InputError(f"unknown eps split {split!r}", field="design.eps_split",
                         hint="Use 'tradeoff' or 'paper'")
    if mode == "explicit":
        if opts.eps is None or len(opts.eps) != 3:
            raise InputError("explicit bounds need eps = [eps_f0, eps_f, eps_g]",
                             field="design.eps", hint="Or use bounds = \"certified\"")
        if any(not (math.isfinite(v) and v >= 0) for v in opts.eps):
            raise InputError(f"eps values must be finite and >= 0, got {list(opts.eps)}",
                             field="design.eps")
    if not 0 < tolerance < 1:
        raise InputError(f"tolerance must be in (0, 1), got {tolerance}", field="tolerance")

    if mode != "certified":     # brackets only inform the report: keep them cheap
        tolerance = max(tolerance, CHEAP_TOLERANCE)
    enc = _Enclosure(palm)
    f0 = enc.f([arb(0)] * palm.N)
    if not all(v.contains(0) for v in f0):
        raise InputError("f(0) != 0: the origin is not an equilibrium, so eps_f0 "
                         "(sup ||e_0||/||xbar||) is unbounded", field="dynamics",
                         hint="Shift the coordinates so that f(0, 0) = 0 (Assumption 2.1)")
    mx = _Maximiser(palm)
    regions = {s.index: _region(palm, s) for s in palm.slabs}
    others = [s.index for s in palm.slabs if not s.contains_origin]
    njobs = len(palm.slabs) + len(others) + (
        1 if mode == "certified" and split == "tradeoff" and others else 0)
    ratio: dict[int, Bracket] = {}
    absb: dict[int, Bracket] = {}
    pts = _PairPoints({j: [] for j in others})
    with progress.task(f"bounds: slab 1/{len(palm.slabs)}", total=njobs) as task:
        for s in palm.slabs:
            j = s.index
            task.update(f"bounds: slab {j + 1}/{len(palm.slabs)}")
            reg = regions[j]
            br, cand = _bracket(_Objective(palm, enc, reg, "ratio"), mx, tolerance, SEED + 2 * j)
            ratio[j] = br
            task.advance()
            if not s.contains_origin:
                ba, cand2 = _bracket(_Objective(palm, enc, reg, "abs"), mx, tolerance,
                                     SEED + 2 * j + 1)
                absb[j] = ba
                for x in cand + cand2:
                    if reg.inside(x):
                        pts.add(j, palm, s, x)
                task.advance()
            for what, b_ in (("||e||/||xbar||", br), ("||e||", absb.get(j))):
                if b_ is not None and not b_.converged:
                    progress.log(f"bounds: slab {j}: the bracket of sup {what} stopped at a "
                                 f"{100 * b_.gap:.2f}% gap (asked {100 * tolerance:g}%) after "
                                 f"{MAX_SPLITS} bisections; its upper bound is still valid. "
                                 "Consider more slabs, or a smaller region")
            progress.log(f"bounds: slab {j}: ratio [{br.lower:.6g}, {br.upper:.6g}]"
                         + (f", abs [{absb[j].lower:.6g}, {absb[j].upper:.6g}]"
                            if j in absb else ""))

        o = palm.origin_slab
        rmax_lo = max((ratio[j].lower for j in others), default=0.0)
        rmax_up = max((ratio[j].upper for j in others), default=0.0)
        amax_lo = max((absb[j].lower for j in others), default=0.0)
        amax_up = max((absb[j].upper for j in others), default=0.0)
        weight = _weight(opts, rmax_up, amax_up)
        tradeoff: tuple[tuple[float, float], ...] = ()
        per_slab: dict[int, tuple[float, float]] = {}
        paper_f = EpsValue(_half_up(rmax_up), rmax_lo / 2, _half_up(rmax_up), "certified")
        paper_g = EpsValue(_half_up(amax_up), amax_lo / 2, _half_up(amax_up), "certified")
        paper_slabs = {j: (_half_up(ratio[j].upper), _half_up(absb[j].upper)) for j in others}

        if mode == "certified":
            eps_f0 = EpsValue(ratio[o].upper, ratio[o].lower, ratio[o].upper, "certified")
            eps_f, eps_g, per_slab = paper_f, paper_g, paper_slabs
            if not others:
                eps_f = EpsValue(0.0, 0.0, 0.0, "certified")
                eps_g = EpsValue(0.0, 0.0, 0.0, "certified")
            elif split == "tradeoff":
                task.update("bounds: trade-off curve")
                pair = _certify_pair(palm, enc, regions, mx, pts, others, weight,
                                     rmax_up, amax_up, tolerance)
                if pair is None:
                    progress.log("bounds: the trade-off pair could not be certified within the "
                                 "budget; using the paper's split of the certified sups")
                    split = "paper"
                elif weight * pair[0] + pair[2] > weight * paper_f.value + paper_g.value:
                    progress.log("bounds: the paper's split beats the certified trade-off "
                                 "pair (its margin); using the split")
                    split = "paper"
                else:
                    a, b_lo, bc, _ = pair
                    eps_f = EpsValue(a, a, a, "certified")
                    eps_g = EpsValue(bc, b_lo, bc, "certified")
                    tradeoff = _trace(pts, others, weight, rmax_up, amax_up)
                    per_slab = {j: (a, bc) for j in others}
                    if getattr(opts, "per_slab_eps", False):
                        for j in others:
                            wj = _weight(opts, ratio[j].upper, absb[j].upper)
                            pj = _certify_pair(palm, enc, regions, mx, pts, [j], wj,
                                               ratio[j].upper, absb[j].upper, tolerance)
                            if pj is not None:
                                per_slab[j] = (pj[0], pj[2])
                task.advance()
        else:
            method = mode
            if mode == "sampled":
                samp = {j: _sampled(palm, regions[j]) for j in sorted(regions)}
                f0v = samp[o][0]
                fv = max((samp[j][0] for j in others), default=0.0) / 2
                gv = max((samp[j][1] for j in others), default=0.0) / 2
                per_slab = {j: (samp[j][0] / 2, samp[j][1] / 2) for j in others}
            else:
                f0v, fv, gv = (float(v) for v in opts.eps)
                per_slab = {j: (fv, gv) for j in others}
            eps_f0 = EpsValue(f0v, ratio[o].lower, ratio[o].upper, method)
            eps_f = EpsValue(fv, rmax_lo / 2, _half_up(rmax_up), method)
            eps_g = EpsValue(gv, amax_lo / 2, _half_up(amax_up), method)

    if mode == "certified":
        for j in sorted(ratio):
            for what, br in (("||e||/||xbar||", ratio[j]), ("||e||", absb.get(j))):
                if br is not None and not math.isfinite(br.upper):
                    raise InputError(
                        f"the sup of {what} on slab {j} is unbounded (lower bound "
                        f"{br.lower:.3g}): f is not C1 on the closed box",
                        field="region", hint="Consider a smaller region, away from the "
                        "singularity")

    slabs = []
    for s in palm.slabs:
        j = s.index
        if s.contains_origin:
            slabs.append(SlabBounds(j, ratio[j], None, eps_f0.value, 0.0))
        else:
            pf, pg = per_slab[j]
            slabs.append(SlabBounds(j, ratio[j], absb[j], pf, pg))
    return Bounds(palm, mode, tuple(slabs), eps_f0, eps_f, eps_g, tradeoff,
                  time.perf_counter() - t0, split, float(weight), float(tolerance),
                  mx.evaluations)


def _half_up(v: float) -> float:
    """v / 2 (exact in binary floating point, so no rounding is needed)."""
    return v / 2


# =============================================================================== JSON

def _br(b: Bracket | None) -> dict | None:
    return None if b is None else {"lower": float(b.lower), "upper": float(b.upper)}


def _ev(e: EpsValue) -> dict:
    return {"value": float(e.value), "lower": None if e.lower is None else float(e.lower),
            "upper": None if e.upper is None else float(e.upper), "method": e.method}


def _floats(a) -> list:
    return [_floats(v) for v in a] if isinstance(a, (list, tuple, np.ndarray)) and np.ndim(a) \
        else float(a)


def slab_to_dict(slab: Slab, sb: SlabBounds) -> dict:
    """One slab entry of the ``--json`` tree (design.json reuses it).

    Parameters
    ----------
    slab
        The PALM slab (eq. ``pls``, ``par3``): its matrices and its degenerate ellipsoid.
    sb
        Its brackets (eq. ``erro1``).

    Returns
    -------
    dict
        ``lower, upper, theta, operating_point, contains_origin, A, B, C, Q, f`` and
        ``error_ratio``/``error_abs`` as ``{"lower", "upper"}`` (``error_abs`` None on the
        origin slab); plain Python floats and lists.
    """
    return {
        "lower": float(slab.lower),
        "upper": float(slab.upper),
        "theta": _floats(np.asarray(slab.theta, dtype=float)),
        "operating_point": _floats(np.asarray(slab.operating_point, dtype=float)),
        "contains_origin": bool(slab.contains_origin),
        "A": _floats(np.asarray(slab.A, dtype=float)),
        "B": _floats(np.asarray(slab.B, dtype=float)),
        "C": _floats(np.asarray(slab.C, dtype=float)),
        "Q": _floats(np.asarray(slab.Q, dtype=float)),
        "f": float(slab.f),
        "error_ratio": _br(sb.error_ratio),
        "error_abs": _br(sb.error_abs),
    }


def bounds_to_dict(bounds: Bounds) -> dict:
    """The ``ismpc-gen bounds SPEC --json`` tree.

    Parameters
    ----------
    bounds
        The stage's result.

    Returns
    -------
    dict
        ``{"region": {"lower", "upper"}, "slabs": [...], "bounds": {"eps_f0", "eps_f",
        "eps_g"}}`` with the region over xbar = [x; u], one :func:`slab_to_dict` entry per
        slab and each eps as ``{"value", "lower", "upper", "method"}`` (the keys design.json
        carries). Plain Python types only.
    """
    palm = bounds.palm
    by_index = {sb.index: sb for sb in bounds.slabs}
    return {
        "region": {"lower": _floats(np.asarray(palm.lower, dtype=float)),
                   "upper": _floats(np.asarray(palm.upper, dtype=float))},
        "slabs": [slab_to_dict(s, by_index[s.index]) for s in palm.slabs],
        "bounds": {"eps_f0": _ev(bounds.eps_f0), "eps_f": _ev(bounds.eps_f),
                   "eps_g": _ev(bounds.eps_g)},
    }


__all__ = ["Bracket", "Bounds", "EpsValue", "SlabBounds", "bounds_to_dict", "compute_bounds",
           "slab_to_dict"]
