"""Verify a rendered controller: compile it, replay its vectors, fuzz it, cross-build it.

``verify(directory, target="host")`` works on a rendered ``generated/<name>/`` directory (the
output of :mod:`ismpc_gen.render`) and returns a :class:`VerifyReport`, one
:class:`VerifyStep` per check. Nothing is written into ``directory``; every build happens in a
temporary work directory.

``host``
    the library compiled by gcc and clang as C99 with the strict warning set (:data:`STRICT_C`,
    at every level of :data:`OPT_LEVELS`) and as C++ by g++ and clang++ (plus a C++ consumer
    linked against the C object, which needs ``extern "C"``); the test program replaying
    ``vectors/`` in double precision (the committed rendering) and in single precision
    (re-rendered with ``render.render(design, precision="single")``), by gcc and clang; ASan +
    UBSan over fuzzed ``step`` calls (``templates/verify/fuzz_driver.c``: NaN, +-Inf, huge
    values, denormals, states outside the box, bad ``dt``; it also checks the flags and that a
    rejected call keeps the state) and over the test program; valgrind memcheck on the test
    program; ``nm``: every exported symbol (and every header macro, typedef and enum constant)
    carries the prefix; the ``c/CMakeLists.txt`` library target built with
    ``add_subdirectory`` under the caller's flags only (when cmake exists); the library
    compiled with ``-O2 -ffast-math`` (:data:`FASTMATH`, strict warnings, gcc and clang, both
    precisions) and linked into the test program and the fuzz driver, which stay IEEE-compiled
    so that their own NaN checks are honest: the statuses, regions, outside indices and the kept
    state must be exact, the values within a derived bound (below); MISRA C:2012 through
    ``cppcheck --addon=misra --std=c99`` on the library (``<name>_ismpc.c`` and the header it
    includes): a finding on any rule outside the header's Advisory deviation table (rule,
    count) fails, so does a deviated rule found more often than declared.

    A step whose tool is missing (clang, the clang sanitizer runtime, valgrind, cppcheck,
    cmake...) is reported SKIPPED with the Debian package that brings it, and does not fail
    the run; only gcc is needed (``require_all=True``, ``--require-all``: a missing tool is an
    error, :class:`~ismpc_gen.errors.ToolchainError`).
``cortex-m4``
    the single-precision rendering built with ``arm-none-eabi-gcc`` for a Cortex-M4F
    (:data:`M4_FLAGS`, strict warnings), newlib nano + semihosting (rdimon), the
    ``templates/firmware/`` startup file (FPU enabled through CPACR) and linker script, run
    under ``qemu-system-arm -M mps2-an386 -semihosting`` (the exit status comes back through
    semihosting SYS_EXIT; a fault exits 126; a hang times out); ``nm`` on the target object;
    the library's ``.text/.data/.bss`` (``arm-none-eabi-size``) and its worst stack use: the
    ``-fstack-usage`` frames along the ``-fcallgraph-info`` call graph, and the same through
    the linked image's disassembly (libc/libm included; the two must agree on every library
    frame). The double rendering runs there too (software double on the FPv4-SP), and the
    single one once more with the library compiled with ``-ffast-math``.

Fast-math tolerance (derived, not guessed). ``-ffast-math`` may evaluate each expression in any
order, contract into FMAs and flush denormals. Each step is a set of chains of at most ``k =``
:func:`ismpc_gen.reference.chain_length` ``(n, m) = max(N + m + 9, 2 N + 2)`` dependent
roundings (``N = n + m``); whatever the order, a chain of ``k`` roundings of unit roundoff
``u`` (``2^-53`` double, ``2^-24`` single) has a relative error at most ``gamma_k = k u / (1 -
k u)`` in each term of its expanded sum (Higham, Lemma 3.1; the standard bound ``|fl(sum a_i
b_i) - sum a_i b_i| <= gamma_n sum |a_i b_i|``). The vectors carry, per output, the scale of
that sum (:class:`ismpc_gen.reference.Rounding`: the magnitudes of the output's terms plus
those inherited through ``s`` and the state from earlier steps, a first-order running error
analysis). Both the fast-math library and the reference round, so a value matches when
``|got - want| <= TOLERANCE max(|want|, 1) + 2 gamma_k scale`` (:func:`fastmath_rounding`;
``TOLERANCE`` the committed replay tolerance, which also covers flush-to-zero). An exact 0
whose terms are large (a surface ``s`` that cancels) then gets the room its terms need,
while a wrong constant, far above ``gamma_k``, still fails.

The semantics checked are those of :mod:`ismpc_gen.reference` (Theorem 1 eq. ``cont``/``errd``
on the integral surface of eq. ``resurf``); the test vectors come from that reference.

Where the parts are: this module is the runner, and knows no language. A backend declares its
targets (:class:`~ismpc_gen.backends.base.Target`: the tools, how to open the committed
rendering, the checks, the figures below the table) in the registry
(:mod:`ismpc_gen.backends.registry`); :func:`verify` looks the target up there, opens the
rendering through it, runs its :class:`~ismpc_gen.backends.base.Check` objects in order and
collects their rows and the target's figures into a :class:`VerifyReport`, passing the checks
what needs a stage through :class:`~ismpc_gen.backends.base.RunOptions` (:func:`render_into`
and the reference's rounding bound). The C checks are :mod:`ismpc_gen.backends.c.host` and
:mod:`~ismpc_gen.backends.c.m4`, on the C toolchain (:mod:`ismpc_gen.backends.c.toolchain`:
flag sets, renderings, the header, ``nm``, ``size`` and stack readers) and the MISRA table and
checker (:mod:`ismpc_gen.backends.c.misra`); their helpers stay importable from here for the
callers of the earlier API.
"""

from __future__ import annotations

import shutil
import tempfile
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path

from .backends import registry
from .backends.base import FUZZ_STEPS, Check, RunOptions, Target, fill

# The C backend's helpers, re-exported for the callers of the earlier API (scripts, the
# benchmarks, the tests); the runner itself uses none of them.
from .backends.c.misra import MISRA_CPPCHECK, misra_deviations, misra_findings, misra_verdict
from .backends.c.toolchain import (
    FASTMATH,
    FASTMATH_ROUNDINGS,
    M4_FLAGS,
    OPT_LEVELS,
    STRICT_C,
    STRICT_CXX,
    UNIT_ROUNDOFF,
    Rendering,
    StackUse,
    exported_symbols,
    foreign_symbols,
    fuzz_config,
    header_flags,
    header_names,
    header_precision,
    image_stack,
    loosened,
    parse_call_graph,
    parse_disassembly,
    parse_stack_usage,
    size_of,
    templates_dir,
    worst_stack,
)
from .backends.c.toolchain import fastmath_rounding as _fastmath_rounding
from .backends.process import APT_PACKAGES
from .design import Design
from .design import load as load_design
from .errors import InputError, IsmpcError, ToolchainError
from .progress import SILENT, Progress

#: Verification targets of every registered backend (``--target``), in registry order.
TARGETS = registry.LiveTuple(registry.target_names)

# The C targets' tables, as the registry holds them (for the callers of the earlier API).
#: Groups of host checks, for ``verify(..., checks=...)``; ``nm`` implies ``compile``.
HOST_CHECKS = registry.target("host").groups
#: Tools of the host and the Cortex-M4 targets.
HOST_TOOLS = registry.target("host").tools
M4_TOOLS = registry.target("cortex-m4").tools


def rounding_gamma(n: int, m: int, unit_roundoff: float) -> float:
    """The bound ``gamma_k`` of a chain of roundings that the runner lends the checks
    (:func:`ismpc_gen.reference.rounding_gamma`, imported when a check asks)."""
    from .reference import rounding_gamma as gamma

    return gamma(n, m, unit_roundoff)


def fastmath_rounding(precision: str, n: int, m: int) -> float:
    """The C backend's coefficient of the vectors' rounding scale in a fast-math replay,
    ``FASTMATH_ROUNDINGS * gamma_k`` with ``k =`` :func:`ismpc_gen.reference.chain_length`
    (see the module docstring): :func:`ismpc_gen.backends.c.toolchain.fastmath_rounding` with
    :func:`rounding_gamma`, for the callers of the earlier API."""
    return _fastmath_rounding(precision, n, m, rounding_gamma)


# ----------------------------------------------------------------------------- records

@dataclass(frozen=True)
class VerifyStep:
    """One check: its name, whether it passed, a one-to-few-line detail, and wall time (s)."""

    name: str
    ok: bool
    detail: str
    seconds: float
    skipped: bool = False      # a tool it needs is missing (``ok`` is true, nothing ran)

    @property
    def result(self) -> str:
        return "SKIPPED" if self.skipped else ("ok" if self.ok else "FAIL")


@dataclass(frozen=True)
class VerifyReport:
    """What :func:`verify` found. ``ok`` is true when every step passed.

    For ``cortex-m4``: ``text``/``data``/``bss`` are the library object's section sizes in
    bytes (single precision), ``elf_text``... those of the whole test image, ``stack`` the worst
    stack use per public function, and ``stack_bytes`` the largest of them.
    """

    name: str
    target: str
    directory: str
    steps: tuple[VerifyStep, ...]
    text: int | None = None
    data: int | None = None
    bss: int | None = None
    elf_text: int | None = None
    elf_data: int | None = None
    elf_bss: int | None = None
    stack: tuple[StackUse, ...] = ()
    fuzz_steps: int = 0

    @property
    def ok(self) -> bool:
        """Some step ran and every step that ran passed (SKIPPED steps do not fail)."""
        return any(not s.skipped for s in self.steps) and all(s.ok for s in self.steps)

    @property
    def skipped(self) -> tuple[VerifyStep, ...]:
        return tuple(s for s in self.steps if s.skipped)

    @property
    def stack_bytes(self) -> int | None:
        """Worst stack over the public functions: the linked image's figure (libm included)
        when the disassembly was analysed, else the library-only ``-fstack-usage`` chain."""
        return max((s.worst if s.image_worst is None else max(s.worst, s.image_worst)
                    for s in self.stack), default=None)

    @property
    def failed(self) -> tuple[VerifyStep, ...]:
        return tuple(s for s in self.steps if not s.ok)

    def lines(self) -> list[str]:
        """A human-readable table: one row per step, then sizes and stack (cortex-m4)."""
        width = max([len(s.name) for s in self.steps] + [4])
        ran = [s for s in self.steps if not s.skipped]
        skipped = f", {len(self.skipped)} skipped" if self.skipped else ""
        out = [f"verify {self.name} --target {self.target}: "
               f"{'PASS' if self.ok else 'FAIL'} ({sum(s.ok for s in ran)}/"
               f"{len(ran)} steps{skipped})"]
        out.append(f"  {'step':<{width}}  result   time     detail")
        for s in self.steps:
            detail = s.detail.splitlines() or [""]
            out.append(f"  {s.name:<{width}}  {s.result:<7}  "
                       f"{s.seconds:6.2f}s  {detail[0]}")
            for extra in detail[1:]:
                out.append(f"  {'':<{width}}  {'':<7}  {'':7}  {extra}")
        out += self.figures()
        return out

    def figures(self) -> list[str]:
        """The target's figures below the table (sizes, stack: its ``summary``), if any."""
        try:
            summary = registry.target(self.target).summary
        except KeyError:
            return []
        return [] if summary is None else summary(self)

    def to_dict(self) -> dict:
        """Plain JSON-able form (sorted keys when dumped), e.g. for ``--json`` output."""
        return {
            "name": self.name, "target": self.target, "ok": self.ok,
            "steps": [{"name": s.name, "ok": s.ok, "skipped": s.skipped, "detail": s.detail,
                       "seconds": round(s.seconds, 3)} for s in self.steps],
            "size": None if self.text is None else
            {"text": self.text, "data": self.data, "bss": self.bss},
            "elf_size": None if self.elf_text is None else
            {"text": self.elf_text, "data": self.elf_data, "bss": self.elf_bss},
            "stack": [{"function": s.function, "frame": s.frame, "worst": s.worst,
                       "chain": list(s.chain), "external": list(s.external),
                       "bounded": s.bounded, "image_worst": s.image_worst,
                       "image_chain": list(s.image_chain)} for s in self.stack],
            "fuzz_steps": self.fuzz_steps,
        }


# ----------------------------------------------------------------------------- helpers


def require_tool(tool: str, target: str = "host") -> str:
    """Absolute path of ``tool``, or :class:`ToolchainError` naming its apt package."""
    path = shutil.which(tool)
    if path is None:
        pkg = APT_PACKAGES.get(tool, tool)
        raise ToolchainError(f"`{tool}` is not installed (needed by --target {target})",
                             field="verify", hint=f"Consider `apt-get install {pkg}`")
    return path


def check_toolchain(target: str, require_all: bool = True) -> None:
    """Raise :class:`ToolchainError` for the first tool ``target`` needs and lacks: every tool
    (and probe) with ``require_all``, else only the target's core tools (host: gcc)."""
    tgt = _target(target)
    for tool in (tgt.tools if require_all else tgt.core_tools):
        if tool in tgt.probes:
            if not tgt.probes[tool]():
                pkg = tgt.packages.get(tool, tool)
                raise ToolchainError(f"the {tool} is not installed (needed by --target "
                                     f"{target})", field="verify",
                                     hint=f"Consider `apt-get install {pkg}`")
        else:
            require_tool(tool, target)
    if tgt.extra_toolchain is not None:
        tgt.extra_toolchain()


def missing_tools(tgt: Target, tools: Sequence[str]) -> list[str]:
    """The tools (or probed components) of ``tools`` that are not available."""
    out = []
    for tool in tools:
        probe = tgt.probes.get(tool)
        if (probe is not None and not probe()) or (probe is None and shutil.which(tool) is None):
            out.append(tool)
    return out


def _target(name: str) -> Target:
    """The registered target ``name``, or :class:`InputError` listing the known ones."""
    try:
        return registry.target(name)
    except KeyError:
        raise InputError(f"unknown target {name!r}, expected one of {', '.join(TARGETS)}",
                         field="--target") from None


class _Steps:
    """Collects :class:`VerifyStep` rows; a step is a callable returning ``(ok, detail)``."""

    def __init__(self, task, enabled: frozenset[str] | None = None,
                 target: Target | None = None) -> None:
        self.rows: list[VerifyStep] = []
        self.task = task
        self.enabled = enabled
        self.target = target

    def want(self, group: str) -> bool:
        return self.enabled is None or group in self.enabled

    def run(self, name: str, fn: Callable[[], tuple[bool, str]], group: str = "") -> bool:
        if group and not self.want(group):
            return False
        self.task.update(f"verify: {name}")
        t0 = time.perf_counter()
        try:
            ok, detail = fn()
        except (IsmpcError, OSError) as exc:   # e.g. a constant that does not fit in float
            ok, detail = False, f"{type(exc).__name__}: {exc}"
        self.rows.append(VerifyStep(name, bool(ok), detail, time.perf_counter() - t0))
        self.task.advance()
        return bool(ok)

    def skip(self, name: str, reason: str) -> None:
        self.rows.append(VerifyStep(name, False, f"not run: {reason}", 0.0))
        self.task.advance()

    def skip_missing(self, name: str, missing: Sequence[str]) -> None:
        """A SKIPPED row: the tools are missing (their Debian packages named)."""
        pkgs = self.target.packages if self.target is not None else APT_PACKAGES
        what = ", ".join(f"{m} (apt-get install {pkgs.get(m, m)})" for m in missing)
        self.rows.append(VerifyStep(name, True, f"missing {what}", 0.0, skipped=True))
        self.task.advance()

    def check(self, check: Check, state) -> None:
        """Run one :class:`~ismpc_gen.backends.base.Check` on ``state`` (or record why not)."""
        name = check.title(state)
        if check.group and not self.want(check.group):
            return
        if check.requires is not None and not check.requires(state):
            if check.skip_reason is not None:
                self.skip(name, check.skip_reason)
            return
        if check.run is None:
            return
        if self.target is not None:
            missing = missing_tools(self.target, check.tools)
            if missing:
                self.skip_missing(name, missing)
                if check.if_failed is not None:
                    self.skip_missing(fill(check.if_failed[0], state), missing)
                return
        ok = self.run(name, lambda: check.run(state))
        if not ok and check.if_failed is not None:
            failed_name, reason = check.if_failed
            self.skip(fill(failed_name, state), reason)


def render_into(design: Design, root: Path, precision: str) -> Path:
    """Render ``design`` in ``precision`` into ``root`` (a scratch directory).

    Parameters
    ----------
    design : Design
        The record (its ``design.json`` is written beside the rendered files).
    root : Path
        The directory; created when missing.
    precision : str
        One of :data:`ismpc_gen.render.PRECISIONS`.

    Returns
    -------
    Path
        ``root``, for the backend to open (:class:`~ismpc_gen.backends.base.RunOptions`).
    """
    from . import render  # render is an earlier stage: the import is allowed, kept lazy

    files = render.render(design, precision=precision)
    for rel, data in sorted(files.items()):
        p = root / rel
        p.parent.mkdir(parents=True, exist_ok=True)
        p.write_bytes(data)
    (root / "design.json").write_bytes(design.to_json())
    return root


# ----------------------------------------------------------------------------- entry point

def verify(directory: Path, *, target: str = "host", progress: Progress = SILENT,
           fuzz_steps: int = FUZZ_STEPS, seed: int = 20240, qemu_timeout: float = 120.0,
           checks: Sequence[str] | None = None, workdir: Path | None = None,
           require_all: bool = False) -> VerifyReport:
    """Verify a rendered design directory on ``target`` (``"host"`` or ``"cortex-m4"``).

    Parameters
    ----------
    directory : Path
        A rendered ``generated/<name>/`` (``design.json``, ``c/``, ``vectors/``).
    target : str
        ``"host"``: gcc/clang C99 + C++, vectors in double and single, ASan+UBSan fuzz,
        valgrind, ``nm``, CMake, the ``-ffast-math`` library. ``"cortex-m4"``: cross-build,
        qemu mps2-an386 run (IEEE and fast-math), size, stack.
    progress : Progress
        Reporter for the running step.
    fuzz_steps : int
        Fuzzed ``step`` calls per sanitizer build (default 10^5).
    seed : int
        Seed of the fuzz driver's generator (runs are deterministic).
    qemu_timeout : float
        Seconds before a qemu run counts as hung.
    checks : sequence of str, optional
        Host only: run just these groups of :data:`HOST_CHECKS` (default: all). ``nm`` implies
        ``compile``.
    workdir : Path, optional
        Keep the builds there (for inspection) instead of a temporary directory.
    require_all : bool
        Every tool of the target must exist (a missing one raises ToolchainError). Default:
        only the core tools (host: gcc); a step whose tool is missing is SKIPPED, naming the
        Debian package.

    Returns
    -------
    VerifyReport
        ``ok`` is true when every step passed; ``lines()`` gives the table.

    Raises
    ------
    ToolchainError
        A core tool of the target is missing, or any tool with ``require_all`` (names the
        tool and its apt package).
    InputError
        ``directory`` is not a rendered design.
    """
    directory = Path(directory)
    check_toolchain(target, require_all)
    tgt = _target(target)
    enabled = _enabled_groups(tgt, checks)
    design = load_design(directory)
    committed = tgt.open(directory.resolve(), design.name)
    plan = tuple(tgt.checks())
    options = RunOptions(fuzz_steps, seed, qemu_timeout, enabled, render_into=render_into,
                         rounding_gamma=rounding_gamma)
    with progress.task(f"verify {design.name} ({target})", total=len(plan)) as task:
        steps = _Steps(task, enabled, tgt)
        with tempfile.TemporaryDirectory(prefix="ismpc-verify-") as tmp:
            work = Path(workdir) if workdir is not None else Path(tmp)
            work.mkdir(parents=True, exist_ok=True)
            state = tgt.state(design, committed, work.resolve(), options)
            for check in plan:
                steps.check(check, state)
    return VerifyReport(design.name, target, str(directory), tuple(steps.rows),
                        **state.report_fields())


def _enabled_groups(tgt: Target, checks: Sequence[str] | None) -> frozenset[str] | None:
    """The selected check groups with the ones they imply (None: every group)."""
    if checks is None or not tgt.groups:
        return None
    unknown = sorted(set(checks) - set(tgt.groups))
    if unknown:
        raise InputError(f"unknown check {unknown[0]!r}, expected some of "
                         f"{', '.join(tgt.groups)}", field="checks")
    implied = {g for c in checks for g in tgt.implied.get(c, ())}
    return frozenset(checks) | frozenset(implied)


__all__ = ["VerifyReport", "VerifyStep", "verify", "check_toolchain", "require_tool",
           "missing_tools", "render_into", "rounding_gamma", "TARGETS", "APT_PACKAGES",
           # the C backend's, re-exported (see the imports)
           "StackUse", "Rendering", "header_precision", "exported_symbols", "foreign_symbols",
           "header_flags", "header_names", "parse_stack_usage", "parse_call_graph",
           "worst_stack", "parse_disassembly", "image_stack", "size_of", "fuzz_config",
           "templates_dir", "loosened", "STRICT_C", "STRICT_CXX", "OPT_LEVELS", "M4_FLAGS",
           "FASTMATH", "FASTMATH_ROUNDINGS", "UNIT_ROUNDOFF", "FUZZ_STEPS", "fastmath_rounding",
           "misra_deviations", "misra_findings", "misra_verdict", "MISRA_CPPCHECK",
           "HOST_CHECKS", "HOST_TOOLS", "M4_TOOLS"]
