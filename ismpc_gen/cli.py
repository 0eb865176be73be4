"""Command line: argument parsing, exit codes and progress. No mathematics lives here.

Exit codes (the table is :data:`ismpc_gen.errors.EXIT_CODES`, also printed by ``-h``):

- 0 success (``certify``: certified for the plant);
- 1 a check failed: ``check`` found differences, ``verify`` a failing step, ``montecarlo`` an
  unsound start, ``simulate`` a trajectory that left X x U (or an integrator failure);
- 2 bad input: spec, design.json, bounds file, argument, an output path that cannot be written
  (checked before any work), a missing tool; ``certify``: not certified;
- 3 infeasible design;
- 4 ``certify``: certified for the given eps only;
- 70 internal error (a bug; ``--debug`` prints the traceback and still exits 70);
- 130 interrupted.

No traceback unless ``--debug``; ``--debug`` keeps the exit code.

A design may be given as its directory or as the design.json in it, to every command that
reads one (render, check, verify, simulate, montecarlo, report, certify).
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

from . import __version__
from . import options as opt_table
from .errors import EXIT_CODES, InfeasibleError, InputError, IsmpcError
from .executor import engine
from .progress import Progress, default


class _Parser(argparse.ArgumentParser):
    def error(self, message: str):  # argparse's own errors: exit 2, one line, no usage dump
        self.exit(2, f"ismpc-gen: error: {message} (see `ismpc-gen {self.prog.split()[-1]} -h`)\n"
                  if " " in self.prog else f"ismpc-gen: error: {message}\n")


def _console(stderr: bool = False):
    import shutil

    from rich.console import Console

    width = max(110, shutil.get_terminal_size((110, 24)).columns)
    return Console(highlight=False, soft_wrap=True, width=width, stderr=stderr)


def _err(msg: str) -> None:
    print(f"ismpc-gen: {msg}", file=sys.stderr)


def _check_output(path: str | None, *, field: str = "-o", kind: str = "directory") -> None:
    """Fail at once (exit 2, naming the path) when ``path`` cannot be written.

    ``kind`` is ``"directory"`` (the path is, or will be created as, a directory) or ``"file"``.
    The nearest existing ancestor must be a directory in which a scratch directory can be
    created (it is removed again); nothing else is created.
    """
    import tempfile

    if path is None:
        return
    p = Path(path)
    if kind == "directory" and p.exists() and not p.is_dir():
        raise InputError(f"{p} exists and is not a directory", field=field,
                         hint="Give a directory (it is created if missing)")
    if kind == "file" and p.is_dir():
        raise InputError(f"{p} is a directory", field=field, hint="Give a file name")
    anc = p.absolute().parent if kind == "file" else p.absolute()
    while not anc.exists():
        anc = anc.parent
    if not anc.is_dir():
        raise InputError(f"cannot write {p}: {anc} is a file, not a directory", field=field,
                         hint="Consider another path")
    try:
        Path(tempfile.mkdtemp(prefix=".ismpc-gen-probe-", dir=anc)).rmdir()
    except OSError as exc:
        raise InputError(f"cannot write {p}: {anc} is not writable ({exc.strerror})",
                         field=field, hint="Consider another path") from None


def _design_dir(path: str) -> Path:
    """The directory of a design given as its directory or as its design.json."""
    p = Path(path)
    return p.parent if p.suffix == ".json" or p.is_file() else p


# ----------------------------------------------------------------------------- pipeline helpers

def _palm(spec_src: str, refine: int | None = None, budget: float | None = None):
    """Load, validate and linearise a spec (:func:`_spec`)."""
    from .model import build_palm

    return build_palm(_spec(spec_src, refine, budget))


def _spec(spec_src: str, refine: int | None = None, budget: float | None = None):
    """Load and validate a spec; ``refine`` overrides design.refine_limit and ``budget``
    design.budget."""
    from dataclasses import replace

    from .spec import load_spec

    spec = load_spec(spec_src)
    if refine is not None:
        spec = replace(spec, design=replace(spec.design, refine_limit=refine))
    if budget is not None:
        if not budget >= 0:
            raise InputError(f"must be >= 0, got {budget}", field="--budget")
        spec = replace(spec, design=replace(spec.design, budget=float(budget)))
    return spec


def _design_from_spec(spec_src: str, progress: Progress, refine: int | None = None,
                      budget: float | None = None, workers: int | None = None,
                      region_search: bool = False, bounds_file: str | None = None):
    """``(design, synthesis, notes)`` by the pipeline driver (:func:`ismpc_gen.pipeline.run`):
    the notes say where the bounds came from; eps too large to use are warned of at once."""
    from .pipeline import run

    spec = _spec(spec_src, refine, budget)
    if bounds_file is not None and (region_search or
                                    spec.design.region == opt_table.REGION_SEARCH):
        raise InputError("cannot be combined with the region search (it bounds every "
                         "scaled box anew)", field="--bounds",
                         hint="Drop --bounds or --region-search")
    got = run(spec, workers=workers, bounds_file=bounds_file,
              region_search=region_search, progress=progress, warn=_err)
    return got.design, got.synthesis, list(got.notes)


def _load_design(path: str, *, certified: bool = True):
    from . import design as design_mod

    d = design_mod.load(path)  # validates schema, shapes and numbers first
    if certified:
        try:
            _require_certificate(d)
        except IsmpcError:
            raise
        except design_mod.MALFORMED as exc:
            raise design_mod.malformed(exc) from None
    return d


def _require_certificate(d) -> None:
    from .derived import check_record
    from .errors import DesignFileError

    checks = check_record(d.data)
    bad = [c for c in checks if not c.ok]
    if bad:
        raise DesignFileError(f"certificate does not hold: {_why(bad[0])}", field="design.json",
                              hint="Consider regenerating it with `ismpc-gen design`")
    from .certify import PAIR_BY_PROOF

    # a pair only certify's proof settles needs no action here (certify runs the proof)
    warned = sorted({c.warning for c in checks if getattr(c, "warning", None)
                     and c.warning != PAIR_BY_PROOF})
    # "<mode> eps do not bound the PALM error on slab i (...)": one line for all the slabs,
    # with what to do (the verdict below says what the certificate covers)
    slabs = sorted({c.slab for c in checks if getattr(c, "warning", None)
                    and " eps do not bound the PALM error on slab " in c.warning})
    warned = [w for w in warned if " eps do not bound the PALM error on slab " not in w]
    if slabs:
        mode = d.bounds.mode or "the given"
        warned.append(f"the {mode} eps do not bound the PALM error on slab"
                      f"{'s' if len(slabs) > 1 else ''} {', '.join(map(str, slabs))}: the "
                      "certificate covers those eps, not the plant. For a design certified for "
                      'the plant, design with [design] bounds = "certified"; `ismpc-gen certify '
                      "DIR --verbose` shows each slab's numbers")
    for w in warned:
        _err(f"warning: {w}")
    from . import verdict as verdict_mod

    v = verdict_mod.decide(d.data, checks)          # no interval proof here: see `certify`
    _err(f"verdict: {v.value} ({d.name}; the eps proof is `ismpc-gen certify`'s)")


def _why(c) -> str:
    """What a failing check says: its detail, or its largest eigenvalue."""
    where = f" (slab {c.slab})" if c.slab is not None else ""
    detail = getattr(c, "detail", "")
    return f"{c.label}{where}: {detail}" if detail else \
        f"{c.label}{where} has max eigenvalue {c.max_eig:.3e}"


def _design_or_spec(src: str, progress: Progress):
    p = Path(src)
    if p.suffix == ".json" or (p.is_dir() and (p / "design.json").exists()):
        return _load_design(src)
    _err(f"{src} is a spec, not a design: designing it first (the whole design search, "
         "5-120 s; nothing is written). To simulate it again without that, run "
         f"`ismpc-gen design {src} -o DIR` once and `ismpc-gen simulate DIR`")
    return _design_from_spec(src, progress)[0]


def _render_files(design, precision: str) -> dict[str, bytes]:
    from .render import render

    return render(design, precision=precision)


def _print_table(console, title: str, columns: list[str], rows: list[list[str]]) -> None:
    from rich.table import Table

    t = Table(title=title, title_justify="left")
    for c in columns:
        t.add_column(c, justify="right" if c not in ("label", "LMI", "check", "step") else "left")
    for r in rows:
        t.add_row(*r)
    console.print(t)


def _attempt_rows(attempts) -> list[list[str]]:
    """The design search's rows: slabs, Lemma 1 variant, eps point, result, margin, time (and
    first the box scale, when a region fallback or search probed other boxes)."""
    boxes = _boxes(attempts)
    out = []
    for a in attempts:
        out.append(([f"x{a.box_scale:.4g}"] if boxes else []) + [
            str(a.slabs), a.lemma1, a.eps, a.result,
            "-" if a.max_eig is None else f"{a.max_eig:.3g}",
            "-" if a.eps_scale is None else f"{a.eps_scale:.3g}", f"{a.seconds:.2f}"])
    return out


def _boxes(attempts) -> bool:
    """Whether some row ran off the spec's box (then the table gets a ``box`` column)."""
    return any(a.box_scale != 1.0 for a in attempts)


ATTEMPT_COLUMNS = ["slabs", "Lemma 1", "eps", "result", "Thm 2 max eig", "eps margin k", "s"]


def _live_warning(c, proved=frozenset()) -> str | None:
    """The warning of a check row, unless the interval proof settled it: a ``theorem2.eps``
    row of a slab whose eps ``proof.eps`` proved (``proved``: those slabs). ``certify``'s
    warning count and ``--verbose``'s "warn" rows both use it."""
    warning = getattr(c, "warning", None)
    if not warning or (getattr(c, "label", None) == "theorem2.eps" and c.slab in proved):
        return None
    return warning


def _lmi_rows(checks, proved=frozenset()) -> list[list[str]]:
    """Table rows: label, slab, value, status (FAIL, warn, ok), note; a warning the interval
    proof of slab ``proved`` settled is an "ok" row that says so."""
    rows = []
    for c in checks:
        label, slab, val = (c.label, c.slab, c.max_eig) if hasattr(c, "label") else c
        ok = getattr(c, "ok", None)
        warning = _live_warning(c, proved)
        status = "" if ok is None else ("FAIL" if not ok else ("warn" if warning else "ok"))
        note = getattr(c, "detail", "") if ok is False else (warning or "")
        if ok and not warning and getattr(c, "warning", None):
            note = "settled: the interval proof proved this slab's eps (proof.eps)"
        rows.append([str(label), "-" if slab is None else str(slab), f"{val:.3e}", status,
                     note or ""])
    return rows


# ----------------------------------------------------------------------------- commands

def cmd_bounds(args, progress: Progress) -> int:
    """The brackets and eps; ``--json`` writes the bounds file ``design --bounds`` reads."""
    from dataclasses import replace

    palm = _palm(args.spec)
    from .bounds import bounds_file_dict, compute_bounds, scale_warnings

    if args.mode is not None and args.mode != palm.spec.design.bounds:
        from .model import build_palm

        spec = palm.spec   # the file records the mode it was computed in
        palm = build_palm(replace(spec, design=replace(spec.design, bounds=args.mode)))
    with engine(args.workers, args.scheduler):
        b = compute_bounds(palm, mode=args.mode, tolerance=args.tolerance, progress=progress,
                           workers=args.workers)
    for w in scale_warnings(b):
        _err(f"warning: eps too large: {w}")
    if args.json:
        print(json.dumps(bounds_file_dict(b), sort_keys=True, indent=1))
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


def cmd_design(args, progress: Progress) -> int:
    from .output import write_tree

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
        files.update(_report_files(design, progress, code=files,
                                   mc_samples=args.mc_samples))
    written = write_tree(outdir, files)
    if args.json:
        print(json.dumps({"output": str(outdir), "files": written,
                          "sdp_count": syn.sdp_count, "design_sha256": design.sha256,
                          "notes": notes}, sort_keys=True))
    elif not args.quiet:
        _print_design(_console(), design, syn, outdir, written, notes)
    return 0


def _failure_dir(args) -> Path:
    """Where a failed ``design`` writes its record: ``-o DIR``, else ``generated/<name>``."""
    if args.output:
        return Path(args.output)
    from .spec import load_spec

    return Path("generated") / load_spec(args.spec).name


def _table_rows(table) -> list[dict]:
    """The per-LMI rows of an :class:`InfeasibleError` as records."""
    out = []
    for c in table:
        label, slab, val = (c.label, c.slab, c.max_eig) if hasattr(c, "label") else c[:3]
        out.append({"label": str(label), "slab": slab, "max_eig": _finite(val),
                    "detail": getattr(c, "detail", "") or ""})
    return out


def _finite(v):
    import math

    return float(v) if v is not None and math.isfinite(float(v)) else None


def _next_steps(hint: str | None) -> tuple[str, list[str]]:
    """``(what binds, [next steps, most promising first])`` from a design-search hint
    (``"Binding: ... Next steps, most promising first: (1) ...; (2) ..."``)."""
    import re

    text = hint or ""
    head, sep, tail = text.partition("Next steps, most promising first:")
    if not sep:
        return "", [text] if text else []
    head = head.strip().rstrip(".")
    head = head[:1].lower() + head[1:]
    steps = [t.strip(" ;.") for t in re.split(r"\(\d+\)\s", tail) if t.strip(" ;.")]
    return head, steps


def _failure_files(spec_src: str, exc) -> dict[str, bytes]:
    """``attempts.json`` and ``report.md`` of a design search that found no certified design:
    every attempt, the closest miss and the ranked next steps (what the terminal showed)."""
    import hashlib

    from .spec import load_spec

    spec = load_spec(spec_src)
    binding, steps = _next_steps(exc.hint)
    rows = [{**a.record(), "seconds": round(float(getattr(a, "seconds", 0.0)), 3)}
            for a in exc.attempt_rows]
    record = {
        "schema": "ismpc-gen/attempts/1", "spec": spec.name, "origin": spec.origin,
        "spec_sha256": hashlib.sha256(spec.source.encode("utf-8")).hexdigest(),
        "exit_code": exc.exit_code, "result": "no certified design (infeasible)",
        "message": exc.message,
        "closest_miss": {"eps_margin": _finite(exc.eps_margin), "binding": binding,
                         "fastest_eigenvalue": _finite(exc.fastest),
                         "lmi_table": _table_rows(exc.table)},
        "next_steps": steps,
        "attempts": rows if rows else [{"line": line} for line in exc.attempts],
    }
    text = json.dumps(record, sort_keys=True, indent=1, allow_nan=False) + "\n"
    k = exc.eps_margin
    lines = [f"# {spec.name}: no certified design", "",
             f"`ismpc-gen design {spec_src}` found no certified design (exit 3). Every attempt, "
             "the per-LMI table of the closest miss and the next steps are in "
             "`attempts.json`; design.json and the code, if this directory has them, are from "
             "an earlier run.", "", f"**{exc.message}**", ""]
    if k is not None:
        lines += [f"Closest miss: Theorem 2 holds up to {100 * float(k):.3g}% of the eps it "
                  "needs" + (f"; {binding}" if binding else "") + ".", ""]
    if steps:
        lines += ["Next steps, most promising first:", ""]
        lines += [f"{n + 1}. {t}" for n, t in enumerate(steps)] + [""]
    cols = ATTEMPT_COLUMNS[:-1]
    lines += [f"Attempts ({len(exc.attempt_rows) or len(exc.attempts)}):", "",
              "| " + " | ".join(cols) + " |", "|" + "---|" * len(cols)]
    for a in exc.attempt_rows:
        lines.append("| " + " | ".join(str(c).replace("|", "\\|") for c in _attempt_rows([a])[0][
            -len(ATTEMPT_COLUMNS):-1]) + " |")
    if not exc.attempt_rows:
        lines = lines[:-2] + [f"- {line}" for line in exc.attempts]
    return {"attempts.json": text.encode("utf-8"),
            "report.md": ("\n".join(lines).rstrip() + "\n").encode("utf-8")}


def _print_design(con, design, syn, outdir: Path, written, notes) -> None:
    """The human summary of ``design``: the search, the verdict, the certified set."""
    from . import verdict as verdict_mod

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
        from .report import EXACT_FORM_NOTE

        con.print(f"[bold yellow]note[/]: {EXACT_FORM_NOTE}")
    inv = design.invariant_set
    if inv is not None:
        from .reference import set_widths

        names = [f"{v} - {v}_eq" if design.equilibrium else v
                 for v in design.states + design.inputs]
        ai, ex = set_widths(inv)
        con.print("certified set of initial states: every start has "
                  + ", ".join(f"|{v}| <= {a:.4g}" for v, a in zip(names, ex))
                  + " (its extent, others free); it meets each axis (others 0) at "
                  + ", ".join(f"{v} {a:.4g}" for v, a in zip(names, ai)))
    from .render import implemented_text

    con.print(implemented_text(design).replace("SAMPLE_TIME = ", "the sample time "))


def _report_files(design, progress: Progress, code=None, mc_samples=None) -> dict[str, bytes]:
    """report.md, plots and summary.json, rendered in a scratch directory.

    ``code`` are the rendered files (for the report's code-size table); by default they are
    rendered here. ``mc_samples``: the Monte Carlo's starts, exactly (0: none); by default
    the report's budgeted count (:func:`ismpc_gen.montecarlo.plan_count`).
    """
    import tempfile

    try:
        from . import report as report_mod
    except ImportError:  # pragma: no cover - report stage missing
        return {}
    with tempfile.TemporaryDirectory() as tmp:
        if code is None:
            code = _render_files(design, "double")
        count = {} if mc_samples is None else {"mc_samples": mc_samples, "mc_budget": None}
        report_mod.write_report(design, Path(tmp), progress=progress, code=code, **count)
        out = {}
        for p in sorted(Path(tmp).rglob("*")):
            if p.is_file():
                out[str(p.relative_to(tmp))] = p.read_bytes()
        return out


def cmd_report(args, progress: Progress) -> int:
    from .output import write_tree

    _check_output(args.output)
    design = _load_design(args.design)
    outdir = Path(args.output) if args.output else _design_dir(args.design)
    _check_output(str(outdir))
    write_tree(outdir, _report_files(design, progress, mc_samples=args.mc_samples))
    if not args.quiet:
        print(f"report written to {outdir}/report.md")
    return 0


def cmd_render(args, progress: Progress) -> int:
    from .output import write_tree

    _check_output(args.output)
    design = _load_design(args.design)
    outdir = Path(args.output)
    written = write_tree(outdir, _render_files(design, args.precision))
    if args.json:
        print(json.dumps({"output": str(outdir), "files": written}, sort_keys=True))
    elif not args.quiet:
        print(f"{design.name}: rendered {len(written)} files into {outdir}/")
    return 0


def _redesign_diffs(d: Path, progress: Progress) -> list[str]:
    """``check --redesign``: design again from the spec text ``d/design.json`` carries, render
    and report as ``design`` does, and name every file of ``d`` (but timings.md) that differs
    (for design.json, its first differing fields)."""
    import tempfile

    from . import design as design_mod
    from .derived import leaves
    from .render import rendered_precision

    old = design_mod.load(d / "design.json")
    text = design_mod.lookup_or(old.data, "system.spec")
    if not isinstance(text, str):
        raise InputError(f"{d}/design.json carries no spec text", field="check --redesign",
                         hint="Regenerate it with `ismpc-gen design`")
    with tempfile.TemporaryDirectory() as tmp:
        spec = Path(tmp) / f"{old.name}.toml"
        spec.write_text(text, encoding="utf-8")
        new, _, _ = _design_from_spec(str(spec), progress)
        files = _render_files(new, rendered_precision(d, old.name))
        if (d / "report.md").exists():
            files.update(_report_files(new, progress, code=files))
    have = {p.relative_to(d).as_posix() for p in d.rglob("*")
            if p.is_file() and "__pycache__" not in p.parts}
    out = []
    for rel in sorted((set(files) | have) - {"timings.md"}):
        if rel not in files or rel not in have:
            out.append(f"{d}/{rel}: {'only in the committed tree' if rel in have else 'new'}")
        elif (d / rel).read_bytes() != files[rel]:
            out.append(f"{d}/{rel}: differs")
            if rel == "design.json":
                a = dict(leaves(old.data))
                b = dict(leaves(json.loads(files[rel])))
                fields = [k for k in sorted(set(a) | set(b)) if a.get(k) != b.get(k)]
                out += [f"  {k}: {a.get(k)!r} -> {b.get(k)!r}" for k in fields[:10]]
                if len(fields) > 10:
                    out.append(f"  ... {len(fields) - 10} more fields")
    return out


def cmd_check(args, progress: Progress) -> int:
    from .render import check

    dirs = [_design_dir(d) for d in (args.dirs or ["generated"])]
    targets = []
    for d in dirs:
        if (d / "design.json").exists():
            targets.append(d)
        elif d.is_dir():
            targets += sorted(p.parent for p in d.glob("*/design.json"))
        else:
            raise InputError(f"{d} is not a directory", field="check",
                             hint="Give a generated directory, its design.json, or a folder "
                             "of generated directories")
    if not targets:
        raise InputError(f"no design.json under {', '.join(map(str, dirs))}", field="check")
    dirty = 0
    for d in targets:
        _load_design(str(d))
        diffs = _redesign_diffs(d, progress) if args.redesign else check(d)
        if diffs:
            dirty += 1
            for chunk in diffs:
                sys.stdout.write(chunk if chunk.endswith("\n") else chunk + "\n")
        if not args.quiet:
            print(f"{d}: {'differs' if diffs else 'up to date'}", file=sys.stderr)
    if dirty and args.redesign:
        _err(f"{dirty} design{'' if dirty == 1 else 's'} not reproduced by a fresh design on "
             "this machine; check the dependency versions against constraints.txt "
             "(`pip install -c constraints.txt .`) and the numerics pin (docs: determinism)")
        return 1
    if dirty:
        _err(f"{dirty} generated director{'y' if dirty == 1 else 'ies'} out of date; "
             "Consider `ismpc-gen render DIR/design.json -o DIR` or `pytest --update-golden`")
        return 1
    return 0


def cmd_certify(args, progress: Progress) -> int:
    """``certify``; a record too damaged to be read by a check is refused (exit 2, one line)
    with what was found, never an internal error."""
    from .design import MALFORMED, malformed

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

    from . import certify, derived, implemented
    from . import design as design_mod
    from . import verdict as verdict_mod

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
        print(json.dumps({"ok": v.value != verdict_mod.NOT_CERTIFIED, "verdict": v.record(),
                          "proved": v.proved, "checks": [
            {"label": c.label, "slab": c.slab, "max_eig": c.max_eig, "ok": c.ok,
             "warning": getattr(c, "warning", None), "detail": getattr(c, "detail", "")}
            for c in rows]}, sort_keys=True, indent=1))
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
        from .report import EXACT_FORM_NOTE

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


def cmd_verify(args, progress: Progress) -> int:
    from .verify import verify

    d = _design_dir(args.dir)
    _load_design(str(d))
    rep = verify(d, target=args.target, progress=progress,
                 require_all=getattr(args, "require_all", False))
    for line in rep.lines():
        print(line)
    return 0 if rep.ok else 1


def cmd_simulate(args, progress: Progress) -> int:
    """Simulate; a human summary (``--json``: the summary tree). Exit 1 when the trajectory
    left X x U (or the integrator failed)."""
    from . import simulate as sim

    _check_output(args.output)
    design = _design_or_spec(args.design, progress)
    units = dict(design.units)
    x0 = sim.parse_assignments(args.x0, design.states, field="--x0", units=units)
    u0 = sim.parse_assignments(args.u0, design.inputs, field="--u0", units=units) \
        if args.u0 else None
    res = sim.simulate(design, x0, u0=u0, t_end=args.t_end, mode=args.mode,
                       sample_time=args.sample_time, s_tol=args.s_tol, x_tol=args.x_tol)
    outdir = Path(args.output) if args.output else None
    if outdir is not None:
        import tempfile

        from .output import write_tree

        with tempfile.TemporaryDirectory() as tmp:
            sim.write_outputs(res, design, Path(tmp))
            files = {str(p.relative_to(tmp)): p.read_bytes()
                     for p in sorted(Path(tmp).rglob("*")) if p.is_file()}
        write_tree(outdir, files)
    if args.json:
        print(json.dumps(res.summary(), sort_keys=True))
    else:
        for line in sim.summary_lines(res, design):
            print(line)
        if outdir is not None:
            print(f"  summary.json and plots written to {outdir}/")
    return 0 if res.stayed else 1


def cmd_montecarlo(args, progress: Progress) -> int:
    from . import montecarlo

    _check_output(args.output)
    design = _load_design(args.design)
    with engine(args.workers, args.scheduler):
        res = montecarlo.run(design, samples=args.samples, seed=args.seed,
                             workers=args.workers, t_end=args.t_end, mode=args.mode,
                             progress=progress)
    if args.output:
        montecarlo.write_outputs(res, design, Path(args.output))
    for line in res.lines():
        print(line)
    return 0 if res.sound else 1


def cmd_bench(args, progress: Progress) -> int:
    from .bench import run_all

    if args.json:
        if args.only != ["corpus"]:
            raise InputError("--json is available for `--only corpus`", field="--json")
        from .bench.corpus import corpus_records

        print(json.dumps(corpus_records(progress=progress), sort_keys=True, indent=1))
        return 0
    _check_output(args.output, kind="file")
    text = run_all(quick=args.quick, only=args.only, progress=progress)
    Path(args.output).write_text(text, encoding="utf-8")
    print(text)
    return 0


def cmd_examples(args, progress: Progress) -> int:
    from .spec import EXAMPLES, example_path

    for name in EXAMPLES:
        print(f"{name}\t{example_path(name)}")
    return 0


# ----------------------------------------------------------------------------- parser

SCHEDULER_HELP = ("run the parallel work on the Dask cluster of this scheduler, e.g. "
                  "tcp://HOST:8786 (overrides --workers; needs pip install \"ismpc-gen[dask]\")")


MC_SAMPLES_HELP = ("the report's Monte Carlo: exactly N starts (0: none); default: up to 200, as "
                   "many as 2,000,000 integrator steps allow, a count the same on every machine")


def _target_names() -> tuple[str, ...]:
    """``verify --target`` choices: every registered backend's targets."""
    from .backends import registry

    return registry.target_names()


def _precisions() -> tuple[str, ...]:
    """``--precision`` choices (the first the default): every registered backend's."""
    from .backends import registry

    return registry.precisions()


def build_parser() -> argparse.ArgumentParser:
    p = _Parser(prog="ismpc-gen", description="Certified integral sliding-mode parallel "
                "controllers from nonlinear plant models, emitted as C99 and pure Python.",
                epilog="exit codes: " + "; ".join(f"{k} {v}" for k, v in EXIT_CODES.items()))
    p.add_argument("--version", action="version", version=f"ismpc-gen {__version__}")
    common = argparse.ArgumentParser(add_help=False)
    common.add_argument("--debug", action="store_true", help="show tracebacks")
    common.add_argument("--quiet", "-q", action="store_true", help="no progress output")
    common.add_argument("--json", action="store_true", help="machine-readable output on stdout")
    sub = p.add_subparsers(dest="command", required=True, parser_class=_Parser)
    _design_commands(sub, common)
    _code_commands(sub, common)
    _run_commands(sub, common)
    return p


def _design_commands(sub, common) -> None:
    """``design``, ``bounds``, ``certify``."""
    s = sub.add_parser("design", parents=[common], help="bounds + synthesis + render + report")
    s.add_argument("spec", help="TOML spec or built-in example (pendulum, chua)")
    s.add_argument("-o", "--output", help="output directory (default generated/<name>)")
    s.add_argument("--refine", type=int, default=None, metavar="N",
                   help="split slabs up to N times when an LMI is infeasible (Algorithm 2; "
                        f"default design.refine_limit = {opt_table.default('refine_limit')})")
    s.add_argument("--budget", type=float, default=None, metavar="SECONDS",
                   help="let the design search go on this long to enlarge the certified set")
    s.add_argument("--region-search", action="store_true",
                   help="find the largest uniform scaling of the box with a design certified "
                        "for the plant (design.region = \"search\")")
    s.add_argument("--bounds", default=None, metavar="FILE",
                   help="reuse the bounds of `ismpc-gen bounds SPEC --json > FILE` (checked: "
                        "the spec's sha256, the mode and the bounds options must match)")
    s.add_argument("--precision", choices=_precisions(), default=_precisions()[0])
    s.add_argument("--no-report", action="store_true", help="skip report.md and plots")
    s.add_argument("--mc-samples", type=int, default=None, metavar="N", help=MC_SAMPLES_HELP)
    s.add_argument("--workers", type=int, default=None, metavar="N",
                   help="processes for the bounds stage (default: all cores; 1: no pool)")
    s.add_argument("--scheduler", default=None, metavar="ADDRESS", help=SCHEDULER_HELP)
    s.set_defaults(func=cmd_design)

    s = sub.add_parser("bounds", parents=[common], help="certified approximation-error brackets")
    s.add_argument("spec")
    s.add_argument("--mode", choices=opt_table.BOUNDS_MODES, default=None,
                   help="eps mode (default: the spec's design.bounds)")
    s.add_argument("--tolerance", type=float, default=0.01, help="relative gap (default 0.01)")
    s.add_argument("--workers", type=int, default=None, metavar="N",
                   help="processes for the per-sup brackets (default: all cores; 1: no pool)")
    s.add_argument("--scheduler", default=None, metavar="ADDRESS", help=SCHEDULER_HELP)
    s.set_defaults(func=cmd_bounds)

    s = sub.add_parser("certify", parents=[common],
                       help="re-check a design: LMIs, record, and the eps from the dynamics")
    s.add_argument("design", help="design.json or its directory")
    s.add_argument("--fast", action="store_true",
                   help="skip the interval proof of the eps (the verdict says so)")
    s.add_argument("--max-boxes", type=int, default=None, metavar="N",
                   help="cap of the interval proof's adaptive budget, in boxes per slab "
                        "(default 1000000; it grows x4 per round while the undecided boxes "
                        "shrink)")
    s.add_argument("--verbose", "-v", action="store_true", help="print every check")
    s.set_defaults(func=cmd_certify)


def _code_commands(sub, common) -> None:
    """``render``, ``check``, ``verify``."""
    s = sub.add_parser("render", parents=[common], help="render C and Python from design.json")
    s.add_argument("design", help="design.json or its directory")
    s.add_argument("-o", "--output", required=True)
    s.add_argument("--precision", choices=_precisions(), default=_precisions()[0])
    s.set_defaults(func=cmd_render)

    s = sub.add_parser("check", parents=[common],
                       help="re-render committed designs; exit 1 with a diff if anything differs")
    s.add_argument("dirs", nargs="*", help="generated directories (default: generated/)")
    s.add_argument("--redesign", action="store_true",
                   help="design each again from the spec text its design.json carries and "
                        "diff every file (but timings.md): the same bytes on this machine?")
    s.set_defaults(func=cmd_check)

    s = sub.add_parser("verify", parents=[common], help="compile and run the generated C")
    s.add_argument("dir", help="a rendered design directory or its design.json")
    s.add_argument("--target", choices=_target_names(), default="host")
    s.add_argument("--require-all", action="store_true",
                   help="fail when a tool is missing (default: its steps are SKIPPED, naming "
                        "the Debian package)")
    s.set_defaults(func=cmd_verify)


def _run_commands(sub, common) -> None:
    """``simulate``, ``montecarlo``, ``report``, ``bench``, ``examples``."""
    s = sub.add_parser("simulate", parents=[common],
                       help="closed-loop simulation (exit 1 when it leaves X x U)")
    s.add_argument("design", help="design.json, its directory, or a spec")
    s.add_argument("--x0", required=True,
                   help='e.g. "x1=82deg,x2=0": a value may carry its [units] unit (deg for a '
                        'variable in rad); physical values for a spec with [equilibrium] (a '
                        'name not given is at the equilibrium)')
    s.add_argument("--u0", default=None)
    s.add_argument("--t-end", type=float, default=None,
                   help="end time in the spec's time unit (default: from the design's "
                        "certified decay rate; the summary says which)")
    s.add_argument("--mode", choices=("continuous", "sampled"), default="continuous")
    s.add_argument("--sample-time", type=float, default=None,
                   help="sampled mode: controller period (default: the design's)")
    s.add_argument("--s-tol", type=float, default=None,
                   help="'sliding reached' tolerance on ||s|| (default: delta)")
    s.add_argument("--x-tol", type=float, default=None,
                   help="'converged': every state within this fraction of its own half-width "
                        "of X (default 0.01)")
    s.add_argument("-o", "--output", default=None)
    s.set_defaults(func=cmd_simulate)

    s = sub.add_parser("montecarlo", parents=[common], help="Monte Carlo over the certified set")
    s.add_argument("design", help="design.json or its directory")
    s.add_argument("--samples", type=int, default=1000)
    s.add_argument("--seed", type=int, default=0)
    s.add_argument("--workers", type=int, default=None)
    s.add_argument("--scheduler", default=None, metavar="ADDRESS", help=SCHEDULER_HELP)
    s.add_argument("--t-end", type=float, default=None,
                   help="end time in the spec's time unit (default: from the design's "
                        "certified decay rate)")
    s.add_argument("--mode", choices=("continuous", "sampled"), default="continuous")
    s.add_argument("-o", "--output", default=None)
    s.set_defaults(func=cmd_montecarlo)

    s = sub.add_parser("report", parents=[common], help="write report.md and plots for a design")
    s.add_argument("design", help="design.json or its directory")
    s.add_argument("-o", "--output", default=None)
    s.add_argument("--mc-samples", type=int, default=None, metavar="N", help=MC_SAMPLES_HELP)
    s.set_defaults(func=cmd_report)

    s = sub.add_parser("bench", parents=[common], help="run every benchmark, write bench.md")
    s.add_argument("--quick", action="store_true")
    s.add_argument("--only", action="append", default=None,
                   help="stage(s) to run: bounds, synthesis, render, codegen, simulate, corpus")
    s.add_argument("-o", "--output", default="bench.md")
    s.set_defaults(func=cmd_bench)

    s = sub.add_parser("examples", parents=[common], help="list built-in examples")
    s.set_defaults(func=cmd_examples)


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    progress = default(quiet=args.quiet or args.json)
    try:
        return int(args.func(args, progress) or 0)
    except IsmpcError as exc:
        if args.debug:
            import traceback

            traceback.print_exc()
        _err(f"error: {exc}")
        if isinstance(exc, InfeasibleError) and exc.table:
            _print_table(_console(stderr=True), "per-LMI check",
                         ["label", "slab", "max eig", "", "note"], _lmi_rows(exc.table))
        return exc.exit_code
    except KeyboardInterrupt:
        _err("interrupted; nothing was written")
        return 130
    except Exception as exc:  # noqa: BLE001 - the last line of defence: no traceback
        if args.debug:          # the traceback, and still the exit code of an internal error
            import traceback

            traceback.print_exc()
            _err(f"internal error: {type(exc).__name__}: {exc} (a bug: please report it "
                 "with this traceback)")
        else:
            _err(f"internal error: {type(exc).__name__}: {exc} (run with --debug for a "
                 "traceback)")
        return 70


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
