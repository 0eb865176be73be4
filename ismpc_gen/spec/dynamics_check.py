"""The check of a spec's dynamics: f is C1 on the box (no non-smooth node, every singular
point kept off the box: a denominator, a log, sqrt or power base, a tan pole, an asin or acos
argument, proved by interval bisection or refuted by a witness) and f(0, 0) = 0."""

from __future__ import annotations

import sympy as sp

from .. import expr as _expr
from ..errors import SpecError
from ..walker import iv_eval


def _conditions(e: sp.Expr):
    """(what, expression that must stay away from 0 / stay positive, kind) for every singular
    point of ``e``: denominators, log/sqrt/fractional-power arguments, tan poles, asin/acos."""
    out = []
    for node in sp.preorder_traversal(e):
        if node.is_Pow:
            base, p = node.args
            if not base.free_symbols:
                continue
            if p.is_Number and p < 0 and p.is_Integer:
                out.append(("denominator", base, "nonzero"))
            elif p.is_Number and not p.is_Integer:
                out.append((f"base of the power {sp.sstr(node)}", base, "positive"))
            elif not p.is_Number:
                out.append((f"base of the power {sp.sstr(node)}", base, "positive"))
        elif node.func == sp.log and node.args[0].free_symbols:
            out.append(("argument of log", node.args[0], "positive"))
        elif node.func == sp.tan and node.args[0].free_symbols:
            out.append(("cos of the argument of tan", sp.cos(node.args[0]), "nonzero"))
        elif node.func in (sp.asin, sp.acos) and node.args[0].free_symbols:
            out.append((f"1 - ({node.args[0]})^2 in {node.func.__name__}",
                        1 - node.args[0] ** 2, "positive"))
    return out


def _prove(cond: sp.Expr, kind: str, symbols, lo, hi, max_boxes: int = 4000) -> tuple[bool, str]:
    """Prove ``cond`` nonzero (or positive) on the box by interval bisection."""
    import flint

    used = [k for k, s in enumerate(symbols) if s in cond.free_symbols]
    boxes = [(lo.copy(), hi.copy())]
    count = 0
    while boxes:
        a, b = boxes.pop()
        count += 1
        if count > max_boxes:
            return False, "could not be proved"
        env = {symbols[k]: flint.arb(0.5 * (float(a[k]) + float(b[k])),
                                     0.5 * (float(b[k]) - float(a[k])))
               for k in range(len(symbols))}
        try:
            enc = iv_eval(cond, env)
            ok = bool(enc > 0) if kind == "positive" else bool(enc > 0 or enc < 0)
        except (ValueError, ZeroDivisionError, TypeError):
            ok = False
        if ok:
            continue
        mid = 0.5 * (a + b)
        bad = _witness(cond, kind, symbols, used, a, b)
        if bad is not None:
            where = ", ".join(f"{symbols[k]}={bad[0][k]:.4g}" for k in used)
            return False, (f"vanishes at {where}" if kind == "nonzero"
                           else f"is {bad[1]:.3g} <= 0 at {where}")
        widths = [(b[k] - a[k], k) for k in used]
        if not widths or max(widths)[0] < 1e-9:
            return False, "could not be proved"
        _, k = max(widths)
        a2, b1 = a.copy(), b.copy()
        b1[k] = a2[k] = mid[k]
        boxes.append((a, b1))
        boxes.append((a2, b))
    return True, ""


def _witness(cond, kind, symbols, used, a, b):
    """A point of the box [a, b] where ``cond`` is zero (sign change, then bisection) or not
    positive; None when the corners and the centre show none."""
    fn = sp.lambdify(symbols, cond, modules="math")
    pts = [0.5 * (a + b)]
    for mask in range(2 ** min(len(used), 6)):
        p = 0.5 * (a + b)
        for j, k in enumerate(used[:6]):
            p[k] = b[k] if mask >> j & 1 else a[k]
        pts.append(p)
    vals = []
    for p in pts:
        try:
            vals.append(float(fn(*p)))
        except (ValueError, ZeroDivisionError, OverflowError):
            vals.append(float("nan"))
    for p, v in zip(pts, vals):
        if v == 0 or (kind == "positive" and v <= 0):
            return p, v
    if kind == "nonzero":
        pos = [p for p, v in zip(pts, vals) if v > 0]
        neg = [p for p, v in zip(pts, vals) if v < 0]
        if pos and neg:
            lo_p, hi_p = neg[0], pos[0]
            for _ in range(60):
                mid = 0.5 * (lo_p + hi_p)
                v = float(fn(*mid))
                if v == 0:
                    break
                lo_p, hi_p = (mid, hi_p) if v < 0 else (lo_p, mid)
            return 0.5 * (lo_p + hi_p), 0.0
    return None


def _check_dynamics(dynamics, symbols, lo, hi, states, hint=None) -> None:
    """f is C1 on the box (no non-smooth node, no singular point: proved by interval
    bisection) and f(0, 0) = 0; ``hint()`` (when given) names an equilibrium for the error
    of f(0, 0) != 0. With [equilibrium] (``hint`` None) f(0, 0) = 0 was proved exactly."""
    for s, e in zip(states, dynamics):
        field = f"dynamics.{s}"
        for atom in e.atoms(sp.Number):
            if abs(complex(atom)) > _expr.MAX_MAGNITUDE:
                raise SpecError(f"the coefficient {sp.sstr(atom)[:40]} is too large for double "
                                "precision", field=field)
        for node in sp.preorder_traversal(e):
            if isinstance(node, (sp.Abs, sp.sign, sp.Max, sp.Min, sp.Piecewise, sp.Heaviside)):
                raise SpecError(f"{node.func.__name__} is not smooth (f must be C1 on the box)",
                                field=field)
        for what, cond, kind in _conditions(e):
            ok, why = _prove(cond, kind, symbols, lo, hi)
            if not ok:
                raise SpecError(f"the {what} {sp.sstr(cond)} {why} on the box"
                                if why != "could not be proved" else
                                f"the {what} {sp.sstr(cond)} cannot be proved "
                                f"{'positive' if kind == 'positive' else 'nonzero'} on the box",
                                field=field,
                                hint="f must be C1 on X x U; consider a smaller region")
    if hint is None:
        return
    origin = {sym: 0 for sym in symbols}
    for s, e in zip(states, dynamics):
        try:
            v = complex(e.subs(origin).evalf())
        except (TypeError, ZeroDivisionError):
            raise SpecError("cannot be evaluated at the origin", field=f"dynamics.{s}") from None
        if abs(v) > 1e-12:
            raise SpecError(f"f(0,0) = {v.real:.6g}, not 0: the origin must be an equilibrium",
                            field=f"dynamics.{s}", hint=hint() or None)
