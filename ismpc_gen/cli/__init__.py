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

The package: this module holds the parser and :func:`main` (the parser reads each command
function from here when it is built, so a patched ``ismpc_gen.cli.cmd_*`` takes effect);
``console`` the printing helpers, ``inputs`` the checks of what a command reads (output paths,
specs, designs), ``stages`` the pipeline a command drives (design, render, report),
``failure`` the record of a design search that found nothing, and one module per command
group: ``design_commands`` (design, bounds, certify), ``code_commands`` (render, check,
verify), ``run_commands`` (simulate, montecarlo, report, bench, examples).
"""

from __future__ import annotations

import argparse

from .. import __version__
from .. import options as opt_table
from ..errors import EXIT_CODES, InfeasibleError, IsmpcError
from ..progress import default
from .code_commands import cmd_check, cmd_render, cmd_verify
from .console import (
    ATTEMPT_COLUMNS,
    _console,
    _err,
    _lmi_rows,
    _print_table,
    json_stdout,
)
from .design_commands import cmd_bounds, cmd_certify, cmd_design
from .run_commands import cmd_bench, cmd_examples, cmd_montecarlo, cmd_report, cmd_simulate

__all__ = [
    "ATTEMPT_COLUMNS",
    "MC_SAMPLES_HELP",
    "SCHEDULER_HELP",
    "build_parser",
    "cmd_bench",
    "cmd_bounds",
    "cmd_certify",
    "cmd_check",
    "cmd_design",
    "cmd_examples",
    "cmd_montecarlo",
    "cmd_render",
    "cmd_report",
    "cmd_simulate",
    "cmd_verify",
    "main",
]


class _Parser(argparse.ArgumentParser):
    def error(self, message: str):  # argparse's own errors: exit 2, one line, no usage dump
        self.exit(2, f"ismpc-gen: error: {message} (see `ismpc-gen {self.prog.split()[-1]} -h`)\n"
                  if " " in self.prog else f"ismpc-gen: error: {message}\n")


SCHEDULER_HELP = ("run the parallel work on the Dask cluster of this scheduler, e.g. "
                  "tcp://HOST:8786 (overrides --workers; needs pip install \"ismpc-gen[dask]\")")


MC_SAMPLES_HELP = ("the report's Monte Carlo: exactly N starts (0: none); default: up to 200, as "
                   "many as 2,000,000 integrator steps allow, a count the same on every machine")


def _target_names() -> tuple[str, ...]:
    """``verify --target`` choices: every registered backend's targets."""
    from ..backends import registry

    return registry.target_names()


def _precisions() -> tuple[str, ...]:
    """``--precision`` choices (the first the default): every registered backend's."""
    from ..backends import registry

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
        if args.json and getattr(args.func, "emits_json", False):
            with json_stdout():     # stdout carries the one document, nothing a solver prints
                return int(args.func(args, progress) or 0)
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
