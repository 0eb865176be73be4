"""The interval proof of a design record (:mod:`ismpc_gen.prove`): one task per slab, the
``proof.eps`` rows (what was proved, or how close the eps are and what to do), the adaptive
budget's advice, and :func:`prove_design` / :func:`design_proof`."""

from __future__ import annotations

import math

import numpy as np

from ..checks import LmiCheck
from ..errors import SpecError
from .branch import DEFAULT_BUDGET, DEFAULT_MAX_BOXES, GROWTH, BoundResult, SlabTask, _run_task
from .excluded_rows import _rounding_covered, _zero_rows
from .palm import RecordPalm, palm_checks, palm_from_record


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
        d = rp.derived[i]           # the slab (or cell) re-derived from the partition
        lo, hi = float(d["lower"]), float(d["upper"])
        origin = bool(s["contains_origin"])
        # Theorem 2's origin block uses eps_f0 alone: there the claim is ||e_0|| <= a ||xbar||
        # (a cell: on theta's slab within the box cut to the cell's added intervals)
        out.append(SlabTask(rp.f, rp.jacobian, rp.symbols, np.hstack([s["A"], s["B"]]),
                            s["C"], d["box_lower"], d["box_upper"], rp.theta, (lo, hi), a,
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
    from ..progress import SILENT

    progress = progress or SILENT
    cap = check_max_boxes(max_boxes)
    budget = min(int(budget), cap)
    try:
        rp = palm_from_record(data)
        rows = palm_checks(rp)
        L = len(rp.stored)
        if len(rp.eps) != L or rp.breakpoints.size != rp.theta_slabs + 1:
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
