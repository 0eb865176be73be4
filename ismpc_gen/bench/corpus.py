"""The plant corpus, designed with default options: the measure is the user's own plant.

Every plant of ``ismpc_gen/examples/corpus/`` (written from its physics, never tuned to pass)
goes through bounds and the design search exactly as ``ismpc-gen design NAME`` runs it. One
record per plant:

``{name, designed, box_scale, form, eps_method, bounds_s, design_s, report_s, attempts, slabs,
certified_extent, eps_margin, implemented, reason}``

``report_s`` is the time of the report of the design the run found (``report.md``, its plots,
its simulations and its budgeted Monte Carlo, as ``ismpc-gen design`` writes them; a fallback
design's too), None without a design or when the report failed (``report_error`` says why).

``certified_extent`` is, per variable, the certified set's extent (the other variables free):
``sqrt(level (P^-1)_kk)``, a bound on ``|xbar_k|`` over the set, attained.

``implemented`` is, for a designed plant, the implemented-loop certificate at the spec's sample
time (:mod:`ismpc_gen.implemented`): ``{holds, sample_time, max_sample_time, level, rounding,
lyapunov}`` (``lyapunov``: "theorem2" or "sampled", the P its argument uses).

``designed`` is true only for a certified ISMPC in the paper's form (S = R2^T P) on certified
eps **on the spec's own box**; ``reason`` says why not otherwise. ``box_scale`` is the scale of
the box the design is on: 1 for the spec's box, s < 1 when the region fallback
(:func:`ismpc_gen.region.fallback`) designed on the box scaled by s after the spec's box had no
design (such a plant counts as not designed; its extent, margin and implemented loop are
those of the scaled design), None when there is no design.
``ismpc-gen bench --only corpus --json`` prints the list; the table rows go to bench.md.
"""

from __future__ import annotations

import time

from ..errors import InfeasibleError, InputError
from ..progress import SILENT, Progress


def design_plant(name: str, progress: Progress = SILENT) -> dict:
    """Bounds + design search for one built-in plant with its spec's (default) options."""
    from ..pipeline import bounds_for, synthesize_with_fallback
    from ..region import set_extent
    from ..spec import load_spec

    rec: dict = {"name": name, "designed": False, "box_scale": None, "form": None,
                 "eps_method": None, "bounds_s": None, "design_s": None, "report_s": None,
                 "report_error": "", "attempts": 0,
                 "slabs": None, "young_weight": None,
                 "certified_extent": None, "eps_margin": None, "implemented": None,
                 "reason": ""}
    spec = load_spec(name)
    t0 = time.perf_counter()
    try:
        bounds = bounds_for(spec, progress=progress)[0]
    except InputError as exc:
        rec["bounds_s"] = round(time.perf_counter() - t0, 2)
        rec["reason"] = f"bounds: {exc}"
        return rec
    rec["bounds_s"] = round(time.perf_counter() - t0, 2)
    rec["eps_method"] = bounds.mode
    t1 = time.perf_counter()
    try:
        syn = synthesize_with_fallback(bounds, progress=progress)
    except InfeasibleError as exc:
        rec["design_s"] = round(time.perf_counter() - t1, 2)
        rec["attempts"] = len(exc.attempts)
        rec["reason"] = f"{exc.message}. {exc.hint or ''}".strip()
        return rec
    rec["design_s"] = round(time.perf_counter() - t1, 2)
    rec["attempts"] = len(syn.attempt_rows) or len(syn.attempts)
    rec["slabs"] = len(syn.bounds.palm.slabs)
    rec["form"] = syn.theorem2.form
    rec["young_weight"] = syn.theorem2.young
    rec["eps_method"] = syn.bounds.mode
    rec["eps_margin"] = syn.eps_scale
    if syn.invariant_set is not None:
        names = syn.bounds.palm.spec.variables
        rec["certified_extent"] = {v: float(f"{a:.4g}") for v, a in
                                   zip(names, set_extent(syn.invariant_set))}
    scale = 1.0 if syn.region_scale is None else float(syn.region_scale)
    rec["box_scale"] = scale
    ok = syn.theorem2.form == "paper" and syn.bounds.mode == "certified"
    rec["designed"] = ok and scale == 1.0
    from ..pipeline import record

    d = record(syn)
    rec["implemented"] = _implemented(syn, d, rec)
    rec["report_s"], rec["report_error"] = _report_seconds(d)
    # counted only when certify agrees: the eps of the stored design are proved again
    rec["designed"] = rec["designed"] and rec.get("certify_verdict") == "certified for the plant"
    if ok and rec.get("verdict") != "certified for the plant":
        rec["reason"] = (f"designed, but design's own interval proof of the eps did not close: "
                         f"{rec.get('verdict')} (certify: {rec.get('certify_verdict')})")
    elif not ok:
        rec["reason"] = f"designed, but form {syn.theorem2.form!r}, eps {syn.bounds.mode}"
    elif scale < 1.0:
        first = syn.region_rows[0].result if syn.region_rows else ""
        rec["reason"] = (f"the spec's box: {first}; designed by the region fallback on the box "
                         f"scaled by {scale:g}")
    return rec


def _report_seconds(d) -> tuple[float | None, str]:
    """``(seconds, "")``: the wall time of the report ``ismpc-gen design`` writes for the record
    ``d`` (report.md, its simulations, budgeted Monte Carlo and plots; in a scratch directory,
    without the generated code's size table); ``(None, why)`` when writing it failed (the
    corpus run goes on)."""
    import tempfile

    from ..report import write_report

    t0 = time.perf_counter()
    try:
        with tempfile.TemporaryDirectory() as tmp:
            write_report(d, tmp)
    except Exception as exc:  # noqa: BLE001 - a failed report is a field, not a lost corpus run
        return None, f"{type(exc).__name__}: {exc}"
    return round(time.perf_counter() - t0, 2), ""


def _implemented(syn, d, rec: dict) -> dict | None:
    """The implemented-loop certificate of a synthesis, as its design record ``d`` holds it;
    and in ``rec`` the verdict ``design`` stores (``verdict``, after its interval proof) beside
    the one ``certify`` gives the same record (``certify_verdict``): they must agree."""
    from .. import certify, derived, verdict

    rec["verdict"] = (d.data["certificate"].get("verdict") or {}).get("value")
    rec["certify_verdict"] = verdict.decide(d.data, derived.check_record(d.data),
                                            certify.prove(d.data)).value
    imp = (d.data.get("certificate") or {}).get("implemented")
    if not imp:
        return None
    return {"holds": bool(imp.get("holds")), "sample_time": syn.bounds.palm.spec.design.sample_time,
            "max_sample_time": float(imp.get("max_sample_time") or 0.0),
            "level": float((imp.get("sampled") or {}).get("level") or 0.0),
            "rounding": imp.get("rounding"), "lyapunov": imp.get("lyapunov", "theorem2")}


def corpus_records(names=None, progress: Progress = SILENT) -> list[dict]:
    """One record per corpus plant (all of them by default), in name order; each a first run
    (no sups from the user's cache directory: :func:`ismpc_gen.bench.first_run`)."""
    from ..spec import CORPUS
    from . import first_run

    out = []
    with first_run():
        for name in sorted(names or CORPUS):
            progress.log(f"corpus: {name}")
            out.append(design_plant(name, progress))
    return out


def short_reason(reason: str) -> str:
    """The measured part of a failure: how close the closest miss came, and what binds."""
    import re

    if not reason:
        return ""
    if "region fallback on the box" in reason:
        k = re.search(r"tolerates ((?:less than )?[0-9.e+-]+%) of its eps", reason)
        s = re.search(r"scaled by ([0-9.e+-]+)$", reason)
        return (f"spec's box: closest miss tolerates {k.group(1) if k else '?'} of its eps; "
                f"fallback designed on the box x{s.group(1) if s else '?'}")
    m = re.search(r"on (\d+) slabs", reason)
    k = re.search(r"tolerates ((?:less than )?[0-9.e+-]+%) of its eps", reason)
    b = re.search(r"Binding: (slab \d+), where (.+?) dominates", reason)
    off = re.search(r"a smaller region along ([^:]+):", reason)
    if not k:
        return reason[:160]
    out = f"{m.group(1) if m else '?'} slabs: closest miss tolerates {k.group(1)} of its eps"
    if b:
        out += f"; {b.group(2)} dominates on {b.group(1)}"
    if off:
        out += f"; nonlinear in {off.group(1)}, which theta does not split"
    return out


def table(records: list[dict]) -> str:
    """A Markdown table of the records (for bench.md and the README)."""
    lines = ["| plant | designed | slabs | bounds s | design s | report s | attempts | "
             "eps margin k | certified set's extent | implemented loop at the spec's dt | reason |",
             "|---|---|---|---|---|---|---|---|---|---|---|"]
    for r in records:
        imp = r.get("implemented")
        prec = f", {imp['rounding']}" if imp and imp.get("rounding") else ""
        if imp and imp.get("lyapunov") == "sampled":
            prec += ", P_d"                 # the sampled-data Lyapunov matrix, not Theorem 2's
        loop = "-" if not imp else (
            f"{'yes' if imp['holds'] else 'no'}{prec} (dt {imp['sample_time']:g} s, max "
            f"{imp['max_sample_time']:.3g} s)")
        hw = ", ".join(f"|{k}| <= {v:.3g}" for k, v in (r.get("certified_extent") or {}).items())
        k = "-" if r["eps_margin"] is None else f"{r['eps_margin']:.3g}"
        reason = short_reason(r["reason"]).replace("||", "‖").replace("|", "/")
        scale = r.get("box_scale")
        des = "yes" if r["designed"] else (
            f"on the box x{scale:g}" if scale is not None and scale < 1.0 else
            "not certified" if r.get("verdict") == "not certified" else "no")
        mu = r.get("young_weight")
        if mu is not None and mu != 1.0 and des != "no":
            des += f" (mu = {mu:g})"        # Theorem 2 at a Young weight other than the printed 1
        lines.append(f"| {r['name']} | {des} | "
                     f"{r['slabs'] or '-'} | {r['bounds_s']} | {r['design_s'] or '-'} | "
                     f"{r.get('report_s') or '-'} | {r['attempts']} | {k} | {hw or '-'} | "
                     f"{loop} | {reason} |")
    n = sum(r["designed"] for r in records)
    fb = [r for r in records if not r["designed"] and (r.get("box_scale") or 1.0) < 1.0]
    lines.append("")
    weighted = [r["name"] for r in records if r["designed"] and r.get("young_weight")
                not in (None, 1.0)]
    at_dt = [r["name"] for r in records if r["designed"] and (r.get("implemented") or {}).get(
        "holds")]
    lines.append(f"{n} of {len(records)} designed as certified ISMPC (paper form, certified "
                 "eps) on the spec's box with default options"
                 + (f" ({len(weighted)} of them at a Young weight mu other than the printed 1: "
                    + ", ".join(weighted) + ")" if weighted else "")
                 + (f"; {len(fb)} more only on a scaled box, by the region fallback ("
                    + ", ".join(f"{r['name']} x{r['box_scale']:g}" for r in fb) + ")"
                    if fb else "") + ".")
    lines.append("")
    lines.append(f"{len(at_dt)} of {len(records)} also certified for the implemented loop at the "
                 "spec's own sample time, single-precision rounding covered"
                 + (f" ({', '.join(at_dt)})" if at_dt else "") + ".")
    lines.append("")
    lines.append(budget_line(records))
    return "\n".join(lines) + "\n"


#: Issue 26's budgets: bounds + design search of every plant (designed, fallback or failed),
#: and the report of every design, in seconds.
DESIGN_BUDGET, REPORT_BUDGET = 120.0, 30.0


def budget_line(records: list[dict]) -> str:
    """How many plants kept to :data:`DESIGN_BUDGET` and :data:`REPORT_BUDGET` (the reports of
    every design found, fallback designs included), naming the others with their figures."""
    def total(r):
        return (r["bounds_s"] or 0) + (r["design_s"] or 0)

    over = [r for r in records if total(r) > DESIGN_BUDGET]
    reps = [r for r in records if r.get("report_s") is not None]
    slow = [r for r in reps if r["report_s"] > REPORT_BUDGET]
    text = (f"Bounds + design within {DESIGN_BUDGET:g} s: {len(records) - len(over)} of "
            f"{len(records)}" + (" (over: " + ", ".join(
                f"{r['name']} {total(r):.1f} s" for r in over) + ")" if over else ""))
    text += (f"; report within {REPORT_BUDGET:g} s: {len(reps) - len(slow)} of {len(reps)} "
             "designs" + (" (over: " + ", ".join(f"{r['name']} {r['report_s']:.1f} s"
                                                 for r in slow) + ")" if slow else "") + ".")
    return text


def run(quick: bool = False) -> list[dict]:
    """bench.md rows: one per plant, plus the count."""
    from ..spec import CORPUS

    names = sorted(CORPUS)[:4] if quick else None
    recs = corpus_records(names)
    rows = []
    for r in recs:
        total = (r["bounds_s"] or 0) + (r["design_s"] or 0)
        note = ("designed, " + f"{r['slabs']} slabs, k = {r['eps_margin']:.3g}"
                if r["designed"] else short_reason(r["reason"]).replace("|", "/"))
        if r.get("report_s") is not None:
            note += f"; report {r['report_s']:g} s"
        rows.append({"benchmark": f"corpus {r['name']}", "value": round(total, 1), "unit": "s",
                     "note": note})
    n = sum(r["designed"] for r in recs)
    rows.append({"benchmark": "corpus designed (default options)", "value": n,
                 "unit": f"of {len(recs)}", "note": "certified ISMPC, paper form"})
    return rows
