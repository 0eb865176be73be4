"""Error bounds (eq. ``erro1``): brackets against closed forms, dense sampling and each other."""

from __future__ import annotations

import dataclasses
import json
import math
from itertools import product

import numpy as np
import pytest
import sympy as sp
from flint import arb

from ismpc_gen import bounds as bnd
from ismpc_gen.bench.bounds import THETA_SPEC as MIXED_SPEC  # the mixed-theta plant
from ismpc_gen.bounds import bounds_to_dict, compute_bounds
from ismpc_gen.errors import InputError
from ismpc_gen.model import build_palm
from ismpc_gen.progress import Progress, Task

# Chua's parameters as in FACTS.md / the shipped example
C1, A_CHUA, C_CHUA = 1 / 10.4, -1.16, 0.041


def with_design(palm, **changes):
    spec = dataclasses.replace(palm.spec, design=dataclasses.replace(palm.spec.design, **changes))
    return dataclasses.replace(palm, spec=spec)


@pytest.fixture(scope="module")
def chua_bounds(chua):
    return compute_bounds(chua, mode="certified", tolerance=0.01, enclosures="classic")


@pytest.fixture(scope="module")
def pendulum_bounds(pendulum):
    return compute_bounds(pendulum, mode="certified", tolerance=0.01, enclosures="classic")


def dense_points(lo, hi, per_dim: int, extra: int, seed: int = 0) -> np.ndarray:
    """A grid (vertices included) plus seeded random points of the box [lo, hi]."""
    axes = [np.linspace(a, b, per_dim) for a, b in zip(lo, hi)]
    grid = np.array(list(product(*axes)))
    rng = np.random.default_rng(seed)
    rand = lo + (hi - lo) * rng.random((extra, len(lo)))
    return np.vstack([grid, rand])


def slab_points(palm, slab, per_dim=15, extra=20000):
    lo, hi = palm.lower.copy(), palm.upper.copy()
    lo[0], hi[0] = max(lo[0], slab.lower), min(hi[0], slab.upper)   # theta = e_1 in both
    return dense_points(lo, hi, per_dim, extra, seed=slab.index)


def sups(palm, slab, pts):
    e = np.linalg.norm(palm.error(slab, pts), axis=1)
    r = np.linalg.norm(pts, axis=1)
    keep = r > 0
    return float(np.max(e[keep] / r[keep])), float(np.max(e))


# ----------------------------------------------------------------------------- closed forms

def test_chua_tangent_error_closed_form(chua, chua_bounds):
    """The shipped PALM is tangent at the slab midpoint x*: e_1 = -c (x1-x*)^2 (x1+2x*) / C1.

    sup ||e|| is the max of |e_1| at the endpoints and at x1 = -x* (when inside); the ratio's sup
    is at x2 = x3 = u = 0, so it is the 1-D sup of |e_1(x1)| / |x1|.
    """
    for s, sb in zip(chua.slabs, chua_bounds.slabs):
        xs = s.operating_point[0]
        p, q = s.lower, s.upper
        def e1(x, xs=xs):
            return -C_CHUA * (x - xs) ** 2 * (x + 2 * xs) / C1
        # the closed form is the PALM's actual error
        x = np.array([0.3 * p + 0.7 * q, 1.0, -2.0, 7.0])
        assert chua.error(s, x) == pytest.approx([e1(x[0]), 0, 0], abs=1e-9)
        cands = [p, q] + ([-xs] if p <= -xs <= q else [])
        sup_abs = max(abs(e1(c)) for c in cands)
        grid = np.linspace(p, q, 200001)
        grid = grid[grid != 0]
        sup_ratio = float(np.max(np.abs(e1(grid)) / np.abs(grid)))
        br = sb.error_ratio
        assert br.lower <= sup_ratio * (1 + 1e-9) and sup_ratio <= br.upper
        assert br.lower >= sup_ratio * (1 - 1e-6)      # the maximiser found the true sup
        if s.contains_origin:
            assert sb.error_abs is None
        else:
            assert sb.error_abs.lower <= sup_abs * (1 + 1e-9) <= sb.error_abs.upper * (1 + 1e-9)
            assert sb.error_abs.lower >= sup_abs * (1 - 1e-6)


def chord_palm(chua, slabs=5):
    """Chua with the chord PALM of FACTS.md on ``slabs`` uniform slabs (A, C from the chord)."""
    bps = np.linspace(-5, 5, slabs + 1)
    new = []
    for s, (p, q) in zip(chua.slabs, zip(bps[:-1], bps[1:])):
        slope = A_CHUA + C_CHUA * (p * p + p * q + q * q)
        A = s.A.copy()
        A[0, 0] = (-1 - slope) / C1
        C = np.zeros(3)
        C[0] = C_CHUA * p * q * (p + q) / C1
        if p <= 0 <= q:
            assert abs(C[0]) < 1e-12
            C[0] = 0.0
        op = np.zeros(4)
        op[0] = 0.0 if p <= 0 <= q else (p + q) / 2
        new.append(dataclasses.replace(s, index=len(new), lower=float(p), upper=float(q), A=A,
                                       C=C, contains_origin=bool(p <= 0 <= q),
                                       operating_point=op, Q=2 * s.theta[None, :] / (q - p),
                                       f=-(q + p) / (q - p)))
    return dataclasses.replace(chua, slabs=tuple(new), breakpoints=bps,
                               origin_slab=next(s.index for s in new if s.contains_origin))


def test_chua_chord_error_closed_form(chua):
    """FACTS.md: the chord error c (x1-p)(x1-q)(x1+p+q)/C1, extremal at +-sqrt((p^2+pq+q^2)/3)."""
    palm = chord_palm(chua, slabs=5)
    b = compute_bounds(palm, mode="sampled", tolerance=0.01)
    assert b.tolerance == bnd.CHEAP_TOLERANCE
    for s, sb in zip(palm.slabs, b.slabs):
        p, q = s.lower, s.upper
        def e1(x, p=p, q=q):
            return -C_CHUA * (x - p) * (x - q) * (x + p + q) / C1
        x = np.array([0.5 * (p + q) + 0.1, 0.4, 1.5, -3.0])
        assert chua.f_numeric(x)[0] - s.Abar[0] @ x - s.C[0] == pytest.approx(e1(x[0]))
        r = math.sqrt((p * p + p * q + q * q) / 3)
        sup_abs = max(abs(e1(c)) for c in (r, -r) if p <= c <= q)
        if s.contains_origin:
            grid = np.linspace(p, q, 200001)
            grid = grid[grid != 0]
            sup_ratio = float(np.max(np.abs(e1(grid)) / np.abs(grid)))
            assert sb.error_ratio.lower <= sup_ratio * (1 + 1e-9) <= sb.error_ratio.upper
        else:
            assert sb.error_abs.lower <= sup_abs * (1 + 1e-9)
            assert sup_abs <= sb.error_abs.upper
            assert sb.error_abs.lower >= sup_abs * (1 - 1e-6)


# ----------------------------------------------------------------------------- brackets

@pytest.mark.parametrize("name", ["chua", "pendulum"])
def test_gap_at_most_one_percent(name, chua_bounds, pendulum_bounds):
    b = {"chua": chua_bounds, "pendulum": pendulum_bounds}[name]
    assert b.mode == "certified" and b.tolerance == 0.01
    for sb in b.slabs:
        for br in (sb.error_ratio, sb.error_abs):
            if br is None:
                continue
            assert 0 <= br.lower <= br.upper
            assert br.gap <= 0.01 * (1 + 1e-9)
            assert br.converged
            assert br.argmax is not None


def exact_error(palm, slab, x) -> tuple[float, float]:
    """(||e||, ||e|| / ||xbar||) at the float point x, evaluated to 50 digits (SymPy): the
    float evaluation of e = f - A x - B u - C cancels terms far larger than e."""
    sub = {sym: sp.Rational(float(v)) for sym, v in zip(palm.symbols, x)}
    A, C = np.asarray(slab.Abar, float), np.asarray(slab.C, float)
    e = [sp.N(fk.subs(sub), 50) - sp.Rational(float(C[k]))
         - sum(sp.Rational(float(A[k, j])) * sp.Rational(float(x[j])) for j in range(palm.N))
         for k, fk in enumerate(palm.f)]
    ne = sp.sqrt(sum(v ** 2 for v in e))
    nx = sp.sqrt(sum(sp.Rational(float(v)) ** 2 for v in x))
    return float(sp.N(ne, 30)), float(sp.N(ne / nx, 30)) if nx else 0.0


def assert_below(palm, slab, pts, values, upper, which: int):
    """The largest sampled value is at most the certified upper bound; a float sample above it
    by rounding is re-evaluated exactly (a bound that meets the sup at a vertex, as the
    monotonicity test gives, is closer to it than the floats' rounding)."""
    k = int(np.argmax(values))
    if values[k] > upper:
        assert exact_error(palm, slab, pts[k])[which] <= upper, (pts[k], values[k], upper)


@pytest.mark.parametrize("name", ["chua", "pendulum"])
def test_brackets_contain_dense_sampling(name, chua, pendulum, chua_bounds, pendulum_bounds):
    palm, b = {"chua": (chua, chua_bounds), "pendulum": (pendulum, pendulum_bounds)}[name]
    for s, sb in zip(palm.slabs, b.slabs):
        pts = slab_points(palm, s, per_dim=9 if palm.N == 4 else 15)
        e = np.linalg.norm(palm.error(s, pts), axis=1)
        r = np.linalg.norm(pts, axis=1)
        keep = r > 0
        ratio = float(np.max(e[keep] / r[keep]))
        assert_below(palm, s, pts[keep], e[keep] / r[keep], sb.error_ratio.upper, 1)
        assert ratio <= sb.error_ratio.lower * (1 + 1e-9)
        if sb.error_abs is not None:
            assert_below(palm, s, pts, e, sb.error_abs.upper, 0)
            assert float(np.max(e)) <= sb.error_abs.lower * (1 + 1e-9)


@pytest.mark.parametrize("name", ["chua", "pendulum"])
def test_casadi_lower_bound_not_below_dense_sampling(name, chua, pendulum):
    """The IPOPT multistart alone (no branch and bound) beats a dense grid on every slab."""
    palm = {"chua": chua, "pendulum": pendulum}[name]
    enc, mx = bnd.Enclosure(palm), bnd.Maximiser(palm)
    for s in palm.slabs:
        reg = bnd.slab_region(palm, s)
        ratio, ab = sups(palm, s, slab_points(palm, s, per_dim=9 if palm.N == 4 else 21))
        kinds = [("ratio", ratio)] + ([] if s.contains_origin else [("abs", ab)])
        for kind, dense in kinds:
            obj = bnd.make_objective(palm, enc, reg, kind)
            lo, x, _ = bnd.casadi_lower(obj, mx, bnd.start_points(palm, reg, 7, obj))
            assert lo >= dense * (1 - 1e-9), (s.index, kind, lo, dense)
            assert reg.inside(x)
            assert obj.exact_lower(x) <= lo * (1 + 1e-9)
            assert lo <= obj.exact_lower(x) * (1 + 1e-9) + 1e-300
    assert mx.evaluations > 0


def test_pendulum_origin_ratio_is_facts_value(pendulum_bounds):
    """FACTS.md: on |x1| <= pi/3 the ratio is about 6.6, attained at x1 = pi/3 near x2 = u = 0."""
    sb = pendulum_bounds.slabs[2]
    assert sb.error_abs is None
    assert 6.55 < sb.error_ratio.lower <= sb.error_ratio.upper < 6.75
    x1, x2, u = sb.error_ratio.argmax
    assert abs(abs(x1) - math.pi / 3) < 1e-9 and abs(x2) < 1e-6 and abs(u) < 1.0
    assert pendulum_bounds.eps_f0.value == sb.error_ratio.upper


# ----------------------------------------------------------------------------- the eps pair

@pytest.mark.parametrize("name", ["chua", "pendulum"])
def test_certified_pair_holds_on_every_slab(name, chua, pendulum, chua_bounds, pendulum_bounds):
    palm, b = {"chua": (chua, chua_bounds), "pendulum": (pendulum, pendulum_bounds)}[name]
    a, g = b.eps_f.value, b.eps_g.value
    assert b.eps_f.method == b.eps_g.method == b.eps_f0.method == "certified"
    # "search" (the synthesis searches the per-slab pairs): the global pair is the paper's split
    tradeoff = b.split == "tradeoff"
    assert b.split in ("tradeoff", "search")
    rmax = max(sb.error_ratio.upper for sb in b.slabs if sb.error_abs is not None)
    amax = max(sb.error_abs.upper for sb in b.slabs if sb.error_abs is not None)
    # the chosen point is never worse than the paper's split in a/amax + b/amax (see _weight)
    assert a / rmax + g / amax <= 1 + 1e-9
    if tradeoff:
        assert b.eps_g.lower <= b.eps_g.value <= b.eps_g.lower + 0.03 * (a * b.weight + g)
    for s, sb in zip(palm.slabs, b.slabs):
        pts = slab_points(palm, s, per_dim=9 if palm.N == 4 else 15, extra=5000)
        e = np.linalg.norm(palm.error(s, pts), axis=1)
        r = np.linalg.norm(pts, axis=1)
        if s.contains_origin:
            assert np.all(e <= b.eps_f0.value * r + 1e-12)
            assert (sb.eps_f, sb.eps_g) == (b.eps_f0.value, 0.0)
        else:
            assert np.all(e <= a * r + g)
            if getattr(palm.spec.design, "per_slab_eps", False):
                # each slab's own pair, certified on that slab (see the per-slab test)
                assert np.all(e <= sb.eps_f * r + sb.eps_g)
            else:
                assert (sb.eps_f, sb.eps_g) == (a, g)
    # a strictly smaller eps_g with the same eps_f is refuted by a known point
    worst = max(float(np.max(np.linalg.norm(palm.error(s, slab_points(palm, s, 9, 2000)), axis=1)
                             - a * np.linalg.norm(slab_points(palm, s, 9, 2000), axis=1)))
                for s in palm.slabs if not s.contains_origin)
    assert worst <= g
    if tradeoff:
        assert worst >= b.eps_g.lower - 0.02 * g


def test_tradeoff_curve_is_monotone_and_spans_the_extremes(chua_bounds):
    """The traced curve is the outer (cut) approximation: Pareto points from (~0, sup ||e||) to
    (~sup ratio, ~0); the chosen certified pair lies on or above it."""
    pts = chua_bounds.tradeoff
    assert len(pts) >= 3
    a = [p[0] for p in pts]
    bb = [p[1] for p in pts]
    assert a == sorted(a) and len(set(a)) == len(a)
    assert all(b1 > b2 for b1, b2 in zip(bb, bb[1:]))
    others = [sb for sb in chua_bounds.slabs if sb.error_abs is not None]
    rlo = max(sb.error_ratio.lower for sb in others)
    alo = max(sb.error_abs.lower for sb in others)
    assert a[0] < 1e-6 * rlo and bb[0] == pytest.approx(alo, rel=1e-6)
    assert bb[-1] < 1e-6 * alo and a[-1] == pytest.approx(rlo, rel=1e-3)
    chosen_a, chosen_b = chua_bounds.eps_f.value, chua_bounds.eps_g.value
    k = int(np.searchsorted(a, chosen_a))
    if 0 < k < len(a):   # above the segment of the curve around the chosen eps_f
        t = (chosen_a - a[k - 1]) / (a[k] - a[k - 1])
        assert chosen_b >= (1 - t) * bb[k - 1] + t * bb[k] - 1e-9


@pytest.mark.slow
def test_paper_split_is_half_of_certified_sups(chua):
    b = compute_bounds(with_design(chua, eps_split="paper"), mode="certified", tolerance=0.05)
    assert b.split == "paper" and b.tradeoff == ()
    others = [sb for sb in b.slabs if sb.error_abs is not None]
    assert b.eps_f.value == max(sb.error_ratio.upper for sb in others) / 2
    assert b.eps_g.value == max(sb.error_abs.upper for sb in others) / 2
    for sb in others:
        assert (sb.eps_f, sb.eps_g) == (sb.error_ratio.upper / 2, sb.error_abs.upper / 2)


# ----------------------------------------------------------------------------- modes

@pytest.mark.slow
def test_sampled_mode_is_the_papers_vertex_sampling(pendulum):
    b = compute_bounds(pendulum, mode="sampled")
    assert {b.eps_f0.method, b.eps_f.method, b.eps_g.method} == {"sampled"}
    o = pendulum.slabs[pendulum.origin_slab]
    lo, hi = pendulum.lower.copy(), pendulum.upper.copy()
    lo[0], hi[0] = o.lower, o.upper
    grid = np.array(list(product(*[np.linspace(a, c, bnd.SAMPLED_POINTS)
                                   for a, c in zip(lo, hi)])))
    grid = grid[np.linalg.norm(grid, axis=1) > 0]
    ratio = np.linalg.norm(pendulum.error(o, grid), axis=1) / np.linalg.norm(grid, axis=1)
    assert b.eps_f0.value == pytest.approx(float(np.max(ratio)), rel=1e-12)
    # a sample, never above the certified sup; the brackets are still reported
    assert b.eps_f0.value <= b.eps_f0.upper and b.eps_f0.lower <= b.eps_f0.upper
    assert b.eps_f.value <= b.eps_f.upper and b.eps_g.value <= b.eps_g.upper


@pytest.mark.slow
def test_explicit_mode_uses_spec_values(pendulum):
    assert pendulum.spec.design.eps == (0.02, 0.01, 0.35)
    b = compute_bounds(pendulum)                     # the shipped pendulum is explicit
    assert b.mode == "explicit"
    assert (b.eps_f0.value, b.eps_f.value, b.eps_g.value) == (0.02, 0.01, 0.35)
    assert b.eps_f0.method == "explicit"
    # the report can show how far these are from the truth: eps_f0 is ~300x too small
    assert b.eps_f0.lower > 300 * b.eps_f0.value


def test_explicit_without_values_is_an_input_error(chua):
    with pytest.raises(InputError, match=r"design\.eps: explicit bounds need eps"):
        compute_bounds(chua, mode="explicit")


def test_unknown_mode_and_split(chua):
    with pytest.raises(InputError, match=r"design\.bounds: unknown bounds mode 'exact'"):
        compute_bounds(chua, mode="exact")
    with pytest.raises(InputError, match=r"design\.eps_split: unknown eps split 'third'"):
        compute_bounds(with_design(chua, eps_split="third"))
    with pytest.raises(InputError, match=r"tolerance: tolerance must be in \(0, 1\)"):
        compute_bounds(chua, tolerance=0.0)


def test_origin_not_an_equilibrium_is_diagnosed(chua):
    x1 = chua.symbols[0]
    f = chua.f.copy()
    f[1] = f[1] + 1
    bad = dataclasses.replace(chua, f=f, jacobian=f.jacobian(sp.Matrix(chua.symbols)),
                              _numeric={})
    with pytest.raises(InputError, match=r"dynamics: f\(0\) != 0.*Assumption 2\.1"):
        compute_bounds(bad, mode="certified")
    assert x1 in f.free_symbols


# ----------------------------------------------------------------------------- machinery

FUNCS = {
    "sin": (sp.sin, np.sin, (-7, 7)), "cos": (sp.cos, np.cos, (-7, 7)),
    "tan": (sp.tan, np.tan, (-1.4, 1.4)), "exp": (sp.exp, np.exp, (-3, 3)),
    "log": (sp.log, np.log, (0.1, 5)), "sqrt": (sp.sqrt, np.sqrt, (0.0, 5)),
    "tanh": (sp.tanh, np.tanh, (-3, 3)), "sinh": (sp.sinh, np.sinh, (-3, 3)),
    "cosh": (sp.cosh, np.cosh, (-3, 3)), "atan": (sp.atan, np.arctan, (-5, 5)),
    "asin": (sp.asin, np.arcsin, (-0.99, 0.99)), "acos": (sp.acos, np.arccos, (-0.99, 0.99)),
}


@pytest.mark.parametrize("name", sorted(FUNCS))
def test_ball_evaluator_encloses_every_function(name):
    sfn, nfn, (a, c) = FUNCS[name]
    x, y = sp.symbols("x y")
    expr = sfn(x) * y ** 2 - x ** 3 / (2 + y ** 2) + sp.Rational(1, 3) * x ** sp.Rational(3, 2) \
        if name in ("log", "sqrt") else sfn(x) * y ** 2 - x ** 3 / (2 + y ** 2)
    tape = bnd.ArbTape([expr], (x, y))
    rng = np.random.default_rng(3)
    for _ in range(30):
        lo = a + (c - a) * rng.random()
        hi = min(c, lo + (c - a) * rng.random() ** 2)
        ylo, yhi = sorted(rng.uniform(-2, 2, 2))
        out = tape([bnd.ball(lo, hi), bnd.ball(ylo, yhi)])[0]
        xs, ys = np.meshgrid(np.linspace(lo, hi, 41), np.linspace(ylo, yhi, 41))
        vals = nfn(xs) * ys ** 2 - xs ** 3 / (2 + ys ** 2)
        if name in ("log", "sqrt"):
            vals = vals + xs ** 1.5 / 3
        assert bnd.round_down(out) <= vals.min() and vals.max() <= bnd.round_up(out)
        # sharpness: endpoints and critical points make single-function ranges exact-ish
    one = bnd.ArbTape([sfn(x)], (x,))
    r = one([bnd.ball(a, c)])[0]
    grid = nfn(np.linspace(a, c, 100001))
    assert bnd.round_up(r) - grid.max() < 1e-6 * (1 + abs(grid.max()))
    assert grid.min() - bnd.round_down(r) < 1e-6 * (1 + abs(grid.min()))


def test_even_powers_stay_nonnegative_and_unsupported_functions_are_named():
    x = sp.Symbol("x")
    r = bnd.ArbTape([x ** 2 - 1], (x,))([bnd.ball(-1, 2)])[0]
    assert -1.0 - 1e-7 < bnd.round_down(r) <= -1.0 and 3.0 <= bnd.round_up(r) < 3.0 + 1e-7
    with pytest.raises(InputError, match="function Abs is not supported by the interval"):
        bnd.ArbTape([sp.Abs(x)], (x,))


def test_outward_rounding():
    third = arb(1) / 3
    assert arb(bnd.round_up(third)) >= third and arb(bnd.round_down(third)) <= third
    assert 0 < bnd.round_up(third) - bnd.round_down(third) <= 4 * math.ulp(1 / 3)
    assert bnd.round_up(arb.nan()) == math.inf and bnd.round_down(arb.nan()) == -math.inf


def test_casadi_conversion_matches_sympy(pendulum):
    import casadi as ca

    syms = [ca.SX.sym(str(s)) for s in pendulum.symbols]
    memo: dict = {}
    exprs = [bnd.to_casadi(pendulum.f[k], dict(zip(pendulum.symbols, syms)), memo)
             for k in range(pendulum.n)]
    fn = ca.Function("f", syms, [ca.vertcat(*exprs)])
    rng = np.random.default_rng(1)
    for x in pendulum.lower + (pendulum.upper - pendulum.lower) * rng.random((20, pendulum.N)):
        got = np.asarray(fn(*x), dtype=float).ravel()
        assert got == pytest.approx(pendulum.f_numeric(x), rel=1e-12, abs=1e-12)


def test_lp_pair_is_the_lower_envelope():
    rs = np.array([1.0, 2.0, 4.0])
    es = np.array([1.0, 1.5, 2.0])
    a, b = bnd.lp_pair(rs, es, 3.0, 10.0, 10.0)     # min 3a + b: vertex of cuts r=2, r=4
    assert np.all(a * rs + b >= es - 1e-12)
    assert a == pytest.approx(0.25, abs=1e-6) and b == pytest.approx(1.0, abs=1e-6)
    a0, b0 = bnd.lp_pair(rs, es, 0.1, 10.0, 10.0)   # small weight: all in a
    assert b0 == pytest.approx(0.0, abs=1e-6) and a0 == pytest.approx(1.0, abs=1e-6)


class Recorder(Progress):
    def __init__(self):
        self.events = []

    def task(self, description, total=None):
        import contextlib

        rec = self

        class T(Task):
            def advance(self, amount=1):
                rec.events.append(("advance", amount))

            def update(self, description):
                rec.events.append(("update", description))

        @contextlib.contextmanager
        def cm():
            rec.events.append(("task", description, total))
            yield T()

        return cm()

    def log(self, message):
        self.events.append(("log", message))


@pytest.mark.slow
def test_progress_and_json(chua):
    rec = Recorder()
    palm = chord_palm(chua, slabs=3)
    b = compute_bounds(palm, mode="sampled", progress=rec)
    assert rec.events[0] == ("task", "bounds: slab 1/3", 3 + 2)
    assert sum(1 for ev in rec.events if ev[0] == "advance") == 5
    assert ("update", "bounds: slab 3/3") in rec.events
    d = bounds_to_dict(b)
    text = json.dumps(d, allow_nan=False)
    assert json.loads(text) == d
    assert sorted(d) == ["bounds", "region", "slabs"]
    assert d["region"] == {"lower": [-5.0, -5.0, -5.0, -50.0], "upper": [5.0, 5.0, 5.0, 50.0]}
    assert sorted(d["bounds"]) == ["eps_f", "eps_f0", "eps_g"]
    assert sorted(d["bounds"]["eps_g"]) == ["lower", "method", "upper", "value"]
    keys = ["A", "B", "C", "Q", "contains_origin", "error_abs", "error_ratio", "f", "lower",
            "operating_point", "theta", "upper"]
    for s, entry in zip(palm.slabs, d["slabs"]):
        assert sorted(entry) == keys
        assert entry["A"] == s.A.tolist() and entry["Q"] == s.Q.tolist()
        assert isinstance(entry["f"], float) and isinstance(entry["lower"], float)
        assert (entry["error_abs"] is None) == s.contains_origin
    mid = d["slabs"][1]
    assert mid["error_ratio"] == {"lower": b.slabs[1].error_ratio.lower,
                                  "upper": b.slabs[1].error_ratio.upper}


@pytest.mark.slow
def test_per_slab_pairs_are_certified_per_slab(chua):
    palm = with_design(chord_palm(chua, slabs=5), per_slab_eps=True)
    b = compute_bounds(palm, mode="certified", tolerance=0.02)
    pairs = {(sb.eps_f, sb.eps_g) for sb in b.slabs if sb.error_abs is not None}
    assert len(pairs) >= 2                       # not just the global pair copied
    for s, sb in zip(palm.slabs, b.slabs):
        if s.contains_origin:
            continue
        assert sb.eps_g <= b.eps_g.value + 1e-12 or sb.eps_f <= b.eps_f.value + 1e-12
        pts = slab_points(palm, s, per_dim=9, extra=5000)
        e = np.linalg.norm(palm.error(s, pts), axis=1)
        assert np.all(e <= sb.eps_f * np.linalg.norm(pts, axis=1) + sb.eps_g)


def test_exact_palm_gives_rounding_level_eps(chua):
    """A linear plant with its own linearisation on every slab: every sup is 0 (up to rounding),
    reached through the absolute floor rather than a budget-exhausting relative gap."""
    o = chua.slabs[chua.origin_slab]
    X = sp.Matrix(chua.symbols)
    f = sp.Matrix(o.Abar) * X
    slabs = tuple(dataclasses.replace(s, A=o.A.copy(), B=o.B.copy(), C=np.zeros(3))
                  for s in chua.slabs)
    lin = dataclasses.replace(chua, f=f, jacobian=f.jacobian(X), slabs=slabs, _numeric={})
    b = compute_bounds(lin, mode="certified")
    for sb in b.slabs:
        for br in (sb.error_ratio, sb.error_abs):
            if br is not None:
                assert br.converged and 0.0 <= br.lower <= br.upper < 1e-11
    assert max(b.eps_f0.value, b.eps_f.value, b.eps_g.value) < 1e-11


def test_a_rounding_level_pair_is_taken_without_a_certification():
    """dc_motor's slabs beyond the friction transition: tanh(w/ws) is +-1 to 1e-20 there, so
    the PALM is exact up to rounding. Their per-slab pair is (0, sup ||e||) at once (no branch
    and bound could certify a smaller b below the rounding floor), and it is valid."""
    from ismpc_gen.spec import load_spec

    palm = build_palm(load_spec("dc_motor"))
    j = 0
    reg = bnd.slab_region(palm, palm.slabs[j])
    enc, mx = bnd.Enclosure(palm), bnd.Maximiser(palm)
    ratio, _, _ = bnd.bracket(bnd.make_objective(palm, enc, reg, "ratio"), mx, 0.01, 0)
    absb, pts, _ = bnd.bracket(bnd.make_objective(palm, enc, reg, "abs"), mx, 0.01, 0)
    floor = bnd.make_objective(palm, enc, reg, "pair").atol
    assert 0 < absb.upper <= floor
    known = bnd.PairPoints({j: []})
    for x in pts:
        known.add(j, palm, palm.slabs[j], x)
    a, b_lo, bc, evals = bnd.certify_pair(palm, enc, {j: reg}, mx, known, [j], 1.0,
                                          ratio.upper, absb.upper, 0.01)
    assert (a, bc, evals) == (0.0, absb.upper, 0) and 0.0 <= b_lo <= bc
    sp_ = dense_points(reg.lo, reg.hi, 7, 3000)
    assert np.all(np.linalg.norm(palm.error(palm.slabs[j], sp_), axis=1) <= bc)


def test_a_pair_run_out_of_budget_still_certifies_its_lifted_b():
    """maglev's slab 2, with a budget far too small to certify any margin: each run still
    bounds the excess ||e|| - a ||xbar|| - b from above by U, so the pair (a, b + U) is
    returned, and it holds on the slab (dense sampling), where the runs alone give up (None)."""
    from ismpc_gen.spec import load_spec

    palm = build_palm(load_spec("maglev"))
    j = 2
    slab = palm.slabs[j]
    reg = bnd.slab_region(palm, slab)
    enc, mx = bnd.Enclosure(palm), bnd.Maximiser(palm)
    ratio, _, _ = bnd.bracket(bnd.make_objective(palm, enc, reg, "ratio"), mx, 0.05, 0)
    absb, pts, _ = bnd.bracket(bnd.make_objective(palm, enc, reg, "abs"), mx, 0.05, 0)
    known = bnd.PairPoints({j: []})
    for x in pts:
        known.add(j, palm, slab, x)
    w = absb.upper / ratio.upper
    out = bnd.certify_pair(palm, enc, {j: reg}, mx, known, [j], w, ratio.upper, absb.upper,
                           0.01, budget=2)
    assert out is not None
    a, b_lo, bc, _ = out
    assert 0 <= b_lo <= bc and a >= 0
    xs = dense_points(reg.lo, reg.hi, 5, 20000)
    e = np.linalg.norm(palm.error(slab, xs), axis=1)
    assert np.all(e <= a * np.linalg.norm(xs, axis=1) + bc)


def test_pole_on_the_box_edge_is_an_error_in_certified_mode():
    """tan(x1) on [-pi/2, pi/2]: the float box stops just short of the pole, so validation
    passes, but the certified sup is unbounded: a one-line InputError, not eps = inf."""
    from ismpc_gen.errors import InputError
    from ismpc_gen.spec import parse_spec

    src = """
name = "pole"
states = ["x1", "x2"]
inputs = ["u"]
[parameters]
g = 9.8
M = 4.0
m = 2.0
l = 0.5
a = "1/(M + m)"
[dynamics]
x1 = "x2 + 0.001*tan(x1)"
x2 = "(g*sin(x1) - a*m*l*x2**2*sin(2*x1)/2 - a*cos(x1)*u)/(4*l/3 - a*m*l*cos(x1)**2)"
[region]
x1 = ["-pi/2", "pi/2"]
x2 = [-3, 3]
u = [-300, 300]
[partition]
theta = { x1 = 1 }
slabs = 1
[design]
bounds = "certified"
"""
    palm = build_palm(parse_spec(src, origin="test"))
    with pytest.raises(InputError, match=r"^region: the sup of .* on slab 0 is unbounded"):
        compute_bounds(palm, tolerance=0.05)


# ----------------------------------------------------------------------------- any theta


THREE_SPEC = """
name = "three"
states = ["q", "w", "z"]
inputs = ["u"]
[dynamics]
q = "w"
w = "-sin(q) - 0.5*w + 0.3*z"
z = "-z + u"
[region]
q = [-1, 1]
w = [-1, 1]
z = [-1, 1]
u = [-2, 2]
[partition]
theta = { q = 1, w = 0.2 }
slabs = 5
[design]
bounds = "certified"
"""


def mixed_palm(theta="{ x1 = 1, x2 = 1 }"):
    from ismpc_gen.spec import parse_spec

    return build_palm(parse_spec(MIXED_SPEC.replace("THETA", theta), origin="test"))


@pytest.fixture(scope="module")
def mixed():
    palm = mixed_palm()
    return palm, compute_bounds(palm, mode="certified", tolerance=0.01, workers=1)


@pytest.fixture(scope="module")
def three():
    from ismpc_gen.spec import parse_spec

    palm = build_palm(parse_spec(THREE_SPEC, origin="test"))
    return palm, compute_bounds(palm, mode="certified", tolerance=0.01, workers=1)


def box_slab_points(palm, slab, n=60000, seed=0):
    """Seeded points of box ∩ slab: random ones, and ones on the two slab faces and on box faces
    (a coordinate with theta_j != 0 solved for the slab level; other coordinates snapped to a
    box face with probability 1/3), so that vertices and edges of box ∩ slab are near."""
    rng = np.random.default_rng(seed)
    lo, hi = palm.lower.astype(float), palm.upper.astype(float)
    th = np.asarray(slab.theta, dtype=float)
    nz = np.flatnonzero(th)
    x = lo + (hi - lo) * rng.random((n, palm.N))
    snap = rng.random(x.shape) < 1 / 3
    x = np.where(snap, np.where(rng.random(x.shape) < 0.5, lo, hi), x)
    t = rng.uniform(slab.lower, slab.upper, n)
    t[: n // 4], t[n // 4: n // 2] = slab.lower, slab.upper
    j = rng.choice(nz, n)
    rows = np.arange(n)
    x[rows, j] = (t - (x @ th - x[rows, j] * th[j])) / th[j]
    s = x @ th
    keep = (np.all((x >= lo) & (x <= hi), axis=1) & (s >= slab.lower - 1e-12)
            & (s <= slab.upper + 1e-12))
    return x[keep]


def assert_brackets_hold(palm, b):
    """Certified, finite, converged brackets whose upper ends bound ||e||/||xbar|| and ||e||
    (numpy, from the PALM) on dense points of box ∩ slab, and whose lower ends are attained."""
    for s, sb in zip(palm.slabs, b.slabs):
        pts = box_slab_points(palm, s, seed=s.index)
        assert len(pts) > 10000
        e = np.linalg.norm(palm.error(s, pts), axis=1)
        r = np.linalg.norm(pts, axis=1)
        for br, vals in ((sb.error_ratio, e[r > 0] / r[r > 0]), (sb.error_abs, e)):
            if br is None:
                assert s.contains_origin
                continue
            assert math.isfinite(br.upper) and br.converged
            assert 0 <= br.lower <= br.upper and br.gap <= 0.01 * (1 + 1e-9)
            assert float(np.max(vals)) <= br.upper
            x = np.array(br.argmax)                      # the lower end is attained there
            assert bnd.slab_region(palm, s).inside(x)
            ex = np.linalg.norm(palm.error(s, x))
            v = ex if br is sb.error_abs else ex / np.linalg.norm(x)
            assert br.lower <= v * (1 + 1e-12)


def test_mixed_theta_gives_finite_certified_bounds(mixed):
    """theta = x1 + x2: every slab's bounding box contains 0 (the old root bound was inf and
    counted as converged); the brackets are finite, certified and hold on box ∩ slab."""
    palm, b = mixed
    assert any(bnd.slab_region(palm, s).lo[0] < 0 < bnd.slab_region(palm, s).hi[0]
               for s in palm.slabs if not s.contains_origin)
    assert b.mode == "certified"
    assert all(math.isfinite(v.value) for v in (b.eps_f0, b.eps_f, b.eps_g))
    assert_brackets_hold(palm, b)


def test_three_state_mixed_theta_is_certified(three):
    """theta = q + 0.2 w on a three-state plant, 5 slabs, certified mode."""
    palm, b = three
    assert_brackets_hold(palm, b)
    assert b.eps_f0.value == b.slabs[palm.origin_slab].error_ratio.upper


def test_mixed_theta_certified_pair_holds(mixed):
    palm, b = mixed
    for s, sb in zip(palm.slabs, b.slabs):
        pts = box_slab_points(palm, s, n=30000, seed=10 + s.index)
        e = np.linalg.norm(palm.error(s, pts), axis=1)
        r = np.linalg.norm(pts, axis=1)
        if s.contains_origin:
            assert np.all(e <= b.eps_f0.value * r + 1e-15)
        else:
            assert np.all(e <= sb.eps_f * r + sb.eps_g)
            assert np.all(e <= b.eps_f.value * r + b.eps_g.value)


def test_workers_give_identical_results(mixed):
    """A pool of 2 workers gives the serial run's floats, argmaxes and counts, in order."""
    palm, b1 = mixed
    b2 = compute_bounds(palm, mode="certified", tolerance=0.01, workers=2,
                        cache=bnd.BoundsCache())

    def key(b):
        brs = [(br.lower, br.upper, br.argmax, br.evaluations, br.boxes, br.converged)
               for sb in b.slabs for br in (sb.error_ratio, sb.error_abs) if br is not None]
        return (bounds_to_dict(b), brs, b.tradeoff, b.split, b.weight, b.evaluations,
                [(sb.eps_f, sb.eps_g) for sb in b.slabs])

    assert key(b2) == key(b1)


def test_serial_and_pool_agree_on_an_axis_theta(chua):
    palm = chord_palm(chua, slabs=3)
    b1 = compute_bounds(palm, mode="sampled", workers=1, cache=bnd.BoundsCache())
    b2 = compute_bounds(palm, mode="sampled", workers=2, cache=bnd.BoundsCache())
    assert bounds_to_dict(b1) == bounds_to_dict(b2)
    assert [sb.error_ratio.argmax for sb in b1.slabs] == [sb.error_ratio.argmax
                                                          for sb in b2.slabs]


def test_workers_must_be_positive(chua):
    with pytest.raises(InputError, match="workers"):
        compute_bounds(chua, mode="sampled", workers=0)


def test_work_items_pickle_without_solver_objects(mixed):
    """The per-sup work items are plain data (the palm as bytes): CasADi and flint objects are
    built inside the worker."""
    import pickle

    palm, _ = mixed
    problem = bnd.Problem.of(palm)
    task = bnd.SupTask(problem, bnd.slab_region(palm, palm.slabs[1]), "abs", 0.05, 1)
    blob = pickle.dumps(task)
    assert b"casadi" not in blob and b"flint" not in blob
    out = bnd.run_sup(pickle.loads(blob))
    assert out[0] == "ok" and isinstance(out[1], bnd.Bracket)
    pickle.dumps(out)                         # and the result travels back


class _InfObjective(bnd.ErrorNorm):
    """An objective whose enclosure is infinite on every box of width above ``finite_below``
    (relative), and the float value elsewhere."""

    finite_below = 0.0

    def upper(self, lo, hi):
        self.boxes += 1
        rel = (hi - lo) / (self.region.hi - self.region.lo)
        if float(rel.max()) >= self.finite_below:
            return math.inf
        return float(np.max(self.values(np.vstack([lo, hi, (lo + hi) / 2])))) * 1.5 + 1.0


def test_an_infinite_upper_bound_is_never_converged(chua):
    palm = chord_palm(chua, slabs=3)
    reg = bnd.slab_region(palm, palm.slabs[0])
    obj = _InfObjective(palm, bnd.Enclosure(palm), reg)
    res = bnd.branch_and_bound(obj, 0.5, 1.0, reg.lo.copy())
    assert not res.converged and math.isinf(res.upper)
    assert res.singular is not None and reg.inside(res.singular)      # a point, in the slab
    assert res.splits < 500                   # the dive reaches a tiny box, not the budget
    br, _, singular = bnd.bracket(obj, bnd.Maximiser(palm), 0.5, 1)
    assert not br.converged and math.isinf(br.upper) and singular is not None


def test_an_infinite_root_bound_is_refined_not_accepted(chua):
    """Infinite on big boxes only: the branch and bound must split on to a finite bound."""
    palm = chord_palm(chua, slabs=3)
    reg = bnd.slab_region(palm, palm.slabs[0])
    obj = _InfObjective(palm, bnd.Enclosure(palm), reg)
    obj.finite_below = 0.3
    res = bnd.branch_and_bound(obj, 0.9, 1.0, reg.lo.copy())
    assert math.isfinite(res.upper) and res.converged and res.singular is None
    assert res.splits > 0


def test_unbounded_sup_names_the_point():
    """tan(x1) with x1 up to the float just below pi/2 (validation passes): the enclosure stays
    infinite at the pole, on a slab of a mixed theta; the error names the point."""
    from ismpc_gen.spec import parse_spec

    src = MIXED_SPEC.replace("THETA", "{ x1 = 1, x2 = 1 }")
    src = src.replace('x1 = "x2"', 'x1 = "x2 + 0.001*tan(x1)"')
    src = src.replace("x1 = [-1, 1]", 'x1 = ["-pi/2", "pi/2"]')
    palm = build_palm(parse_spec(src, origin="test"))
    with pytest.raises(InputError, match=r"^region: the sup of .* on slab \d is unbounded .* "
                                         r"around xbar = \(x1=-?1.57079"):
        compute_bounds(palm, mode="certified", tolerance=0.05, workers=1)


def min_norm(lo, hi, th, sig) -> float:
    """min ||x|| on box ∩ slab, by a QP (piqp)."""
    import piqp

    N = len(lo)
    s = piqp.DenseSolver()
    s.settings.verbose = False
    s.settings.eps_abs = s.settings.eps_rel = 1e-12
    s.setup(np.eye(N), np.zeros(N), None, None, np.asfortranarray(th[None, :]),
            np.array([sig[0]]), np.array([sig[1]]), lo, hi)
    assert s.solve() == piqp.PIQP_SOLVED
    return float(np.linalg.norm(s.result.x))


@pytest.mark.parametrize("seed", range(3))
def test_geometry_of_box_and_slab(seed):
    """The outer box, the lower bound of ||xbar|| and the LP bound on box ∩ slab are sound
    (dense points of box ∩ slab) and sharp (against scipy's LP and the points themselves)."""
    from scipy.optimize import linprog

    rng = np.random.default_rng(seed)
    N = 4
    for _ in range(20):
        lo = rng.uniform(-2, 0.5, N)
        hi = lo + rng.uniform(0.1, 2, N)
        th = rng.normal(size=N) * (rng.random(N) < 0.8)
        th[:2] = rng.normal(size=2)
        c0 = rng.uniform(lo, hi)
        mid = float(th @ c0)
        sig = (mid - rng.uniform(0.01, 1), mid + rng.uniform(0.01, 1))
        tha = [arb(float(t)) for t in th]
        box = bnd.shrink_box(tha, th, sig, lo, hi)
        assert box is not None
        pts = lo + (hi - lo) * rng.random((40000, N))
        s = pts @ th
        pts = pts[(s >= sig[0]) & (s <= sig[1])]
        assert np.all(pts >= box[0]) and np.all(pts <= box[1])
        A = np.vstack([th, -th])
        b = np.array([sig[1], -sig[0]])
        for j in range(N):
            for sign in (1, -1):
                c = np.zeros(N)
                c[j] = sign
                r = linprog(c, A_ub=A, b_ub=b, bounds=list(zip(lo, hi)), method="highs")
                v = r.x[j]
                edge = box[0][j] if sign > 0 else box[1][j]
                assert abs(edge - v) <= 1e-9 * (1 + abs(v))
        d = bnd.dist_low_bound(lo, hi, th, tha, sig)
        nx = np.linalg.norm(pts, axis=1)
        box_d = float(np.linalg.norm(np.clip(0.0, lo, hi)))
        assert d <= nx.min()
        exact = min_norm(lo, hi, th, sig)
        assert d <= exact * (1 + 1e-9) + 1e-12
        assert max(d, box_d) >= exact * (1 - 1e-6) - 1e-9     # sharp: the dual is tight
        obj = type("O", (), {})()
        obj.thl, obj.sig, obj.thf = list(th), sig, th
        m = rng.normal(size=N)
        rr = np.abs(rng.normal(size=N)) * (rng.random(N) < 0.5)
        c = (lo + hi) / 2
        frame = bnd.Objective.cut_frame(obj, lo, hi, c)
        up = bnd.Objective.lin_sup(obj, list(m), list(rr), frame)
        dd = pts - c
        assert float(np.max(dd @ m + np.abs(dd) @ rr)) <= up
        if not rr.any():
            r = linprog(-m, A_ub=A, b_ub=b, bounds=list(zip(lo, hi)), method="highs")
            assert up <= -r.fun - m @ c + 1e-9 * (1 + abs(r.fun))


def test_slab_coordinates_reproduce_f(mixed, three):
    """The slab-coordinate tapes are f(T y): compared with the PALM's numpy f at random y."""
    for palm, _ in (mixed, three):
        fr = bnd.Enclosure(palm).frame(palm.theta)
        assert fr.theta[fr.k] != 0
        rng = np.random.default_rng(1)
        for y in palm.lower + (palm.upper - palm.lower) * rng.random((20, palm.N)):
            x = fr.to_x(y)
            got = [float(v.mid()) for v in fr.f([arb(float(t)) for t in y])]
            assert got == pytest.approx(palm.f_numeric(x), rel=1e-12, abs=1e-12)
            xs = fr.xbox([arb(float(t)) for t in y])
            assert [float(v.mid()) for v in xs] == pytest.approx(x, rel=1e-12, abs=1e-15)


@pytest.mark.parametrize("coef, inert", [("0.25", [2, 3]), ("0.3", [3])])
def test_inert_coordinates_are_those_e_ignores(coef, inert, mixed):
    """u (and z when its coefficient is a double exactly: 0.25, not 0.3) enter the three-state
    plant linearly with the PALM's own slopes and theta does not involve them: e does not depend
    on them, so the branch and bound fixes them where |xbar_j| is smallest."""
    from ismpc_gen.spec import parse_spec

    palm = build_palm(parse_spec(THREE_SPEC.replace("0.3*z", f"{coef}*z"), origin="test"))
    for s in palm.slabs:
        assert bnd.inert_coordinates(palm, s) == inert
        x = np.array([0.3, -0.2, 0.1, 0.5])
        for j in inert:
            y = x.copy()
            y[j] = -0.7
            assert palm.error(s, x) == pytest.approx(palm.error(s, y), rel=0, abs=1e-15)
        reg = bnd.slab_region(palm, s)
        lo, hi = bnd.make_objective(palm, bnd.Enclosure(palm), reg, "ratio").root()
        assert all(lo[j] == hi[j] == 0.0 for j in inert)
    mp, _ = mixed
    assert all(bnd.inert_coordinates(mp, s) == [2] for s in mp.slabs)


# ----------------------------------------------------------------------------- per-slab cache

def axis_palm():
    """MIXED_SPEC's plant on 5 slabs along x1 (slab 2 holds the origin)."""
    from ismpc_gen.spec import parse_spec

    return build_palm(parse_spec(MIXED_SPEC.replace("THETA", "{ x1 = 1 }"), origin="test"))


def split_slab(palm, j):
    """The PALM with slab j split at its midpoint (operating points at the new centres, the
    other slabs unchanged)."""
    from ismpc_gen.spec import with_partition

    spec = palm.spec
    bps, ops = list(spec.breakpoints), list(spec.operating_points)
    a, b = bps[j], bps[j + 1]
    mid = 0.5 * (a + b)
    op = [0.0] * palm.N
    pieces = []
    for lo, hi in ((a, mid), (mid, b)):
        op = list(op)
        op[0] = 0.5 * (lo + hi)
        pieces.append(tuple(op))
    return build_palm(with_partition(spec, bps[: j + 1] + [mid] + bps[j + 1:],
                                     ops[:j] + pieces + ops[j + 1:]))


def result_key(b):
    """Everything a run produces but its times: floats, argmaxes, counts, pairs, in order."""
    brs = [(br.lower, br.upper, br.argmax, br.evaluations, br.boxes, br.converged)
           for sb in b.slabs for br in (sb.error_ratio, sb.error_abs) if br is not None]
    return (bounds_to_dict(b), brs, b.tradeoff, b.split, b.weight, b.evaluations,
            [(sb.eps_f, sb.eps_g) for sb in b.slabs],
            (b.eps_f0, b.eps_f, b.eps_g))


@pytest.fixture(scope="module")
def cached_refinement():
    """A 5-slab run and its refinement (slab 3 split) on one cache, with the lookups counted."""
    palm = axis_palm()
    cache = bnd.BoundsCache()
    base = compute_bounds(palm, mode="certified", tolerance=0.01, workers=1, cache=cache)
    first = (cache.hits, cache.misses)
    fine = split_slab(palm, 3)
    refined = compute_bounds(fine, mode="certified", tolerance=0.01, workers=1, cache=cache)
    return palm, base, first, fine, refined, (cache.hits - first[0], cache.misses - first[1])


def test_refinement_recomputes_only_the_new_slabs(cached_refinement):
    """5 slabs: 5 ratio + 4 abs sups and 4 per-slab pairs, all computed. Split slab 3: its two
    halves (2 x (ratio, abs, pair)) are computed, the 4 unchanged slabs (1 + 3 x 2 sups, 3
    pairs) come from the cache, though 4 of them moved (slab 4 is now slab 5)."""
    palm, base, first, fine, refined, second = cached_refinement
    assert base.split == "search" and len(fine.slabs) == 6
    assert first == (0, 13) and base.reused == 0
    assert second == (10, 6) and refined.reused == 10
    for old, new in ((0, 0), (1, 1), (2, 2), (4, 5)):
        assert refined.slabs[new].error_ratio == base.slabs[old].error_ratio
        assert refined.slabs[new].error_abs == base.slabs[old].error_abs
        assert (refined.slabs[new].eps_f, refined.slabs[new].eps_g) == \
            (base.slabs[old].eps_f, base.slabs[old].eps_g)


def test_warm_cache_gives_the_cold_runs_results(cached_refinement):
    """The refined partition with the warm cache (most slabs computed in the 5-slab partition,
    at other positions) is exactly a cold run with an empty cache: floats, argmaxes, counts."""
    palm, base, _, fine, refined, _ = cached_refinement
    cold = bnd.BoundsCache()
    again = compute_bounds(fine, mode="certified", tolerance=0.01, workers=1, cache=cold)
    assert (cold.hits, again.reused) == (0, 0)
    assert result_key(again) == result_key(refined)
    # the seed comes from the slab's content, not its position
    s = fine.slabs[5]
    moved = dataclasses.replace(s, index=0)
    content = bnd.palm_content(fine)
    assert bnd.sup_identity(content, s, "ratio", 0.01, "certified") == \
        bnd.sup_identity(content, moved, "ratio", 0.01, "certified")
    assert bnd.sup_identity(content, s, "ratio", 0.01, "certified") != \
        bnd.sup_identity(content, s, "abs", 0.01, "certified")
    assert bnd.sup_identity(content, s, "ratio", 0.01, "certified") != \
        bnd.sup_identity(content, s, "ratio", 0.02, "certified")


def test_disk_cache_round_trips(tmp_path, monkeypatch, cached_refinement):
    """A directory-backed cache writes one JSON file per work item; a new cache object on the
    same directory (nothing in memory) serves every item from disk, with identical results;
    ISMPC_GEN_CACHE_DIR makes the default cache that one."""
    palm, base, *_ = cached_refinement
    disk = bnd.BoundsCache(tmp_path)
    b1 = compute_bounds(palm, mode="certified", tolerance=0.01, workers=1, cache=disk)
    files = sorted(tmp_path.glob("*.json"))
    assert len(files) == 13 and not list(tmp_path.glob(".tmp-*"))
    json.loads(files[0].read_text())
    again = bnd.BoundsCache(tmp_path)
    b2 = compute_bounds(palm, mode="certified", tolerance=0.01, workers=1, cache=again)
    assert (again.hits, again.misses, b2.reused) == (13, 0, 13)
    assert result_key(b2) == result_key(b1) == result_key(base)
    assert [sb.error_ratio.seconds for sb in b2.slabs] == \
        [sb.error_ratio.seconds for sb in b1.slabs]
    files[0].write_text("{not json")                    # a damaged file is recomputed
    third = bnd.BoundsCache(tmp_path)
    assert result_key(compute_bounds(palm, mode="certified", tolerance=0.01, workers=1,
                                     cache=third)) == result_key(b1)
    assert (third.hits, third.misses) == (12, 1)
    monkeypatch.setenv(bnd.CACHE_ENV, str(tmp_path))
    assert bnd.default_cache().directory == tmp_path
    assert bnd.default_cache() is bnd.default_cache()
    monkeypatch.delenv(bnd.CACHE_ENV)
    assert bnd.default_cache().directory is None


def test_cache_without_entries_and_the_workers_record(cached_refinement):
    """max_entries=0 keeps nothing; Bounds records the workers it ran with (refinements reuse
    them)."""
    palm, base, *_ = cached_refinement
    none = bnd.BoundsCache(max_entries=0)
    b = compute_bounds(palm, mode="sampled", workers=1, cache=none)
    compute_bounds(palm, mode="sampled", workers=1, cache=none)
    assert none.hits == 0 and len(none) == 0 and b.workers == 1 and base.workers == 1


# ----------------------------------------------------------------------------- flat maxima


@pytest.fixture(scope="module")
def boost():
    from ismpc_gen.spec import load_spec

    return build_palm(load_spec("boost"))


def _boost_ratio_sup(palm, slab) -> float:
    """The closed form: boost's error is e = (u - u_i) [x2 / L; -x1 / C] (bilinear terms about
    (0, 0, u_i)), L = C, so ||e|| / ||xbar|| = |u - u_i| ||x|| / (L sqrt(||x||^2 + u^2)),
    largest at the corner of largest ||x|| and at one of the slab's u-edges."""
    p = dict(palm.spec.parameters)
    L, C = float(p["L"]), float(p["C"])
    assert L == C
    R2 = max(a * a for a in (palm.lower[0], palm.upper[0])) + \
        max(a * a for a in (palm.lower[1], palm.upper[1]))
    ui = float(slab.operating_point[2])
    return max(abs(u - ui) * math.sqrt(R2) / (L * math.sqrt(R2 + u * u))
               for u in (float(slab.lower), float(slab.upper)))


@pytest.mark.slow
@pytest.mark.parametrize("j", [0, 2])
def test_bilinear_error_sup_is_bracketed_on_its_edge(boost, j):
    """A flat maximum (the ratio is within 1 % of its sup on most of the slab's u-edges): the
    bracket holds the closed form and closes to the tolerance (origin slab and another)."""
    slab = boost.slabs[j]
    obj = bnd.make_objective(boost, bnd.Enclosure(boost), bnd.slab_region(boost, slab), "ratio")
    br, _, _ = bnd.bracket(obj, bnd.Maximiser(boost), 0.01, 0)
    exact = _boost_ratio_sup(boost, slab)
    assert br.lower <= exact * (1 + 1e-12) and exact <= br.upper
    assert br.converged and br.upper <= 1.01 * br.lower


def test_a_monotone_box_becomes_the_face_that_holds_its_sup(boost):
    """On a box of boost's slab 0 beyond its operating point (u below u_i), the ratio grows as
    u falls: the node becomes the face u = lo, and its bound still covers the box's values.
    A box across u_i is not monotone in u and is kept whole."""
    from ismpc_gen.bounds.branch import monotone_face

    slab = boost.slabs[0]
    obj = bnd.make_objective(boost, bnd.Enclosure(boost), bnd.slab_region(boost, slab), "ratio")
    ui = float(slab.operating_point[2])
    lo = np.array([2.0, 5.0, float(slab.lower)])
    hi = np.array([2.5, 5.5, float(slab.lower) + 0.25 * (ui - float(slab.lower))])
    u = obj.upper(lo, hi)
    assert obj.monotone is not None and obj.monotone[2] == -1
    uf, lf, hf, _ = monotone_face(obj, u, lo, hi)
    assert lf[2] == hf[2] == lo[2] and np.array_equal(lf[:2], lo[:2])
    assert np.array_equal(hf[:2], hi[:2])
    pts = dense_points(lo, hi, 9, 3000)
    assert float(np.max(obj.values(pts))) <= uf <= u
    across = hi.copy()
    across[2] = ui + 0.01
    ua = obj.upper(lo, across)
    assert obj.monotone is not None and obj.monotone[2] == 0
    _, la, ha, _ = monotone_face(obj, ua, lo, across)
    assert (la[2], ha[2]) == (lo[2], across[2])


def test_the_theta_benchmark_times_computed_bounds_not_cache_hits():
    """The bench's timed runs follow a warm-up of the same plant: each must compute every sup
    (a cache hit would time a dictionary lookup)."""
    from ismpc_gen.bench import bounds as bench_bounds
    from ismpc_gen.spec import parse_spec

    palm = build_palm(parse_spec(MIXED_SPEC.replace("THETA", "{ x1 = 1 }"), origin="test"))
    compute_bounds(palm, mode="certified", workers=1)          # warms the default cache
    _, b = bench_bounds._timed(palm, 1, 1)
    assert b.reused == 0 and b.computed == b.tasks > 0


# ----------------------------------------------------------------------------- slope forms

@pytest.fixture(autouse=True, scope="module")
def _no_home_cache():
    """No test of this module writes to the user's cache directory: the default cache stays
    in memory (the tests that want a disk cache pass one, or set the variable themselves)."""
    with pytest.MonkeyPatch.context() as mp:
        mp.setenv(bnd.CACHE_ENV, "")
        yield


def bench_spec(name):
    from pathlib import Path

    from ismpc_gen import bench
    from ismpc_gen.spec import load_spec

    return build_palm(load_spec(str(Path(bench.__file__).parent / "specs" / f"{name}.toml")))


@pytest.fixture(scope="module")
def bergman():
    return bench_spec("bergman")


def _bergman_sups(palm, slab) -> tuple[float, float]:
    """The closed forms on a slab [x_l, x_h] of the glucose model, slabs on x: about the
    operating point (0, x0, 0, 0) e = -(x - x0) g e_g exactly, so ||e|| / ||xbar|| = |x - x0|
    |g| / sqrt(g^2 + x^2 + i^2 + u^2). It grows with |g| and falls with |i|, |u|: the sup has
    i = u = 0, |g| = G = 120; then |x - x0| G / sqrt(G^2 + x^2) is largest at an end of the
    slab (increasing away from x0, as G^2 > |x x0|). sup ||e|| = max |x - x0| G."""
    G = max(abs(float(palm.lower[0])), abs(float(palm.upper[0])))
    x0 = float(slab.operating_point[1])
    ends = (float(slab.lower), float(slab.upper))
    ratio = max(abs(x - x0) * G / math.sqrt(G * G + x * x) for x in ends)
    return ratio, max(abs(x - x0) for x in ends) * G


@pytest.mark.parametrize("j", range(7))
def test_multiscale_bilinear_sup_is_bracketed_to_one_percent(bergman, j):
    """Bergman's glucose model (g ~ 100, x ~ 0.1, u ~ 100): the ratio is within 1 % of its
    sup on most of the slab (a flat maximum across five orders of magnitude), where the
    classic forms stall (measured: 5-10 % gaps after 40000 bisections). With the slope forms
    every bracket holds the closed form and closes to 1 %, ratio and abs."""
    slab = bergman.slabs[j]
    enc, mx = bnd.Enclosure(bergman), bnd.Maximiser(bergman)
    reg = bnd.slab_region(bergman, slab)
    ratio, ab = _bergman_sups(bergman, slab)
    kinds = [("ratio", ratio)] + ([] if slab.contains_origin else [("abs", ab)])
    for kind, exact in kinds:
        obj = bnd.make_objective(bergman, enc, reg, kind, enclosures="slopes")
        br, _, _ = bnd.bracket(obj, mx, 0.01, 0)
        assert br.lower <= exact * (1 + 1e-9) and exact * (1 - 1e-9) <= br.upper, (kind, br)
        assert br.converged and br.upper <= 1.01 * br.lower


@pytest.mark.parametrize("j", range(5))
def test_bilinear_sup_with_slopes_is_bracketed_at_the_root(boost, j):
    """Boost (bilinear u x): with the slope forms the ratio's bracket holds the closed form on
    every slab and closes to 1 %; its sup ||e|| = max |u - u_i| sqrt(R2) / L too."""
    slab = boost.slabs[j]
    enc, mx = bnd.Enclosure(boost), bnd.Maximiser(boost)
    reg = bnd.slab_region(boost, slab)
    p = dict(boost.spec.parameters)
    R2 = max(a * a for a in (boost.lower[0], boost.upper[0])) + \
        max(a * a for a in (boost.lower[1], boost.upper[1]))
    ui = float(slab.operating_point[2])
    ab = max(abs(u - ui) for u in (slab.lower, slab.upper)) * math.sqrt(R2) / float(p["L"])
    kinds = [("ratio", _boost_ratio_sup(boost, slab))] + \
        ([] if slab.contains_origin else [("abs", ab)])
    for kind, exact in kinds:
        obj = bnd.make_objective(boost, enc, reg, kind, enclosures="slopes")
        br, _, _ = bnd.bracket(obj, mx, 0.01, 0)
        assert br.lower <= exact * (1 + 1e-9) and exact * (1 - 1e-9) <= br.upper, (kind, br)
        assert br.converged and br.upper <= 1.01 * br.lower


def test_the_slope_form_of_a_bilinear_error_is_its_sup_on_the_whole_slab(bergman):
    """One box, the whole slab: the quotient of enclosures is off by orders of magnitude (g
    spans 0), the slope form charges (x - x0) g to g and gives max |x - x0| (the sup, up to
    G / sqrt(G^2 + x^2) = 1 - 1e-7)."""
    slab = bergman.slabs[3]
    reg = bnd.slab_region(bergman, slab)
    enc = bnd.Enclosure(bergman)
    exact, _ = _bergman_sups(bergman, slab)
    classic = bnd.make_objective(bergman, enc, reg, "ratio",
                                 enclosures="classic").upper(reg.lo, reg.hi)
    slopes = bnd.make_objective(bergman, enc, reg, "ratio", enclosures="slopes")
    u = slopes.upper(reg.lo, reg.hi)
    assert classic > 100 * exact
    assert exact <= u <= exact * (1 + 1e-6)


def test_slope_tape_encloses_every_function():
    """For every function the tape knows: on random boxes, about centres inside and outside
    the box, f(x) lies in f(c) + S (x - c) and in the tape's box enclosure, at random x."""
    from ismpc_gen.bounds.slopes import SlopeTape

    x, y = sp.symbols("x y")
    exprs = [sp.sin(x) * y, sp.cos(x) + sp.exp(y), sp.tan(x / 3), sp.log(2 + x),
             sp.tanh(x * y), sp.sinh(x) - sp.cosh(y), sp.atan(x) * y ** 2, sp.asin(x / 2),
             sp.acos(y / 3), sp.sqrt(3 + x), (2 + x) ** -2, (1 + y ** 2) ** sp.Rational(1, 3),
             (2 + x) ** (y / 2), 1 / (3 + x * y), x ** 3 * y - x * y ** 4, 1 / sp.sqrt(2 + y),
             sp.Float("0.3") * x * (y + 1.7)]
    tape = SlopeTape(exprs, [x, y])
    val = bnd.ArbTape(exprs, [x, y])
    rng = np.random.default_rng(3)
    for _ in range(40):
        lo = rng.uniform(-1, 0.9, 2)
        hi = lo + rng.uniform(0, 1.0, 2) * (1 - lo)
        c = rng.uniform(-1, 1, 2)
        xs = [bnd.ball(float(a), float(b)) for a, b in zip(lo, hi)]
        cs = [arb(float(v)) for v in c]
        out = tape.slopes(xs, cs, [1.0, rng.uniform(0.01, 100)])
        for _ in range(10):
            pt = lo + (hi - lo) * rng.random(2)
            fx = val([arb(float(v)) for v in pt])
            for k, (fc, S, V) in enumerate(out):
                r = fc
                for j, sj in S.items():
                    r = r + sj * (arb(float(pt[j])) - cs[j])
                assert r.overlaps(fx[k]), (k, exprs[k], lo, hi, c, pt)
                assert V.overlaps(fx[k]), (k, exprs[k])


def test_spectral_bound_is_above_the_norm_of_every_dominated_matrix():
    from ismpc_gen.bounds.slopes import spectral_up

    rng = np.random.default_rng(5)
    for n, m in ((1, 1), (3, 4), (6, 7), (2, 9)):
        M = rng.random((n, m)) * rng.choice([1e-6, 1.0, 1e6])
        M[rng.random((n, m)) < 0.3] = 0.0
        s = spectral_up(M)
        assert np.linalg.norm(M, 2) <= s <= np.linalg.norm(M, 2) * (1 + 1e-9) + 1e-300
        for _ in range(5):
            A = M * rng.uniform(-1, 1, (n, m))
            assert np.linalg.norm(A, 2) <= s
    assert spectral_up(np.zeros((2, 3))) == 0.0
    assert spectral_up(np.array([[1.0, math.inf]])) == math.inf


def test_vertex_form_bounds_every_point_and_slope_of_the_box():
    """For s in S (interval matrix) and x in the box: ||s (x - p) + e_p|| - a w^T x is below
    max_v G_v - a L_v, and ||s (x - p) + e_p|| / w^T x below max_v G_v / L_v."""
    from ismpc_gen.bounds.slopes import unit_below, vertex_excess, vertex_form, vertex_ratio

    rng = np.random.default_rng(11)
    for trial in range(30):
        n, N = rng.integers(1, 4), rng.integers(1, 6)
        smid, srad = rng.normal(size=(n, N)), rng.random((n, N)) * 0.3
        emid, erad = rng.normal(size=n) * 0.1, rng.random(n) * 0.05
        lo = rng.uniform(0.5, 2.0, N) * rng.choice([-1, 1], N)
        hi = lo + rng.uniform(0.01, 1.0, N)
        if trial % 3 == 0:
            hi[0] = lo[0]                       # a degenerate side
        p = rng.normal(size=N)
        om = unit_below((lo + hi) / 2)
        assert np.linalg.norm(om) <= 1.0
        G, L = vertex_form(smid, srad, emid, erad, p, lo, hi, om)
        a, b = float(rng.random()), float(rng.random())
        ex, rt = vertex_excess(G, L, a, b), vertex_ratio(G, L)
        for _ in range(200):
            x = lo + (hi - lo) * rng.random(N)
            s = smid + srad * rng.uniform(-1, 1, (n, N))
            e = emid + erad * rng.uniform(-1, 1, n)
            val = float(np.linalg.norm(s @ (x - p) + e))
            assert val - a * float(om @ x) - b <= ex
            assert val - a * float(np.linalg.norm(x)) - b <= ex
            if np.all(L > 0):
                assert val / float(np.linalg.norm(x)) <= rt
    assert vertex_form(np.zeros((1, 9)), np.zeros((1, 9)), np.zeros(1), np.zeros(1),
                       np.zeros(9), -np.ones(9), np.ones(9), np.ones(9) / 3) is None


@pytest.fixture(scope="module")
def slopes_bounds(chua, pendulum):
    return {name: compute_bounds(palm, mode="certified", tolerance=0.01,
                                 enclosures="slopes", cache=bnd.BoundsCache(max_entries=0))
            for name, palm in (("chua", chua), ("pendulum", pendulum))}


@pytest.mark.parametrize("name", ["chua", "pendulum"])
def test_slope_brackets_contain_dense_sampling_and_close(name, chua, pendulum, slopes_bounds,
                                                         chua_bounds, pendulum_bounds):
    """The slope forms are enclosures: on the shipped examples (transcendental f, input gains
    that depend on the state) every bracket holds the densely sampled sup and closes to 1 %;
    the lower ends are the classic run's (the same multistart)."""
    palm = {"chua": chua, "pendulum": pendulum}[name]
    b, classic = slopes_bounds[name], {"chua": chua_bounds, "pendulum": pendulum_bounds}[name]
    assert b.enclosures == "slopes" and classic.enclosures == "classic"
    for s, sb, cb in zip(palm.slabs, b.slabs, classic.slabs):
        assert sb.error_ratio.lower == pytest.approx(cb.error_ratio.lower, rel=1e-9)
        pts = slab_points(palm, s, per_dim=9 if palm.N == 4 else 15)
        e = np.linalg.norm(palm.error(s, pts), axis=1)
        r = np.linalg.norm(pts, axis=1)
        keep = r > 0
        assert_below(palm, s, pts[keep], e[keep] / r[keep], sb.error_ratio.upper, 1)
        assert sb.error_ratio.gap <= 0.01 * (1 + 1e-9) and sb.error_ratio.converged
        if sb.error_abs is not None:
            assert_below(palm, s, pts, e, sb.error_abs.upper, 0)
            assert sb.error_abs.gap <= 0.01 * (1 + 1e-9)


def test_certified_pairs_hold_with_slopes(chua, slopes_bounds):
    """Each slab's pair from the slope forms holds at dense samples of its slab."""
    b = slopes_bounds["chua"]
    for s, sb in zip(chua.slabs, b.slabs):
        if s.contains_origin:
            continue
        pts = slab_points(chua, s, per_dim=9, extra=5000)
        e = np.linalg.norm(chua.error(s, pts), axis=1)
        r = np.linalg.norm(pts, axis=1)
        assert float(np.max(e - sb.eps_f * r - sb.eps_g)) <= 1e-12 * (1 + sb.eps_g)


def test_unknown_enclosures_is_an_input_error(chua, monkeypatch):
    with pytest.raises(InputError, match="unknown enclosures"):
        compute_bounds(chua, mode="sampled", enclosures="fast")
    monkeypatch.setenv("ISMPC_GEN_ENCLOSURES", "nope")
    with pytest.raises(InputError, match="ISMPC_GEN_ENCLOSURES"):
        compute_bounds(chua, mode="sampled")


def test_a_cache_never_answers_for_other_enclosures(chua, monkeypatch):
    """Each enclosure has its own keys, whatever the default: a cache filled while "classic"
    was the default (the disk caches of earlier releases) computes every sup anew under the
    "slopes" default, and answers every sup of its own set."""
    from ismpc_gen.bounds import stage

    cache = bnd.BoundsCache()
    monkeypatch.setattr(stage, "DEFAULT_ENCLOSURES", "classic")
    old = compute_bounds(chua, mode="certified", tolerance=0.05, workers=1, cache=cache)
    monkeypatch.setattr(stage, "DEFAULT_ENCLOSURES", "slopes")
    new = compute_bounds(chua, mode="certified", tolerance=0.05, workers=1, cache=cache)
    assert old.enclosures == "classic" and new.enclosures == "slopes"
    assert new.reused == 0 and new.computed == old.computed
    again = compute_bounds(chua, mode="certified", tolerance=0.05, workers=1, cache=cache,
                           enclosures="classic")
    assert again.reused == again.tasks and again.eps_f0.upper == old.eps_f0.upper
    assert new.eps_f0.upper < old.eps_f0.upper        # the slope forms are tighter


# ----------------------------------------------------------------------------- the disk cache

def test_default_cache_directory(monkeypatch, tmp_path):
    """ISMPC_GEN_CACHE_DIR (empty: memory only), else $XDG_CACHE_HOME/ismpc-gen/bounds, else
    ~/.cache/ismpc-gen/bounds; none under a running pytest unless the variable says so."""
    monkeypatch.delenv(bnd.CACHE_ENV, raising=False)
    assert bnd.default_directory() is None          # PYTEST_CURRENT_TEST is set
    monkeypatch.delenv("PYTEST_CURRENT_TEST")
    monkeypatch.setenv("XDG_CACHE_HOME", str(tmp_path / "xdg"))
    assert bnd.default_directory() == tmp_path / "xdg" / "ismpc-gen" / "bounds"
    c = bnd.default_cache()
    assert c.directory == tmp_path / "xdg" / "ismpc-gen" / "bounds" and c.directory.is_dir()
    assert bnd.cache_location() == str(c.directory)
    monkeypatch.setenv("XDG_CACHE_HOME", "relative/ignored")
    monkeypatch.setenv("HOME", str(tmp_path / "home"))
    assert bnd.default_directory() == tmp_path / "home" / ".cache" / "ismpc-gen" / "bounds"
    monkeypatch.setenv(bnd.CACHE_ENV, "")
    assert bnd.default_directory() is None and bnd.default_cache().directory is None
    assert bnd.cache_location() == "this process's memory"
    monkeypatch.setenv(bnd.CACHE_ENV, str(tmp_path / "mine"))
    assert bnd.default_cache().directory == tmp_path / "mine"


def _timeless(tree):
    """A bounds file without its times (a cached sup keeps the time it first took)."""
    if isinstance(tree, dict):
        return {k: _timeless(v) for k, v in tree.items() if k != "seconds"}
    if isinstance(tree, list):
        return [_timeless(v) for v in tree]
    return tree


def test_an_interrupted_run_resumes_from_its_cache(tmp_path, monkeypatch):
    """A run stopped after 4 of its 9 sups (an exception, as from Ctrl-C or a timeout) left
    those 4 in its disk cache; the run again computes the other 5 and the pairs, says that it
    resumes, and writes the bounds file of an uninterrupted run (times aside)."""
    from ismpc_gen.bounds import stage

    palm = axis_palm()
    whole = compute_bounds(palm, mode="certified", workers=1,
                           cache=bnd.BoundsCache(tmp_path / "whole"))
    calls = []
    real = stage.run_sup

    def stopping(task):
        if len(calls) == 4:
            raise KeyboardInterrupt
        calls.append(task.kind)
        return real(task)

    monkeypatch.setattr(stage, "run_sup", stopping)
    with pytest.raises(KeyboardInterrupt):
        compute_bounds(palm, mode="certified", workers=1, cache=bnd.BoundsCache(tmp_path / "a"))
    assert len(list((tmp_path / "a").glob("*.json"))) == 4
    monkeypatch.setattr(stage, "run_sup", real)
    rec = Recorder()
    again = compute_bounds(palm, mode="certified", workers=1, progress=rec,
                           cache=bnd.BoundsCache(tmp_path / "a"))
    assert (again.reused, again.computed, again.tasks) == (4, whole.tasks - 4, whole.tasks)
    logs = [ev[1] for ev in rec.events if ev[0] == "log"]
    assert f"bounds: resuming from the cache {tmp_path / 'a'}: 4 of 9 sup tasks already " \
           "done, 5 to compute" in logs
    assert sum(m.count("(cached)") for m in logs) == 4   # slabs 0, 1: ratio, abs
    assert _timeless(bnd.bounds_file_dict(again)) == _timeless(bnd.bounds_file_dict(whole))


def test_a_worker_stores_its_result_when_it_finishes(tmp_path):
    """With a disk cache the tasks carry its directory: the worker writes each result itself
    (a pool's finished sups are kept even when an earlier one never returns)."""
    from ismpc_gen.bounds.cache import Stored, _StoringCall
    from ismpc_gen.bounds.tasks import Problem, SupTask, run_sup

    palm = axis_palm()
    s = palm.slabs[0]
    key, seed = bnd.sup_identity(bnd.palm_content(palm), s, "abs", 0.05, "certified")
    task = SupTask(Problem.of(palm), bnd.slab_region(palm, s), "abs", 0.05, seed)
    out = _StoringCall(run_sup)(Stored(task, str(tmp_path), key, "abs"))
    assert out[0] == "ok" and (tmp_path / f"{key}.json").is_file()
    got = bnd.BoundsCache(tmp_path).get(key, "abs")
    assert got[0] == out[1]
    import pickle

    pickle.dumps(_StoringCall(run_sup))


# ----------------------------------------------------------------------------- progress

def test_progress_names_the_running_sup_its_gap_and_rate(chua, monkeypatch):
    """A running branch and bound reports its slab, sup, bracket and boxes per second; the
    stage shows them as the task's description, and logs each bracket's time and rate."""
    import re

    from ismpc_gen.bounds import branch

    monkeypatch.setattr(branch, "REPORT_SECONDS", 0.0)
    rec = Recorder()
    compute_bounds(chord_palm(chua, slabs=3), mode="certified", workers=1, progress=rec,
                   cache=bnd.BoundsCache(max_entries=0))
    ups = [ev[1] for ev in rec.events if ev[0] == "update"]
    live = [u for u in ups if "boxes/s" in u]
    assert live, ups
    assert any(re.fullmatch(r"bounds: slab \d/3 sup \|\|e\|\|(/\|\|xbar\|\|)?: gap \d+\.\d\d% "
                            r"\[.*\], [\d,]+ boxes/s, \d+ s", u) for u in live), live
    logs = [ev[1] for ev in rec.events if ev[0] == "log"]
    assert any(re.search(r"ratio \[.*\] \(\d+\.\d s, [\d,]+ boxes, [\d,]+ boxes/s\)", m)
               for m in logs), logs


def test_the_benchmarks_time_first_runs(monkeypatch, tmp_path):
    """Inside the benchmarks the default cache keeps nothing on disk (a timed design must not
    read the sups an earlier run left in the user's cache); the setting is restored after."""
    from ismpc_gen.bench import first_run

    monkeypatch.setenv(bnd.CACHE_ENV, str(tmp_path))
    with first_run():
        assert bnd.default_cache().directory is None
    assert bnd.default_cache().directory == tmp_path
