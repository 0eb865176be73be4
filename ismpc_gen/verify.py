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
"""

from __future__ import annotations

import os
import re
import shutil
import subprocess
import tempfile
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, replace
from pathlib import Path

from .backends import registry
from .backends.base import Check, RunOptions, Target, symbol_prefix, template_root
from .design import Design
from .design import load as load_design
from .errors import InputError, IsmpcError, ToolchainError
from .progress import SILENT, Progress

#: Strict C flags every generated C file must compile under (issue 4, DEVELOPERS.md).
STRICT_C = ("-std=c99", "-pedantic", "-Wall", "-Wextra", "-Werror", "-Wconversion", "-Wshadow",
            "-Wmissing-prototypes", "-Wdouble-promotion")
#: Optimisation levels the library is compiled at (host, C).
OPT_LEVELS = ("-O0", "-O2", "-O3", "-Os")
#: The same set for C++ (``-Wmissing-prototypes`` is C-only in g++: ``-Wmissing-declarations``).
STRICT_CXX = ("-x", "c++", "-std=c++11", "-pedantic", "-Wall", "-Wextra", "-Werror",
              "-Wconversion", "-Wshadow", "-Wmissing-declarations", "-Wdouble-promotion")
#: Sanitizers for the fuzz run; ``float-cast-overflow`` is not part of gcc's ``undefined``.
SANITIZE = ("-fsanitize=address,undefined,float-cast-overflow", "-fno-sanitize-recover=all",
            "-fno-omit-frame-pointer", "-g", "-O1")
#: Cortex-M4F code generation (hard-float ABI, single-precision FPU).
M4_FLAGS = ("-mcpu=cortex-m4", "-mthumb", "-mfpu=fpv4-sp-d16", "-mfloat-abi=hard")
#: Flags of the fast-math library build (common in Cortex-M firmware): ``-ffinite-math-only``
#: lets compilers fold ``isfinite()`` away, so the generated code tests the bit pattern.
FASTMATH = ("-O2", "-ffast-math")
#: Unit roundoff of each precision (IEEE 754 binary64, binary32, round to nearest).
UNIT_ROUNDOFF = {"double": 2.0 ** -53, "single": 2.0 ** -24}
#: Roundings counted per chain: the fast-math library's and the reference's.
FASTMATH_ROUNDINGS = 2
#: MISRA C:2012 through cppcheck's addon (C99); findings are ``misra-c2012-<rule>``.
MISRA_CPPCHECK = ("--addon=misra", "--std=c99", "--enable=style", "-q",
                  "--template={file}:{line}:{id}")
#: Fuzzed ``step`` calls per precision (the issue asks for at least 10^5).
FUZZ_STEPS = 100_000
#: Verification targets of every registered backend (``--target``), in registry order.
TARGETS = registry.LiveTuple(registry.target_names)
#: Groups of host checks, for ``verify(..., checks=...)``; ``nm`` implies ``compile``.
HOST_CHECKS = registry.target("host").groups


def fastmath_rounding(precision: str, n: int, m: int) -> float:
    """The coefficient of the vectors' rounding scale in a fast-math replay:
    ``FASTMATH_ROUNDINGS * gamma_k`` with ``k =`` :func:`ismpc_gen.reference.chain_length`
    (see the module docstring)."""
    from .reference import rounding_gamma

    return FASTMATH_ROUNDINGS * rounding_gamma(n, m, UNIT_ROUNDOFF[precision])


#: tool -> Debian package that provides it (for the ToolchainError hint).
APT_PACKAGES = {tool: pkg for t in registry.targets() for tool, pkg in t.packages.items()}
HOST_TOOLS = registry.target("host").tools
M4_TOOLS = registry.target("cortex-m4").tools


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
class StackUse:
    """Worst stack use of one entry point of the library (``-fstack-usage`` + call graph)."""

    function: str
    frame: int                 # bytes of the function's own frame
    worst: int                 # bytes along the deepest call chain inside the library
    chain: tuple[str, ...]     # that chain, entry first
    external: tuple[str, ...]  # callees outside the library (libm...), not in ``worst``
    bounded: bool              # every frame on the chain is static or bounded
    image_worst: int | None = None        # deepest chain in the linked image, libm included
    image_chain: tuple[str, ...] = ()     # (from the disassembly, see :func:`image_stack`)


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
        if self.text is not None:
            out.append(f"  library size (cortex-m4, single): .text {self.text} B, "
                       f".data {self.data} B, .bss {self.bss} B")
        if self.elf_text is not None:
            out.append(f"  test image size: .text {self.elf_text} B, .data {self.elf_data} B, "
                       f".bss {self.elf_bss} B")
        for su in self.stack:
            text = f"  stack {su.function}: {su.worst} B in the library ({' -> '.join(su.chain)})"
            if su.image_worst is not None:
                text += f"; {su.image_worst} B with libc/libm ({' -> '.join(su.image_chain)})"
            elif su.external:
                text += f" + {', '.join(su.external)} (not counted)"
            out.append(text + ("" if su.bounded else " [NOT BOUNDED: dynamic or recursive]"))
        return out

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

def templates_dir() -> Path:
    """The ``templates/`` folder (:func:`ismpc_gen.backends.base.template_root`), checked to
    hold the verification harness."""
    root = template_root()
    if (root / "verify").is_dir():
        return root
    raise ToolchainError("cannot find the verification templates (templates/verify)",
                         hint="Consider reinstalling ismpc-gen")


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


@dataclass(frozen=True)
class _Result:
    returncode: int
    stdout: str
    stderr: str
    timed_out: bool = False


def _run(cmd: Sequence[str], *, cwd: Path | None = None, timeout: float = 300,
         env: dict | None = None) -> _Result:
    try:
        proc = subprocess.run(list(cmd), cwd=cwd, capture_output=True, text=True,
                              errors="replace", timeout=timeout,
                              env=None if env is None else {**os.environ, **env})
    except subprocess.TimeoutExpired as exc:
        def _s(v):
            return v.decode(errors="replace") if isinstance(v, bytes) else (v or "")
        return _Result(-1, _s(exc.stdout), _s(exc.stderr), timed_out=True)
    except FileNotFoundError:
        raise ToolchainError(f"`{cmd[0]}` is not installed", field="verify",
                             hint=f"Consider `apt-get install {APT_PACKAGES.get(cmd[0], cmd[0])}`"
                             ) from None
    return _Result(proc.returncode, proc.stdout, proc.stderr)


def _tail(text: str, lines: int = 12) -> str:
    rows = [r for r in text.strip().splitlines() if r.strip()]
    if len(rows) > lines:
        rows = [f"... ({len(rows) - lines} more lines)"] + rows[-lines:]
    return "\n".join(rows)


def _head(text: str, lines: int = 8) -> str:
    rows = [r for r in text.strip().splitlines() if r.strip()]
    if len(rows) > lines + 1:
        rows = rows[:lines] + [f"... ({len(rows) - lines - 1} more lines)", rows[-1]]
    return "\n".join(rows)


def _failure(res: _Result, what: str, *, head: bool = False) -> str:
    text = res.stdout + res.stderr if head else res.stderr + res.stdout
    body = _head(text) if head else _tail(text)
    if res.timed_out:
        return f"{what}: timed out\n{body}"
    return f"{what}: exit status {res.returncode}\n{body}"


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
                    self.skip_missing(check.if_failed[0].format(
                        this=getattr(state, "this", ""),
                        other=getattr(state, "other_precision", "")), missing)
                return
        ok = self.run(name, lambda: check.run(state))
        if not ok and check.if_failed is not None:
            failed_name, reason = check.if_failed
            self.skip(failed_name.format(this=getattr(state, "this", ""),
                                         other=getattr(state, "other_precision", "")), reason)


@dataclass(frozen=True)
class Rendering:
    """Paths of one rendering of a design (``c/``, ``vectors/`` files) and its names."""

    root: Path
    name: str
    precision: str

    @property
    def prefix(self) -> str:
        return symbol_prefix(self.name)

    @property
    def macro(self) -> str:
        return self.prefix.upper()

    @property
    def header(self) -> Path:
        return self.root / "c" / f"{self.prefix}.h"

    @property
    def source(self) -> Path:
        return self.root / "c" / f"{self.prefix}.c"

    @property
    def test_program(self) -> Path:
        return self.root / "c" / f"{self.prefix}_test.c"

    @property
    def includes(self) -> tuple[str, ...]:
        return ("-I", str(self.root / "c"), "-I", str(self.root / "vectors"))

    def missing(self) -> list[str]:
        need = [self.header, self.source, self.test_program]
        return [str(p.relative_to(self.root)) for p in need if not p.is_file()]


def _rendering(directory: Path, design: Design, precision: str) -> Rendering:
    r = Rendering(directory, design.name, precision)
    missing = r.missing()
    if missing:
        raise InputError(f"{directory} is not a rendered design: missing {', '.join(missing)}",
                         field="verify",
                         hint=f"Consider `ismpc-gen render {directory / 'design.json'} "
                              f"-o {directory}`")
    return r


def render_into(design: Design, root: Path, precision: str) -> Rendering:
    """Render ``design`` in ``precision`` into ``root`` (a scratch directory)."""
    from . import render  # render is an earlier stage: the import is allowed, kept lazy

    files = render.render(design, precision=precision)
    for rel, data in sorted(files.items()):
        p = root / rel
        p.parent.mkdir(parents=True, exist_ok=True)
        p.write_bytes(data)
    (root / "design.json").write_bytes(design.to_json())
    return _rendering(root, design, precision)


def loosened(r: Rendering, root: Path, tolerance: float | None = None, *,
             rounding: float | None = None) -> Rendering:
    """Copy ``r``'s ``c/`` and ``vectors/`` into ``root`` with the vectors' relative tolerance
    (``<PREFIX>_VEC_TOLERANCE``) set to ``tolerance`` and/or the coefficient of their rounding
    scales (``<PREFIX>_VEC_ROUNDING``) set to ``rounding`` (:func:`fastmath_rounding`); for
    replays that may differ from the reference in the last bits (fast-math). Everything else
    is byte for byte the same; ``root == r.root`` edits the header in place."""
    if Path(root).resolve() != Path(r.root).resolve():
        for sub in ("c", "vectors"):
            if (root / sub).exists():
                shutil.rmtree(root / sub)
            shutil.copytree(r.root / sub, root / sub)
    vec = root / "vectors" / f"{r.prefix}_vectors.h"
    text = vec.read_text(encoding="utf-8")
    for macro, value in (("VEC_TOLERANCE", tolerance), ("VEC_ROUNDING", rounding)):
        if value is None:
            continue
        lit = repr(float(value)) + ("f" if r.precision == "single" else "")
        text, count = re.subn(rf"^(#define {re.escape(r.macro)}_{macro} )\S+",
                              lambda m, lit=lit: m[1] + lit, text, count=1, flags=re.M)
        if count != 1:
            raise InputError(f"{vec.name} defines no {r.macro}_{macro}", field="verify",
                             hint="Consider re-rendering the design with `ismpc-gen render`")
    vec.write_text(text, encoding="utf-8")
    return Rendering(root, r.name, r.precision)


def header_precision(r: Rendering) -> str:
    """``"single"`` when the header's ``<prefix>_real`` is ``float``, else ``"double"``."""
    text = r.header.read_text(encoding="utf-8", errors="replace")
    m = re.search(rf"typedef\s+(float|double)\s+{re.escape(r.prefix)}_real\s*;", text)
    return "single" if m and m[1] == "float" else "double"


def header_flags(header: Path, macro: str) -> dict[str, int]:
    """Status flags declared in the generated header: ``{"NONFINITE": 2, ...}`` (``#define
    <MACRO>_<FLAG> <bit> /* status flag */``, or the enum of older renderings)."""
    text = header.read_text(encoding="utf-8", errors="replace")
    pat = re.compile(rf"\b{re.escape(macro)}_([A-Z_]+)\s*=\s*(\d+)")
    found = {k: int(v) for k, v in pat.findall(text)}
    pat = re.compile(rf"^#define\s+{re.escape(macro)}_([A-Z_]+)\s+(\d+)\s*/\*\s*status flag",
                     re.M)
    found.update({k: int(v) for k, v in pat.findall(text)})
    return found


_DEVIATION_ROW = re.compile(r"^\s*\*\s+(\d+\.\d+)\s+Advisory\s+(\d+)\s", re.M)


def misra_deviations(header_text: str) -> dict[str, int]:
    """The Advisory deviation table of a generated header: ``{rule: count}``."""
    return {rule: int(count) for rule, count in _DEVIATION_ROW.findall(header_text)}


def misra_findings(output: str) -> dict[str, list[str]]:
    """``cppcheck --addon=misra`` output (:data:`MISRA_CPPCHECK` template) -> ``{rule:
    ["file:line", ...]}``."""
    found: dict[str, list[str]] = {}
    for line in output.splitlines():
        m = re.match(r"^(.*):(\d+):misra-c2012-(\d+\.\d+)\s*$", line.strip())
        if m:
            found.setdefault(m[3], []).append(f"{Path(m[1]).name}:{m[2]}")
    return found


def misra_verdict(found: dict[str, list[str]], declared: dict[str, int]) -> tuple[bool, str]:
    """Compare the findings with the declared deviations: any rule outside the table, or a
    deviated rule found more often than declared, fails; no finding at all while some are
    declared means cppcheck did not analyse the file (e.g. an ``#error`` branch), and fails."""
    bad = [f"rule {rule} (not a listed deviation): {', '.join(where[:6])}"
           + (f" (+{len(where) - 6})" if len(where) > 6 else "")
           for rule, where in sorted(found.items()) if rule not in declared]
    bad += [f"rule {rule}: {len(found[rule])} findings, {declared[rule]} declared: "
            f"{', '.join(found[rule][:6])}"
            for rule in sorted(declared) if len(found.get(rule, ())) > declared[rule]]
    if not found and any(declared.values()):
        bad.append("no finding at all, while the header declares deviations: cppcheck did "
                   "not analyse the file")
    table = ", ".join(f"{rule} x{len(found.get(rule, ()))}/{declared[rule]}"
                      for rule in sorted(declared, key=lambda r: tuple(map(int, r.split(".")))))
    if bad:
        return False, "MISRA C:2012 findings outside the deviations:\n" + "\n".join(bad)
    return True, (f"0 findings outside the Advisory deviations ({table} "
                  "found/declared); no Mandatory or Required finding")


def exported_symbols(obj: Path, nm: str = "nm") -> list[str]:
    """Global symbols an object file defines (``nm -g --defined-only``), sorted."""
    res = _run([nm, "-g", "--defined-only", "-P", str(obj)], timeout=60)
    if res.returncode != 0:
        raise ToolchainError(f"nm failed on {obj.name}: {_tail(res.stderr, 3)}", field="verify")
    names = set()
    for line in res.stdout.splitlines():
        parts = line.split()
        if len(parts) >= 2 and not parts[0].endswith(":"):
            names.add(parts[0])
    return sorted(names)


_DEFINE = re.compile(r"^\s*#\s*define\s+(\w+)", re.M)
_TYPEDEF_SIMPLE = re.compile(r"\btypedef\s+[^;{}]*?\b(\w+)\s*;")
_TYPEDEF_BRACED = re.compile(r"\}\s*(\w+)\s*;")
_ENUM_BODY = re.compile(r"\benum\s*\w*\s*\{([^}]*)\}", re.S)
_COMMENTS = re.compile(r"/\*.*?\*/|//[^\n]*", re.S)


def header_names(header_text: str) -> list[str]:
    """Names a generated header puts in the caller's namespace: macros, typedef names, enum
    constants (comments stripped), sorted."""
    text = _COMMENTS.sub(" ", header_text)
    names = set(_DEFINE.findall(text))
    names |= set(_TYPEDEF_SIMPLE.findall(text)) | set(_TYPEDEF_BRACED.findall(text))
    for body in _ENUM_BODY.findall(text):
        for item in body.split(","):
            m = re.match(r"\s*(\w+)", item)
            if m:
                names.add(m[1])
    return sorted(names)


def foreign_symbols(symbols: Sequence[str], prefix: str) -> list[str]:
    """Symbols that do not carry ``prefix`` (the rule: every export is ``<name>_ismpc_*``)."""
    return [s for s in symbols if not s.startswith(prefix + "_")]


# ----------------------------------------------------------------------------- stack usage

_SU_LINE = re.compile(r"^(?P<loc>.*):(?P<func>[^:\s]+)\s+(?P<bytes>\d+)\s+(?P<kind>\S+)\s*$")
_CI_NODE = re.compile(r'node:\s*\{\s*title:\s*"(?P<name>[^"]+)"\s*label:\s*"(?P<label>[^"]*)"')
_CI_EDGE = re.compile(r'edge:\s*\{\s*sourcename:\s*"(?P<src>[^"]+)"\s*'
                      r'targetname:\s*"(?P<dst>[^"]+)"')


def parse_stack_usage(su_text: str) -> dict[str, tuple[int, str]]:
    """``.su`` file -> ``{function: (bytes, "static"|"dynamic"|"dynamic,bounded")}``."""
    out: dict[str, tuple[int, str]] = {}
    for line in su_text.splitlines():
        m = _SU_LINE.match(line.strip())
        if m:
            out[m["func"]] = (int(m["bytes"]), m["kind"])
    return out


def parse_call_graph(ci_text: str) -> dict[str, tuple[str, ...]]:
    """``-fcallgraph-info`` (VCG) -> ``{caller: sorted callees}`` (names as in ``.su``)."""
    def bare(title: str) -> str:
        return title.rsplit(":", 1)[-1]     # static functions are titled "file.c:name"

    edges: dict[str, set[str]] = {}
    for m in _CI_NODE.finditer(ci_text):
        edges.setdefault(bare(m["name"]), set())
    for m in _CI_EDGE.finditer(ci_text):
        edges.setdefault(bare(m["src"]), set()).add(bare(m["dst"]))
    return {k: tuple(sorted(v)) for k, v in sorted(edges.items())}


def worst_stack(frames: dict[str, tuple[int, str]], calls: dict[str, tuple[str, ...]],
                entries: Sequence[str]) -> tuple[StackUse, ...]:
    """Worst stack per entry point: the deepest frame sum along the call graph.

    Callees without a frame (outside the library, e.g. ``sqrtf``) are listed in ``external``;
    a recursive chain is reported with the cycle cut (and ``bounded=False``).
    """
    def walk(fn: str, seen: tuple[str, ...]) -> tuple[int, tuple[str, ...], set[str], bool]:
        size, kind = frames[fn]
        best, chain, ext, bounded = -1, (), set(), kind in ("static", "dynamic,bounded")
        for callee in calls.get(fn, ()):
            if callee in seen:
                bounded = False
                continue
            if callee not in frames:
                ext.add(callee)
                continue
            w, c, e, b = walk(callee, seen + (callee,))
            ext |= e
            bounded = bounded and b
            if w > best:
                best, chain = w, c
        return size + max(best, 0), (fn,) + chain, ext, bounded

    out = []
    for fn in sorted(entries):
        if fn not in frames:
            continue
        w, chain, ext, bounded = walk(fn, (fn,))
        out.append(StackUse(fn, frames[fn][0], w, chain, tuple(sorted(ext)), bounded))
    return tuple(out)


_FN_HEAD = re.compile(r"^([0-9a-f]+) <([^>]+)>:$")
_INSN = re.compile(r"^\s*[0-9a-f]+:\s+(\S+)\s*(.*)$")
_REG_RANGE = re.compile(r"([rsd])(\d+)-[rsd]?(\d+)")


def _reg_bytes(reglist: str) -> int:
    """Bytes pushed by a register list such as ``{r4, r5, lr}`` or ``{d8-d9}``."""
    total = 0
    for item in reglist.strip("{} ").split(","):
        item = item.strip()
        if not item:
            continue
        m = _REG_RANGE.fullmatch(item)
        if m:
            count = int(m[3]) - int(m[2]) + 1
            total += count * (8 if m[1] == "d" else 4)
        else:
            total += 8 if item.startswith("d") else 4
    return total


def parse_disassembly(text: str) -> dict[str, tuple[int, tuple[str, ...], tuple[str, ...], bool]]:
    """``objdump -d`` of an Arm Thumb image -> per function ``(frame, calls, tail_calls,
    dynamic)``.

    ``frame`` sums the function's ``push``/``stmdb sp!``/``vpush`` register lists and
    ``sub sp, #N`` adjustments (every one, so a function with two prologue paths is
    over-estimated, never under-estimated); ``calls`` are ``bl``/``blx`` targets; ``tail_calls``
    are branches to another function's first instruction; ``dynamic`` flags an indirect call
    or a register-sized stack adjustment.
    """
    funcs: dict[str, list] = {}
    current = None
    for line in text.splitlines():
        head = _FN_HEAD.match(line.strip())
        if head:
            current = head[2]
            funcs[current] = [0, set(), set(), False]
            continue
        if current is None:
            continue
        ins = _INSN.match(line)
        if not ins:
            continue
        op, args = ins[1].lower(), ins[2].split("@")[0].strip()
        rec = funcs[current]
        if op in ("push", "push.w", "vpush") or (
                op.startswith(("stmdb", "stmfd", "vstmdb")) and args.startswith("sp!")):
            rec[0] += _reg_bytes(args[args.index("{"):] if "{" in args else "")
        elif op.startswith("sub") and re.match(r"^sp,\s*(sp,\s*)?#", args):
            rec[0] += int(re.search(r"#(\d+)", args)[1])
        elif op.startswith("sub") and re.match(r"^sp,\s*(sp,\s*)?r", args):
            rec[3] = True
        elif op.startswith("str") and re.search(r"\[sp, #-(\d+)\]!", args):
            rec[0] += int(re.search(r"\[sp, #-(\d+)\]!", args)[1])
        elif op in ("bl", "blx") and "<" in args:
            target = args[args.index("<") + 1:args.index(">")]
            if "+" not in target:
                rec[1].add(target)
        elif op in ("blx",) or (op == "bx" and args != "lr"):
            rec[3] = True
        elif op.split(".")[0] == "b" and "<" in args:
            target = args[args.index("<") + 1:args.index(">")]
            if "+" not in target and target != current:
                rec[2].add(target)
    return {k: (v[0], tuple(sorted(v[1])), tuple(sorted(v[2])), v[3])
            for k, v in sorted(funcs.items())}


def image_stack(funcs: dict[str, tuple[int, tuple[str, ...], tuple[str, ...], bool]],
                entry: str) -> tuple[int, tuple[str, ...], bool]:
    """Worst stack from ``entry`` through a linked image (see :func:`parse_disassembly`):
    ``(bytes, chain, bounded)``. A tail call reuses the caller's frame; recursion or an
    indirect call makes the figure unbounded (``bounded=False``, the cycle cut)."""
    memo: dict[str, tuple[int, tuple[str, ...], bool]] = {}

    def walk(fn: str, seen: frozenset[str]) -> tuple[int, tuple[str, ...], bool]:
        if fn in memo:
            return memo[fn]
        if fn not in funcs:
            return 0, (fn,), False
        frame, calls, tails, dynamic = funcs[fn]
        best, chain, bounded = frame, (fn,), not dynamic
        for callee, tail in [(c, False) for c in calls] + [(c, True) for c in tails]:
            if callee in seen:
                bounded = False
                continue
            w, c, b = walk(callee, seen | {callee})
            bounded = bounded and b
            total = w if tail else frame + w
            if total > best or (total == best and len(chain) == 1):
                best, chain = total, (fn,) + c
        memo[fn] = (best, chain, bounded)
        return memo[fn]

    return walk(entry, frozenset({entry}))


def size_of(obj: Path, tool: str = "arm-none-eabi-size") -> tuple[int, int, int]:
    """``(.text, .data, .bss)`` in bytes (Berkeley format of ``size``)."""
    res = _run([tool, "-B", str(obj)], timeout=60)
    if res.returncode != 0:
        raise ToolchainError(f"{tool} failed on {obj.name}: {_tail(res.stderr, 3)}",
                             field="verify")
    row = res.stdout.strip().splitlines()[-1].split()
    return int(row[0]), int(row[1]), int(row[2])


# ----------------------------------------------------------------------------- builders

def _compile(cc: str, flags: Sequence[str], sources: Sequence[Path], out: Path,
             *, link: bool, includes: Sequence[str] = (), libs: Sequence[str] = ()) -> _Result:
    cmd = [cc, *flags, *includes]
    if not link:
        cmd += ["-c"]
    cmd += [str(s) for s in sources] + ["-o", str(out)]
    if link:
        cmd += list(libs)
    return _run(cmd, cwd=out.parent, timeout=300)


def fuzz_config(design: Design, flags: dict[str, int], *, steps: int, seed: int,
                single: bool) -> str:
    """The ``fuzz_config.h`` the fuzz driver includes: box, slabs, flag values."""
    def arr(v) -> str:
        return ", ".join(repr(float(x)) for x in v)

    nonfinite = flags.get("NONFINITE", 2)
    dt_flag = flags.get("BAD_DT", nonfinite)
    mask = 0
    for v in flags.values():
        if v > 0 and (v & (v - 1)) == 0:
            mask |= v
    return (
        "/* written by ismpc_gen.verify for the fuzz driver; do not edit */\n"
        f"#define FUZZ_STEPS {int(steps)}L\n"
        f"#define FUZZ_SEED {int(seed)}ull\n"
        f"#define FUZZ_SINGLE {1 if single else 0}\n"
        f"#define FUZZ_NSLABS {len(design.slabs)}\n"
        f"#define FUZZ_SAMPLE_TIME {design.sample_time!r}\n"
        f"#define FUZZ_NONFINITE {nonfinite}\n"
        f"#define FUZZ_DT_FLAG {dt_flag}\n"
        f"#define FUZZ_BAD_DT {1 if 'BAD_DT' in flags else 0}\n"
        f"#define FUZZ_FLAG_MASK {mask}\n"
        f"static const double FUZZ_LO[{design.N}] = {{{arr(design.lower)}}};\n"
        f"static const double FUZZ_HI[{design.N}] = {{{arr(design.upper)}}};\n"
    )


def _harness_macros(r: Rendering) -> list[str]:
    return [f'-DFUZZ_HEADER="{r.prefix}.h"', f"-DFUZZ_P={r.prefix}_", f"-DFUZZ_U={r.macro}_"]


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
    committed = _rendering(directory.resolve(), design, "double")
    committed = replace(committed, precision=header_precision(committed))
    plan = tuple(tgt.checks())
    options = RunOptions(fuzz_steps, seed, qemu_timeout, enabled)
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


__all__ = ["VerifyReport", "VerifyStep", "StackUse", "verify", "check_toolchain",
           "require_tool", "exported_symbols", "foreign_symbols", "header_flags",
           "header_names", "parse_stack_usage", "parse_call_graph", "worst_stack",
           "parse_disassembly", "image_stack", "size_of", "render_into", "fuzz_config",
           "templates_dir", "loosened", "STRICT_C", "STRICT_CXX", "OPT_LEVELS", "M4_FLAGS",
           "FASTMATH", "FASTMATH_ROUNDINGS", "UNIT_ROUNDOFF", "fastmath_rounding",
           "missing_tools", "misra_deviations", "misra_findings", "misra_verdict",
           "MISRA_CPPCHECK", "HOST_CHECKS", "TARGETS"]
