"""What synthesis says when it fails: the hint of an infeasible attempt (:func:`hint`), the
closest miss (:func:`closest`, compared by eps margin), why refining is futile and when to
escalate to splitting every slab (:func:`refinement_futile`, :func:`escalation`), the
variables theta does not split (:func:`off_theta`), and the search's verdict with the next
steps ranked (:func:`infeasible`)."""

from __future__ import annotations

import numpy as np

from .. import options as _opt
from ..bounds import Bounds
from ..errors import InfeasibleError, tolerated
from . import lemma1, theorem2
from .records import Attempt, ClosestMiss, Options
from .scaling import context
from .sdp import Solver
from .theorem2 import young_weight


def hint(table, o: Options, mode: str = _opt.CERTIFIED) -> str:
    worst = max(table, key=lambda r: r[2]) if table else ("?", None, 0.0)
    where = f"{worst[0]} on slab {worst[1]}" if worst[1] is not None else worst[0]
    if mode == _opt.EXPLICIT:   # more slabs cannot shrink eps the spec fixes
        tips = ["Consider smaller explicit eps", "a smaller region"]
    else:
        tips = ["Consider --refine (more slabs)", "a smaller region"]
    if worst[0].startswith("theorem2"):
        if o.form == _opt.PAPER_FORM:
            tips.append("design.sliding_form = 'exact' (extension)")
        if not o.per_slab_eps:
            tips.append("design.per_slab_eps = true (extension)")
        if o.rows_mode == _opt.ROWS_ALL:
            tips.append("design.uncertain_rows = 'auto' (extension)")
    return f"Worst: {where} (max eigenvalue {worst[2]:.3g}). " + ", ".join(tips)


def closest(bounds: Bounds, best: ClosestMiss, solver: Solver) -> ClosestMiss:
    """The closest miss: of the mu = 1 one (``best``) and the Young-weighted one
    (``best.weighted``), the one with the larger eps margin k (each computed once and kept;
    a tie keeps mu = 1). Phase 1's eigenvalue ranks rows at one weight but not across weights
    (it shrinks towards 0 as mu grows), so the two are compared by k: ranked by eigenvalue,
    cstr's and maglev's closest misses read 0 % of their eps."""
    out = []
    for b in (best, best.weighted):
        if b is None or b.Kz is None:
            continue
        if b.k is None:
            ctx = context(bounds.palm, b.o.rows_mode)
            b.k, b.k_hi = theorem2.eps_bracket(ctx, bounds.palm, b.Kz, b.Dz, b.eps, b.o,
                                               solver, 0.0, 1.0)
        out.append(b)
    return max(out, key=lambda b: b.k)


#: The result of an attempt row whose Theorem 2 was feasible but whose final solve did not
#: pass the re-check (``search._try_variant``).
RECHECK_FAILED = "final Theorem 2 solve failed its re-check"
#: The result of the row with which the search declines to refine further (``search.search``).
REFINEMENT_STOPPED = "refinement stopped"


def _rechecks(rows: list[Attempt]) -> int:
    """How many rows ended in the final solve's numerical re-check, not in the eps."""
    return sum(str(r.result).startswith(RECHECK_FAILED) for r in rows)


def _refinement_declined(rows: list[Attempt]) -> bool:
    """The search already judged more slabs futile (a "refinement stopped" row)."""
    return any(str(r.result).startswith(REFINEMENT_STOPPED) for r in rows)


def refinement_futile(bounds: Bounds, k: float, prev_k: float | None,
                      k_hi: float | None = None) -> str:
    """Why more slabs cannot help, measured from the closest miss's eps margin ``k`` ("" when
    refining is worth a try)."""
    if bounds.mode == _opt.EXPLICIT:
        return "the eps are explicit: more slabs cannot shrink them"
    if prev_k is not None and k <= prev_k:
        return (f"the last refinement did not raise the eps margin ({prev_k:.3g} -> "
                f"{k:.3g})")
    off = off_theta(bounds.palm)
    if off and k < 0.2:
        return (f"Theorem 2 {tolerated(k, k_hi)} and f is nonlinear in "
                f"{', '.join(off)}, which theta does not split")
    return ""


def escalation(why: str, off: list[str], escalated: bool) -> tuple[bool, str]:
    """After a targeted refinement that did not raise the eps margin (``why``): split every
    slab once (True), unless that was done already or f is nonlinear in variables ``off``
    that theta does not split -- splitting every slab cannot shrink that error (measured:
    quadtank 0.32 -> 0.109 at twice the slabs, most of its search time in their bounds)."""
    if not why.startswith("the last refinement"):
        return False, why
    if off:
        return False, (f"{why}, and f is nonlinear in {', '.join(off)}, which theta does not "
                       "split: splitting every slab cannot shrink that error")
    return not escalated, why


def _dominant(bounds: Bounds, j: int | None, eps) -> str:
    """Which error term dominates on slab j: "eps_f ||xbar||" or "eps_g"."""
    palm = bounds.palm
    if j is None or eps is None:
        return "unknown"
    s = palm.slabs[j]
    if s.contains_origin:
        return "eps_f0 ||xbar|| (origin slab)"
    lower = np.asarray(palm.lower, float)
    upper = np.asarray(palm.upper, float)
    rmax = float(np.linalg.norm(np.maximum(-lower, upper)))
    a, b = eps[j]
    return "eps_f ||xbar||" if a * rmax >= b else "eps_g"


def off_theta(palm) -> list[str]:
    """Variables f depends on nonlinearly that the partition direction theta does not see:
    refining the slabs cannot shrink the error they cause. A cell's added direction counts as
    unseen too: refinement splits theta's slabs only, never the added intervals, so more
    slabs cannot shrink that error either."""
    names = list(palm.spec.variables)
    syms = list(palm.spec.symbols)
    free = set()
    for v in palm.jacobian:
        free |= getattr(v, "free_symbols", set())
    theta = np.asarray(palm.theta, float)
    return [names[k] for k, sym in enumerate(syms) if sym in free and theta[k] == 0]


def infeasible(bounds: Bounds, o: Options, best: ClosestMiss, rows: list[Attempt],
                solver: Solver, limit: int) -> InfeasibleError:
    """The search's verdict: what was measured, and the next steps ranked by it."""
    palm = bounds.palm
    L = len(palm.slabs)
    table = best.table or [("theorem2.slab", None, float("inf"))]
    attempts = [r.line() for r in rows]
    if best.lemma1_failed:
        return InfeasibleError(
            f"Lemma 1 (eq. lemmaf) has no certified solution on {L} slabs for any of "
            f"{len(lemma1.variants(o, lemma1.plant_rate(context(palm, o.rows_mode))))} "
            "variants", table=table,
            hint="The PALM has no common quadratic Lyapunov function with these slabs and "
                 "offsets. Consider: a smaller region; checking that every slab's (A_i, B_i) "
                 "is stabilisable; fixed `offsets`", attempts=attempts,
            attempt_rows=rows)
    best = closest(bounds, best, solver)
    k = best.k
    table = best.table or table
    worst = max((r for r in table if r[1] is not None), key=lambda r: r[2], default=None)
    j = worst[1] if worst else None
    dom = _dominant(bounds, j, best.eps)
    off = off_theta(palm)
    tips: list[tuple[float, str]] = []
    rechecks = _rechecks(rows)
    if rechecks and k >= 1.0:
        rows_found = "1 row found" if rechecks == 1 else f"{rechecks} rows found"
        tips.append((2.0, f"the eps are not what stops it: {rows_found} Theorem 2 "
                          "feasible but the final solve failed the re-check (numerical "
                          "accuracy); a smaller design.margin, or another partition (its "
                          "conditioning), may pass"))
    if bounds.mode == _opt.EXPLICIT:   # more slabs cannot shrink eps the spec fixes
        tips.append((1.0, f"Consider smaller explicit eps: Theorem 2 {tolerated(k, best.k_hi)}"
                          .replace(" of its eps", " of them")))
    elif 0.3 <= k < 1.0 and not _refinement_declined(rows):
        tips.append((k, f"more slabs where Theorem 2 binds (slab {j}): "
                        f"`--refine {limit + 2}`; it is within a factor {1 / max(k, 1e-9):.2g} "
                        "of its eps"))
    if off and k < 1.0:
        tips.append((0.9 if k < 0.3 else 0.2,
                     f"a smaller region along {', '.join(off)}: f is nonlinear in "
                     f"{'it' if len(off) == 1 else 'them'} but theta does not split "
                     f"{'it' if len(off) == 1 else 'them'}, so more slabs cannot shrink that "
                     f"error; or a theta that includes {'it' if len(off) == 1 else 'them'}"))
    if k < 1.0:     # at the full eps a smaller box (smaller eps) is not what is missing
        tips.append((0.5 if k < 0.3 else 0.1, "a smaller region (the eps shrink with the box)"))
    if o.form == _opt.PAPER_FORM and "young_weight" in o.given:
        tips.append((0.6, f"unset design.young_weight (fixed at {young_weight(o):g}): the search "
                          "then scans the weight of Theorem 2's cross-term bounds"))
    if o.form == _opt.PAPER_FORM and "sliding_form" not in o.given:
        tips.append((0.01, "design.sliding_form = 'exact' (extension: S_x = 0, no switching "
                           "action -- a robust PWA dynamic feedback, not ISMPC)"))
    tips.sort(key=lambda t: -t[0])
    weight = "" if best.o is None else f", Young weight mu = {young_weight(best.o):g}"
    msg = (f"Theorem 2 (eq. lmi2, form {o.form}) has no certified solution on {L} slabs "
           f"after {len(rows)} attempts: no certified ISMPC. The closest miss "
           f"{tolerated(k, best.k_hi)} ({bounds.mode}; largest eigenvalue {best.max_eig:.3g}, "
           f"Lemma 1: {lemma1.label(best.o)}{weight})")
    if rechecks:
        msg += (f"; {rechecks} of the {len(rows)} rows ended in the final solve's numerical "
                "re-check, not in the eps")
    hint = (f"Binding: slab {j}, where {dom} dominates the error bound. Next steps, most "
            "promising first: " + "; ".join(f"({n + 1}) {t}" for n, (_, t) in enumerate(tips)))
    return InfeasibleError(msg, table=table, hint=hint, attempts=attempts, eps_margin=k,
                           eps_margin_hi=best.k_hi,
                           attempt_rows=rows)
