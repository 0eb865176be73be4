"""Physical coordinates for the spec: units on values, the ``[equilibrium]`` shift, its proof,
and the equilibrium a spec without one should name.

A spec may write its model in physical variables and name the operating point in an
``[equilibrium]`` table (one value or expression per state and input). The tool works in
deviations from it: every dynamics text is rewritten with ``x -> (x + x_eq)``
(:func:`deviation_text`), so the model every later stage reads, stores (``system.dynamics``)
and proves (``ismpc_gen.prove``) is the physical one shifted exactly, and its origin is the
operating point. :func:`check_zero` proves ``f(x_eq, u_eq) = 0`` by interval arithmetic (a
python-flint ``arb`` enclosure of f at the point, evaluated on the exact rationals of the spec's
decimals) and then exactly (SymPy, the same test ``certify``'s proof makes on the origin slab).

:func:`suggest` is what a spec *without* ``[equilibrium]`` is told when f(0,0) != 0 or the box
misses 0: an equilibrium inside the box (least squares over the box, from its centre), made
exact where it can be (m variables fixed at round values, the others solved one linear
equation at a time), as the one-line TOML table to add.

This module imports no stage; :mod:`ismpc_gen.spec` is its only user.
"""

from __future__ import annotations

import ast
import itertools
import math
import re
from collections.abc import Mapping, Sequence

import numpy as np
import sympy as sp

from .errors import SpecError

#: A variable declared in rad may also be written in deg (converted exactly: value * pi / 180).
DEGREE = "deg"
RADIAN = "rad"
#: arb precision (bits) of the equilibrium's enclosure.
PRECISION = 256


# ----------------------------------------------------------------------------- units

def _parses(text: str) -> bool:
    try:
        ast.parse(text.strip(), mode="eval")
    except SyntaxError:
        return False
    return bool(text.strip())


#: A unit as ``[units]`` accepts it (the spec's own rule).
_UNIT = re.compile(r"[A-Za-z0-9 ./^()%+-]{1,16}")


#: The exponent of a decimal literal (``1.4e-3``): no unit starts there.
_EXPONENT = re.compile(r"[eE][-+]?\d")


def _unit_splits(text: str):
    """``(head, unit)`` candidates of ``"<expression> <unit>"``: at each space, and where a
    letter follows a digit, ``)`` or ``.`` (``"82deg"``) but is not a literal's exponent
    (``"1.4e-3 m^3/s"`` is 1.4e-3 in m^3/s); leftmost (longest unit) first."""
    for k in range(1, len(text)):
        a, b = text[k - 1], text[k]
        if (a.isdigit() or a == ".") and _EXPONENT.match(text, k):
            continue
        if (a.isspace() and not b.isspace()) or (b.isalpha() and (a.isdigit() or a in ").")):
            head, tail = text[:k].strip(), text[k:].strip()
            if head and tail and _parses(head) and _UNIT.fullmatch(tail):
                yield head, tail


def split_unit(value, var: str, declared: str, field: str):
    """``(value, factor)``: ``value`` without a trailing unit and the factor that converts it
    to the variable's declared unit (1, or ``pi/180`` for deg of a variable in rad).

    A value that parses as an expression has no unit (``"2*m"`` is a product even where m is
    a unit); otherwise a trailing unit must be the variable's ``[units]`` entry (or deg/rad
    for a variable in rad), else a :class:`SpecError` says which units it accepts.
    """
    if not isinstance(value, str) or _parses(value):
        return value, sp.Integer(1)
    text = value.strip()
    for head, unit in _unit_splits(text):
        if declared and unit == declared:
            return head, sp.Integer(1)
        if declared == RADIAN and unit == DEGREE:
            return head, sp.pi / 180
        if declared:
            accepted = ("rad or deg (deg is converted exactly)" if declared == RADIAN else
                        f"{declared} (the declared unit: no other unit is converted)")
            raise SpecError(f"{unit!r} is not the unit of {var}: [units] declares "
                            f"{var} = {declared!r}", field=field,
                            hint=f"Write the value in {accepted}, or without a unit")
        raise SpecError(f"{var} has no unit in [units], so {value!r} cannot carry one",
                        field=field,
                        hint=f'Declare it, e.g. [units] {var} = "{unit}", or drop the unit')
    return value, sp.Integer(1)


# ----------------------------------------------------------------------------- the shift

def rational_text(text: str) -> str:
    """``text`` with every decimal literal an exact fraction (as ``certify``'s proof reads
    ``system.dynamics``)."""
    from .expr import rational_text as exact_text

    return exact_text(text)


def _text_of(value) -> str:
    return value if isinstance(value, str) else repr(value)


class _Shift(ast.NodeTransformer):
    """Replace each variable name by ``(name + (offset))`` (or by the offset alone)."""

    def __init__(self, offsets: Mapping[str, str], keep: bool):
        self.offsets = offsets
        self.keep = keep

    def visit_Name(self, node: ast.Name):
        off = self.offsets.get(node.id)
        if off is None:
            return node
        tree = ast.parse(off, mode="eval").body
        if not self.keep:
            return tree
        return ast.BinOp(left=ast.Name(id=node.id, ctx=ast.Load()), op=ast.Add(), right=tree)


def substitute(text, offsets: Mapping[str, str], *, keep: bool = True) -> str:
    """``text`` with every name in ``offsets`` replaced by ``(name + offset)`` (``keep``) or
    by ``(offset)``; untouched (as written) when it uses none of them."""
    src = _text_of(text)
    tree = ast.parse(src.strip(), mode="eval")
    if not any(isinstance(n, ast.Name) and n.id in offsets for n in ast.walk(tree)):
        return src
    return ast.unparse(_Shift(offsets, keep).visit(tree))


def deviation_text(text, offsets: Mapping[str, str]) -> str:
    """A dynamics text in deviation variables: ``x -> (x + x_eq)`` for every variable whose
    equilibrium is not 0 (``offsets``: name -> the equilibrium's text over parameters)."""
    return substitute(text, offsets, keep=True)


# ----------------------------------------------------------------------------- the proof

def _enclosure(value: sp.Expr):
    """An arb ball holding the exact constant ``value`` (at :data:`PRECISION` bits)."""
    import flint

    from .walker import iv_eval as _iv_eval

    old = flint.ctx.prec
    flint.ctx.prec = PRECISION
    try:
        return _iv_eval(value, {})
    finally:
        flint.ctx.prec = old


def check_zero(values: Sequence[sp.Expr], states: Sequence[str]) -> float:
    """Prove ``f_k(x_eq, u_eq) = 0`` for every state k: an arb enclosure of each exact value
    must hold 0 (else f is proved nonzero there) and SymPy must simplify it to 0 (the
    origin-slab test of ``certify``'s proof). Returns the largest enclosure radius (the
    tolerance the interval evaluation proves); raises :class:`SpecError` naming the state."""
    tol = 0.0
    for s, v in zip(states, values):
        field = f"dynamics.{s}"
        if v == 0:
            continue
        try:
            enc = _enclosure(v)
        except (ValueError, ZeroDivisionError, TypeError):
            raise SpecError("cannot be evaluated at the equilibrium", field=field,
                            hint="Check [equilibrium]: f must be defined there") from None
        if not enc.contains(0):
            mid = float(enc.mid())
            raise SpecError(f"f(x_eq, u_eq) = {mid:.6g} (proved nonzero by interval "
                            "arithmetic): [equilibrium] is not an equilibrium", field=field,
                            hint="Solve f = 0 for one entry and write it as that expression "
                                 "(it may use the parameters and the other entries), e.g. the "
                                 "input that holds the state")
        if sp.simplify(v) != 0:
            raise SpecError(f"f(x_eq, u_eq) lies within {float(enc.rad()):.2g} of 0 but is not "
                            "exactly 0: the interval proof of the origin slab needs it exactly",
                            field=field,
                            hint="Write one entry of [equilibrium] as the expression that "
                                 "solves f = 0 (it may use the parameters and the other "
                                 "entries) instead of a rounded number")
        tol = max(tol, float(enc.rad()))
    return tol


# ----------------------------------------------------------------------------- suggestion

def _numeric(f_num, z) -> np.ndarray:
    with np.errstate(all="ignore"):
        try:
            v = np.asarray(f_num(*z), dtype=float).ravel()
        except (ValueError, ZeroDivisionError, OverflowError, TypeError):
            return np.full(1, np.inf)
    return np.where(np.isfinite(v), v, 1e30)


def _roots(f_num, lo: np.ndarray, hi: np.ndarray, n: int):
    """Points of the box where f vanishes in floating point (least squares from the centre
    and from points halfway to each face), closest to the centre (box-scaled) first."""
    from scipy.optimize import least_squares

    mid, half = 0.5 * (lo + hi), 0.5 * (hi - lo)
    fs = np.maximum(np.abs(_numeric(f_num, mid)), 1e-300)
    probe = [_numeric(f_num, mid + 0.5 * half * e) for e in np.eye(len(lo))]
    fs = np.maximum(fs, max((float(np.max(np.abs(p))) for p in probe
                             if np.all(np.abs(p) < 1e29)), default=1.0))
    starts = [mid] + [mid + 0.5 * sgn * half * e for e in np.eye(len(lo)) for sgn in (-1, 1)]
    found, best = [], None
    for z0 in starts[:25]:
        try:
            r = least_squares(lambda z: _numeric(f_num, z) / fs, z0, bounds=(lo, hi),
                              x_scale=half, xtol=1e-15, ftol=1e-15, gtol=1e-15,
                              max_nfev=2000)
        except (ValueError, np.linalg.LinAlgError):
            continue
        res = float(np.max(np.abs(_numeric(f_num, r.x))))
        if best is None or res < best[1]:
            best = (r.x, res)
        if res <= 1e-9 * float(np.max(fs)):
            found.append(r.x)
    found.sort(key=lambda z: float(np.linalg.norm((z - mid) / half)))
    return found, best


def _nice(v: float, half: float, digits: int) -> sp.Rational:
    q = 10.0 ** (math.floor(math.log10(half)) - digits + 1)
    text = f"{round(v / q) * q:.{max(0, -math.floor(math.log10(q)))}f}"
    return sp.Rational(text)


def _solve_linear(rows, unknowns, known: dict):
    """Solve ``rows = 0`` for ``unknowns``, one row with one unknown, linear in it, at a time.
    ``known``: numeric values of the parameters and the other variables. Returns
    ``{symbol: expression}`` (over the parameters and the other variables' symbols) or None."""
    todo, solved, used, known = list(unknowns), {}, set(), dict(known)
    while todo:
        for r, row in enumerate(rows):
            left = [v for v in todo if v in row.free_symbols]
            if r in used or len(left) != 1:
                continue
            v = left[0]
            coeff = sp.diff(row, v)
            if v in coeff.free_symbols:
                continue
            try:
                c = float(coeff.xreplace(known).evalf(30))
                sol = sp.simplify(-row.xreplace({v: 0}) / coeff)
                val = float(sol.xreplace(known).evalf(30))
            except (TypeError, ValueError, ZeroDivisionError):
                continue
            if not (math.isfinite(c) and c != 0.0 and math.isfinite(val)):
                continue
            solved[v], known[v] = sol, sp.Float(val, 30)
            used.add(r)
            todo.remove(v)
            break
        else:
            return None
    return solved, known


def _exact(f_sym, syms, point, lo, hi, par_num):
    """An exact equilibrium near ``point``: m variables fixed at round values, the other n
    solved (:func:`_solve_linear`); ``({symbol: value or expression}, point)`` or None."""
    N, n = len(syms), len(f_sym)
    m = N - n
    half = 0.5 * (hi - lo)
    first = tuple(range(n, N))                  # the inputs fixed, the states solved
    choices = [first] + [c for c in itertools.combinations(range(N), m) if c != first]
    margin = 1e-3 * (hi - lo)
    for fixed in choices[:12]:
        for digits in (1, 2, 3, 4, 6):
            vals = {syms[k]: _nice(float(point[k]), float(half[k]), digits) for k in fixed}
            got = _solve_linear(f_sym, [syms[k] for k in range(N) if k not in fixed],
                                {**par_num, **vals})
            if got is None:
                continue
            solved, known = got
            z = np.array([float(known[s]) for s in syms])
            if not (np.all(z > lo + margin) and np.all(z < hi - margin)):
                continue
            full = {**vals, **solved}
            closed = {}
            for s in syms:
                e = full[s]
                for _ in range(N):
                    e = e.xreplace(full)
                closed[s] = e
            if any(sp.simplify(row.xreplace(closed)) != 0 for row in f_sym):
                continue
            return full, z
    return None


def _toml_value(v: sp.Expr) -> str:
    if v.is_Rational:
        return str(float(v)) if v.q != 1 else str(int(v))
    return f'"{sp.sstr(v)}"'


def suggest(texts: Sequence, parameters: Sequence[tuple[str, object]], states, inputs, lo, hi,
            units: Mapping[str, str] | None = None) -> str:
    """The hint for a spec without ``[equilibrium]`` whose origin is not an equilibrium of
    the box: an equilibrium inside ``[lo, hi]`` and the one-line TOML table that names it."""
    from . import expr as _expr

    names = list(states) + list(inputs)
    syms = [sp.Symbol(v, real=True) for v in names]
    psym = {k: sp.Symbol(k, real=True) for k, _ in parameters}
    table = {**psym, **dict(zip(names, syms))}
    pvals: dict = {}
    par_num = {}
    try:
        for k, text in parameters:
            pvals[k] = _expr.parse(text, pvals, field=f"parameters.{k}")
            par_num[psym[k]] = pvals[k]
        f_sym = [_expr.parse(t, table, field="dynamics") for t in texts]
    except SpecError:
        return ""
    f_num = sp.lambdify(syms, [e.xreplace(par_num) for e in f_sym], modules="math")
    lo, hi = np.asarray(lo, float), np.asarray(hi, float)
    found, best = _roots(f_num, lo, hi, len(states))
    units = dict(units or {})

    def show(k, v):
        u = units.get(names[k])
        return f"{names[k]} = {v:.6g}" + (f" {u}" if u else "")

    if not found:
        if best is None:
            return "No equilibrium could be searched for in the box (f is not finite there)"
        z, res = best
        return ("No equilibrium lies in the box: least squares over X x U ends at "
                + ", ".join(show(k, v) for k, v in enumerate(z)) + f" with max |f| = {res:.3g}. "
                "Consider a box that holds the operating point")
    point = found[0]
    got = _exact([sp.sympify(e) for e in f_sym], syms, point, lo, hi, par_num)
    where = ", ".join(show(k, v) for k, v in enumerate(point if got is None else got[1]))
    lead = (f"An equilibrium inside the box (root solve): {where}. Name it: add the line "
            "`equilibrium = { ")
    tail = (" }` (the same as an [equilibrium] table) and keep the dynamics, region and "
            "partition in the physical variables; the tool then works in deviations from it")
    if got is not None:
        exact, _z = got
        body = ", ".join(f"{v} = {_toml_value(exact[s])}" for v, s in zip(names, syms))
        return lead + body + tail
    body = ", ".join(f"{v} = {float(point[k]):.12g}" for k, v in enumerate(names))
    return (lead + body + tail + "; these rounded values make f vanish only to about "
            f"{float(np.max(np.abs(_numeric(f_num, point)))):.1g}, and the interval proof "
            "needs f = 0 exactly: write one entry as the expression that solves f = 0")

