"""The design commands: ``design`` (and the summary it prints), ``bounds`` and ``certify``."""

from __future__ import annotations

import sys
from pathlib import Path

from .. import options as opt_table
from ..errors import InfeasibleError, InputError, IsmpcError
from ..executor import engine
from ..progress import Progress
from .console import (
    ATTEMPT_COLUMNS,
    _attempt_rows,
    _boxes,
    _console,
    _err,
    _live_warning,
    _lmi_rows,
    _print_table,
    _why,
    emit_json,
    emits_json,
)
from .failure import _failure_dir, _failure_files
from .inputs import _check_output, _palm
from .stages import _design_from_spec, _render_files, _report_files


@emits_json
def cmd_bounds(args, progress: Progress) -> int:
    """The brackets and eps; ``--json`` writes the bounds file ``design --bounds`` reads."""
    from dataclasses import replace

    palm = _palm(args.spec)
    from ..bounds import bounds_file_dict, compute_bounds, scale_warnings

    if args.mode is not None and args.mode != palm.spec.design.bounds:
        from ..model import build_palm

        spec = palm.spec   # the file records the mode it was computed in
        palm = build_palm(replace(spec, design=replace(spec.design, bounds=args.mode)))
    with engine(args.workers, args.scheduler):
        b = compute_bounds(palm, mode=args.mode, tolerance=args.tolerance, progress=progress,
                           workers=args.workers)
    for w in scale_warnings(b):
        _err(f"warning: eps too large: {w}")
    if args.json:
        emit_json(bounds_file_dict(b), indent=1)
        return 0
    con = _console()
    rows = []
    for sb in b.slabs:
        s = palm.slabs[sb.index]
        for what, br in (("||e||/||xbar||", sb.error_ratio), ("||e||", sb.error_abs)):
            if br is None:
                continue
            rows.append([str(sb.index), f"[{s.lower:.4g}, {s.upper:.4g}]", what,
                         f"{br.lower:.6g}", f"{br.upper:.6g}", f"{100 * br.gap:.2f}%",
                         "yes" if getattr(br, "converged", True) else "budget",
                         f"{br.seconds:.2f}"])
    _print_table(con, f"{palm.spec.name}: approximation error per slab (eq. erro1); lower = "
                 "attained by IPOPT, upper = interval branch and bound",
                 ["slab", "theta^T xbar", "sup of", "lower", "upper", "gap", "converged", "s"],
                 rows)
    used_tol = getattr(b, "tolerance", args.tolerance)
    if used_tol > args.tolerance:
        con.print(f"note: mode {b.mode!r} brackets to {100 * used_tol:.0f}% only; "
                  f"`--mode certified` brackets to {100 * args.tolerance:g}%")
    erows = [[k, f"{e.value:.6g}", "-" if e.lower is None else f"{e.lower:.6g}",
              "-" if e.upper is None else f"{e.upper:.6g}", e.method]
             for k, e in (("eps_f0", b.eps_f0), ("eps_f", b.eps_f), ("eps_g", b.eps_g))]
    _print_table(con, "eps used by the design", ["eps", "value", "lower", "upper", "method"],
                 erows)
    return 0


@emits_json
def cmd_design(args, progress: Progress) -> int:
    from ..output import write_tree

    _check_output(args.output)
    if args.bounds is not None and not Path(args.bounds).is_file():
        raise InputError(f"no such file: {args.bounds}", field="--bounds",
                         hint="Write it with `ismpc-gen bounds SPEC --json > FILE`")
    try:
        with engine(args.workers, args.scheduler):
            design, syn, notes = _design_from_spec(args.spec, progress, args.refine,
                                                   args.budget, workers=args.workers,
                                                   region_search=args.region_search,
                                                   bounds_file=args.bounds)
    except InfeasibleError as exc:
        _err(f"infeasible: {exc}")
        if exc.table:
            _print_table(_console(stderr=True), "per-LMI check (max eigenvalue must be <= -margin)",
                         ["label", "slab", "max eig", "", "note"], _lmi_rows(exc.table))
        for line in exc.attempts:
            print(f"  attempt: {line}", file=sys.stderr)
        outdir = _failure_dir(args)
        written = write_tree(outdir, _failure_files(args.spec, exc))
        _err(f"no certified design; the attempt table, the closest miss and the next steps: "
             f"{outdir}/{written[0]}, {outdir}/{written[1]}"
             + (" (design.json and the code there are from an earlier run)"
                if (outdir / "design.json").exists() else ""))
        return 3
    files = _render_files(design, args.precision)
    outdir = Path(args.output) if args.output else Path("generated") / design.name
    if not args.no_report:
        # the SDP count is a figure of the search's route, not of the design (a change that
        # skipped two SDPs gave the same design, and a solver may route otherwise on
        # another machine): timings.md, never design.json
        files.update(_report_files(design, progress, code=files, mc_samples=args.mc_samples,
                                   timings={f"design ({syn.sdp_count} SDPs)": syn.seconds}))
    written = write_tree(outdir, files)
    if args.json:
        emit_json({"output": str(outdir), "files": written, "sdp_count": syn.sdp_count,
                   "design_sha256": design.sha256, "notes": notes})
    elif not args.quiet:
        _print_design(_console(), design, syn, outdir, written, notes)
    return 0


def _print_design(con, design, syn, outdir: Path, written, notes) -> None:
    """The human summary of ``design``: the search, the verdict, the certified set."""
    from .. import verdict as verdict_mod

    if syn.attempt_rows:
        _print_table(con, "design search (every attempt)",
                     (["box"] if _boxes(syn.attempt_rows) else []) + ATTEMPT_COLUMNS,
                     _attempt_rows(syn.attempt_rows))
    if syn.region_rows:
        _print_table(con, "region search (uniform scaling of the box; every probe)",
                     ["scale", "result", "slabs", "certified set's extent", "s"],
                     [[f"{r.scale:.4g}", r.result, str(r.slabs or "-"),
                       "-" if r.extent is None else
                       ", ".join(f"{v:.3g}" for v in r.extent), f"{r.seconds:.1f}"]
                      for r in syn.region_rows])
        if syn.bounds.palm.spec.design.region == opt_table.REGION_FALLBACK:
            con.print(f"[bold]warning: the spec's box: {syn.region_rows[0].result}; the "
                      "design below covers only the box "
                      f"scaled by {syn.region_scale:.4g}[/] (region fallback; "
                      "`region = \"given\"` refuses instead)")
        con.print(f"region: the spec's box scaled by {syn.region_scale:.4g}: "
                  + ", ".join(f"{v} in [{a:.4g}, {b:.4g}]" for v, a, b in
                              zip(design.states + design.inputs,
                                  syn.bounds.palm.lower, syn.bounds.palm.upper)))
    for note in notes:
        con.print(note)
    ver = design.certificate.verdict
    con.print(f"[bold]{design.name}: {verdict_mod.headline(design.data)}[/], "
              f"{syn.sdp_count} SDPs, "
              f"{len(design.slabs)} slabs, {syn.seconds:.1f} s -> {outdir}/ "
              f"({len(written)} files)")
    if ver.value != verdict_mod.PLANT:
        ratio = ver.attained_ratio
        con.print(f"[bold yellow]warning[/]: {ver.reason}" + (
            f"; the attained error reaches {ratio:.3g}x what the eps allow"
            if ratio is not None and ratio > 1 else "") + (
            '; for a design certified for the plant, design with [design] bounds = "certified"'
            if ver.value == verdict_mod.GIVEN_EPS else
            f"; `ismpc-gen certify {outdir}` names the check that fails"))
    if syn.eps_scale is not None:
        con.print(f"search: Lemma 1 {syn.lemma1_label}; eps {syn.eps_label}; Theorem 2 "
                  f"holds up to {syn.eps_scale:.3g} x the eps used")
    if syn.theorem2.form == opt_table.EXACT_FORM:
        from ..report import EXACT_FORM_NOTE

        con.print(f"[bold yellow]note[/]: {EXACT_FORM_NOTE}")
    inv = design.invariant_set
    if inv is not None:
        from ..reference import set_widths

        names = [f"{v} - {v}_eq" if design.equilibrium else v
                 for v in design.states + design.inputs]
        ai, ex = set_widths(inv)
        con.print("certified set of initial states: every start has "
                  + ", ".join(f"|{v}| <= {a:.4g}" for v, a in zip(names, ex))
                  + " (its extent, others free); it meets each axis (others 0) at "
                  + ", ".join(f"{v} {a:.4g}" for v, a in zip(names, ai)))
    from ..render import implemented_text

    con.print(implemented_text(design).replace("SAMPLE_TIME = ", "the sample time "))


@emits_json
def cmd_certify(args, progress: Progress) -> int:
    """``certify``; a record too damaged to be read by a check is refused (exit 2, one line)
    with what was found, never an internal error."""
    from ..design import MALFORMED, malformed

    try:
        return _certify(args, progress)
    except IsmpcError:
        raise
    except MALFORMED as exc:
        raise malformed(exc) from None


def _certify(args, progress: Progress) -> int:
    """Verdict first (exit 0 for the plant, 4 for the given eps only, 2 not certified), then
    the counts and every warning; ``--verbose`` adds the full table."""
    import time

    from .. import certify, derived, implemented
    from .. import design as design_mod
    from .. import verdict as verdict_mod

    d = design_mod.load(args.design)
    t0 = time.perf_counter()
    checks = derived.check_record(d.data)
    t_lmi = time.perf_counter() - t0
    proof = None
    max_boxes = getattr(args, "max_boxes", None)
    if max_boxes is not None and not max_boxes > 0:
        raise InputError(f"must be > 0, got {max_boxes}", field="--max-boxes",
                         hint="Give the interval proof's cap in boxes per slab, e.g. "
                              "--max-boxes 4000000")
    if not args.fast and hasattr(certify, "prove"):
        t1 = time.perf_counter()
        proof = tuple(certify.prove(d.data, progress=progress, max_boxes=max_boxes))
        t_proof = time.perf_counter() - t1
    v = verdict_mod.decide(d.data, checks, proof)
    cert = d.certificate
    stored = None if cert is None or cert.verdict is None else cert.verdict.value
    if stored is not None and verdict_mod.VALUES.index(stored) < verdict_mod.VALUES.index(
            v.value):
        v = verdict_mod.Verdict(verdict_mod.NOT_CERTIFIED,
                                f"design.json claims {stored!r}, but the re-check gives "
                                f"{v.value!r}: {v.reason}", v.attained_ratio, v.proved)
    rows = tuple(checks) + tuple(proof or ())
    proved = {c.slab for c in proof or () if c.label == "proof.eps" and c.ok}
    warned_rows = [c for c in rows if c.ok and _live_warning(c, proved)]
    warned = sorted({c.warning for c in warned_rows})
    bad = [c for c in rows if not c.ok]
    form = None if cert is None else cert.form
    if args.json:
        emit_json({"ok": v.value != verdict_mod.NOT_CERTIFIED, "verdict": v.record(),
                   "proved": v.proved, "checks": [
            {"label": c.label, "slab": c.slab, "max_eig": c.max_eig, "ok": c.ok,
             "warning": getattr(c, "warning", None), "detail": getattr(c, "detail", "")}
            for c in rows]}, indent=1)
        if v.value == verdict_mod.NOT_CERTIFIED:
            _err("certificate does not hold: " + (_why(bad[0]) if bad else v.reason))
        return v.exit_code
    con = _console()
    con.print(f"[bold]{d.name}: {v.headline}[/]")
    con.print(f"  {v.reason}")
    timing = f"LMI and record checks {t_lmi:.2f} s"
    if proof is not None:
        timing += f"; interval proof of the eps from system.dynamics {t_proof:.1f} s"
    else:
        timing += "; interval proof skipped" + (" (--fast)" if args.fast else "")
    con.print(f"  {len(rows)} checks ({len(checks)} LMI/record, {len(proof or ())} proof), "
              f"{len(bad)} failed, {len(warned_rows)} warnings; {timing}")
    for c in bad:
        con.print(f"  [red]FAIL[/] {_why(c)}")
    for w in warned:
        k = sum(c.warning == w for c in warned_rows)
        con.print(f"  [yellow]warning[/] ({k} row{'' if k == 1 else 's'}): {w}")
    if form == opt_table.EXACT_FORM:
        from ..report import EXACT_FORM_NOTE

        con.print(f"  note: {EXACT_FORM_NOTE}")
    elif cert is not None and cert.young_weight != 1.0:
        con.print(f"  Theorem 2 re-checked at its Young weight mu = {cert.young_weight:g} (the "
                  "proof's cross-term bounds weighted; mu = 1 is eq. lmi2 as printed)")
    for line in implemented.summary(d.data):
        con.print(f"  {line}")
    if v.value == verdict_mod.NOT_CERTIFIED:
        first = bad[0] if bad else None
        _err("certificate does not hold: " + (_why(first) if first is not None else v.reason))
    if args.verbose:
        _print_table(con, f"{d.name}: every check (LMI rows: largest eigenvalue <= -margin; "
                     f"record rows: shortfall <= 0; margin "
                     f"{_margin(cert):.1e})",
                     ["label", "slab", "value", "", "note"], _lmi_rows(rows, proved))
    elif bad or warned:
        con.print("  (`--verbose` prints every check)")
    return v.exit_code


def _margin(cert) -> float:
    """The stored certificate margin (nan when the record has none)."""
    return float("nan") if cert is None or cert.margin is None else cert.margin
