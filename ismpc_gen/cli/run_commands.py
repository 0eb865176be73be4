"""The run commands: ``simulate``, ``montecarlo``, ``report``, ``bench`` and ``examples``."""

from __future__ import annotations

from pathlib import Path

from ..errors import InputError
from ..executor import engine
from ..progress import Progress
from .console import emit_json, emits_json
from .inputs import _check_output, _design_dir, _load_design
from .stages import _design_or_spec, _report_files


def cmd_report(args, progress: Progress) -> int:
    from ..output import write_tree

    _check_output(args.output)
    design = _load_design(args.design)
    outdir = Path(args.output) if args.output else _design_dir(args.design)
    _check_output(str(outdir))
    write_tree(outdir, _report_files(design, progress, mc_samples=args.mc_samples))
    if not args.quiet:
        print(f"report written to {outdir}/report.md")
    return 0


@emits_json
def cmd_simulate(args, progress: Progress) -> int:
    """Simulate; a human summary (``--json``: the summary tree). Exit 1 when the trajectory
    left X x U (or the integrator failed)."""
    from .. import simulate as sim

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

        from ..output import write_tree

        with tempfile.TemporaryDirectory() as tmp:
            sim.write_outputs(res, design, Path(tmp))
            files = {str(p.relative_to(tmp)): p.read_bytes()
                     for p in sorted(Path(tmp).rglob("*")) if p.is_file()}
        write_tree(outdir, files)
    if args.json:
        emit_json(res.summary())
    else:
        for line in sim.summary_lines(res, design):
            print(line)
        if outdir is not None:
            print(f"  summary.json and plots written to {outdir}/")
    return 0 if res.stayed else 1


def cmd_montecarlo(args, progress: Progress) -> int:
    from .. import montecarlo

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


@emits_json
def cmd_bench(args, progress: Progress) -> int:
    from ..bench import run_all

    if args.json:
        if args.only != ["corpus"]:
            raise InputError("--json is available for `--only corpus`", field="--json")
        from ..bench.corpus import corpus_records

        emit_json(corpus_records(progress=progress), indent=1)
        return 0
    _check_output(args.output, kind="file")
    text = run_all(quick=args.quick, only=args.only, progress=progress)
    Path(args.output).write_text(text, encoding="utf-8")
    print(text)
    return 0


def cmd_examples(args, progress: Progress) -> int:
    from ..spec import EXAMPLES, example_path

    for name in EXAMPLES:
        print(f"{name}\t{example_path(name)}")
    return 0
