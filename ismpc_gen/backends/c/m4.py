"""Cortex-M4 checks of the C backend: cross-builds run under qemu mps2-an386, the library's
size and worst stack, and a firmware project built through CMake.

Each check is a :class:`~ismpc_gen.backends.base.Check`; :data:`CHECKS` is their order.
"""

from __future__ import annotations

import shutil
from collections.abc import Sequence
from dataclasses import dataclass, field, replace
from functools import partial
from pathlib import Path

from ...errors import ToolchainError
from .. import process
from ..base import Check, PrecisionPair, RunOptions
from . import toolchain as tc

CC = "arm-none-eabi-gcc"
QEMU = ("qemu-system-arm", "-M", "mps2-an386")


def require_newlib() -> None:
    """Raise :class:`ToolchainError` unless newlib with semihosting (rdimon.specs) exists."""
    spec = process.run([CC, *tc.M4_FLAGS, "-print-file-name=rdimon.specs"],
                       timeout=30).stdout.strip()
    if not spec or not Path(spec).is_file():
        raise ToolchainError("arm-none-eabi newlib with semihosting (rdimon.specs) is not "
                             "installed", field="verify",
                             hint="Consider `apt-get install libnewlib-arm-none-eabi`")


@dataclass
class M4State(PrecisionPair):
    """The single and double renderings (one is the committed one) and the figures the
    single-precision build measured."""

    design: object
    committed: tc.Rendering
    work: Path
    options: RunOptions
    figures: dict = field(default_factory=dict)
    single: list[tc.Rendering] = field(default_factory=list)
    double: list[tc.Rendering] = field(default_factory=list)

    def __post_init__(self) -> None:
        (self.single if self.committed.precision == "single" else self.double).append(
            self.committed)

    @property
    def fw(self) -> Path:
        return tc.templates_dir() / "firmware"

    def report_fields(self) -> dict:
        lib = self.figures.get("lib", (None, None, None))
        elf = self.figures.get("elf", (None, None, None))
        return {"text": lib[0], "data": lib[1], "bss": lib[2], "elf_text": elf[0],
                "elf_data": elf[1], "elf_bss": elf[2],
                "stack": tuple(self.figures.get("stack", ()))}


def render_other(st: M4State) -> tuple[bool, str]:
    """The precision the committed rendering is not, into a scratch directory."""
    p = st.other_precision
    (st.single if p == "single" else st.double).append(
        tc.render_other(st.options, st.design, st.work / p, p))
    return True, f"render.render(design, precision={p!r}) into a scratch directory"


# ----------------------------------------------------------------------------- builds

def _library(st: M4State, r: tc.Rendering, bdir: Path, extra: Sequence[str],
             with_figures: bool) -> tuple[Path, str | None]:
    """The library object under the strict flags (``-fstack-usage`` when measuring)."""
    lib = bdir / f"{r.prefix}.o"
    flags = [*tc.M4_FLAGS, *tc.STRICT_C, "-O2", *extra, "-ffunction-sections", "-fdata-sections"]
    if with_figures:
        flags += ["-fstack-usage", "-fcallgraph-info=su"]
    res = tc.build(CC, flags, [r.source], lib, link=False, includes=r.includes)
    if res.returncode != 0:
        return lib, process.failure(res, f"{CC} {' '.join([*tc.M4_FLAGS, *extra])} (strict) on "
                                    f"{r.source.name}")
    return lib, None


def _kept_symbols(st: M4State, r: tc.Rendering, lib: Path) -> list[str]:
    """Link every public function, so that the image's stack covers them all."""
    syms = process.run(["arm-none-eabi-nm", "-g", "--defined-only", "-P", str(lib)], timeout=60)
    nm_rows = [ln.split() for ln in syms.stdout.splitlines()]
    exported = sorted(w[0] for w in nm_rows if len(w) >= 2 and w[1] in "TtWw")
    st.figures["m4_symbols"] = exported
    st.figures["m4_foreign"] = tc.foreign_symbols(
        tc.exported_symbols(lib, "arm-none-eabi-nm"), r.prefix)
    return [f"-Wl,--undefined={name}" for name in exported]


def _link(st: M4State, r: tc.Rendering, lib: Path, elf: Path, keep: list[str]) -> process.Result:
    """The test image: startup file, linker script, newlib nano + rdimon."""
    fw = st.fw
    return process.run([CC, *tc.M4_FLAGS, "-std=c99", "-O2", "-ffunction-sections",
                        "-fdata-sections", *r.includes, "--specs=nano.specs",
                        "--specs=rdimon.specs", "-nostartfiles", "-u", "_printf_float", *keep,
                        "-T", str(fw / "mps2_an386.ld"), "-Wl,--gc-sections",
                        str(fw / "startup_mps2_an386.c"), str(r.test_program), str(lib), "-lm",
                        "-o", str(elf)], cwd=elf.parent)


def _measure(st: M4State, r: tc.Rendering, bdir: Path, lib: Path, elf: Path) -> None:
    """Sizes, and the worst stack from ``-fstack-usage`` and from the image's disassembly."""
    st.figures["lib"] = tc.size_of(lib)
    st.figures["elf"] = tc.size_of(elf)
    su = bdir / f"{r.prefix}.su"
    ci = bdir / f"{r.prefix}.ci"
    if not su.is_file():
        return
    frames = tc.parse_stack_usage(su.read_text(encoding="utf-8", errors="replace"))
    calls = tc.parse_call_graph(ci.read_text(encoding="utf-8", errors="replace")
                                ) if ci.is_file() else {}
    public = [f for f in frames if f.startswith(r.prefix + "_")]
    uses = tc.worst_stack(frames, calls, public)
    dis = process.run(["arm-none-eabi-objdump", "-d", "--no-show-raw-insn", str(elf)], timeout=120)
    if dis.returncode == 0:
        funcs = tc.parse_disassembly(dis.stdout)
        # functions the test program does not call are not linked (gc-sections)
        uses = tuple(
            replace(u, image_worst=w, image_chain=c, bounded=u.bounded and b)
            if u.function in funcs else u
            for u in uses for (w, c, b) in [tc.image_stack(funcs, u.function)])
        st.figures["frames_disasm"] = {f: funcs[f][0] for f in public if f in funcs}
    st.figures["frames_su"] = {f: frames[f][0] for f in public}
    st.figures["stack"] = uses


def _qemu(st: M4State, elf: Path) -> tuple[bool, str]:
    timeout = st.options.qemu_timeout
    res = process.run([*QEMU, "-cpu", "cortex-m4", "-semihosting", "-nographic", "-monitor",
                       "none", "-serial", "none", "-kernel", str(elf)], cwd=elf.parent,
                 timeout=timeout)
    if res.timed_out:
        return False, f"qemu: no exit within {timeout:g} s\n{process.tail(res.stdout, 4)}"
    if res.returncode != 0:
        note = " (fault handler)" if res.returncode == 126 else ""
        return False, process.failure(res, f"test image under qemu mps2-an386{note}")
    return True, process.tail(res.stdout, 2) or "semihosting exit status 0"


def build_and_run(st: M4State, r: tc.Rendering, tag: str, with_figures: bool,
                  extra: Sequence[str] = ()) -> tuple[bool, str]:
    """Cross-build the library and the test image, measure (``with_figures``), run in qemu."""
    bdir = st.work / f"m4.{tag}"
    bdir.mkdir(exist_ok=True)
    lib, failure = _library(st, r, bdir, extra, with_figures)
    if failure is not None:
        return False, failure
    elf = bdir / "test.elf"
    keep = _kept_symbols(st, r, lib) if with_figures else []
    res = _link(st, r, lib, elf, keep)
    if res.returncode != 0:
        return False, process.failure(res, "link of the test image (newlib nano + rdimon)")
    if with_figures:
        _measure(st, r, bdir, lib, elf)
    return _qemu(st, elf)


def vectors_single(st: M4State) -> tuple[bool, str]:
    return build_and_run(st, st.single[0], "single", True)


def vectors_double(st: M4State) -> tuple[bool, str]:
    return build_and_run(st, st.double[0], "double", False)


def fastmath_single(st: M4State) -> tuple[bool, str]:
    rounding = tc.fastmath_rounding("single", st.design.n, st.design.m,
                                    st.options.rounding_gamma)
    loose = tc.loosened(st.single[0], st.work / "m4.fastmath.tree", rounding=rounding)
    return build_and_run(st, loose, "fastmath", False, ("-ffast-math",))


# ----------------------------------------------------------------------------- cmake

def _firmware_project(r: tc.Rendering, fw: Path, src: Path) -> None:
    src.mkdir(parents=True, exist_ok=True)
    (src / "CMakeLists.txt").write_text(
        "cmake_minimum_required(VERSION 3.13)\n"
        "project(ismpc_firmware C)\n"
        f"add_subdirectory(\"{(r.root / 'c').as_posix()}\" ismpc)\n"
        f"add_executable(firmware.elf \"{(fw / 'startup_mps2_an386.c').as_posix()}\"\n"
        f"  \"{r.test_program.as_posix()}\")\n"
        f"target_include_directories(firmware.elf PRIVATE \"{(r.root / 'vectors').as_posix()}\")\n"
        f"target_link_libraries(firmware.elf PRIVATE {r.prefix})\n"
        "target_link_options(firmware.elf PRIVATE --specs=nano.specs --specs=rdimon.specs\n"
        f"  -nostartfiles -u _printf_float -T \"{(fw / 'mps2_an386.ld').as_posix()}\")\n",
        encoding="utf-8")


def cmake_firmware(st: M4State) -> tuple[bool, str]:
    """A firmware project cross-built by CMake (arm-none-eabi, ``CMAKE_SYSTEM_NAME=Generic``)
    that ``add_subdirectory``-s ``c/``, links the test program against the library target
    with only its own startup file, linker script and flags, and runs it under qemu."""
    r, work = st.single[0], st.work / "cmake-m4"
    src, build = work / "src", work / "build"
    _firmware_project(r, st.fw, src)
    res = process.run(["cmake", "-S", str(src), "-B", str(build), "-DCMAKE_SYSTEM_NAME=Generic",
                       "-DCMAKE_SYSTEM_PROCESSOR=arm", f"-DCMAKE_C_COMPILER={CC}",
                       "-DCMAKE_TRY_COMPILE_TARGET_TYPE=STATIC_LIBRARY", "-DCMAKE_BUILD_TYPE=",
                       f"-DCMAKE_C_FLAGS={' '.join(tc.M4_FLAGS)} -O2"], cwd=work, timeout=300)
    if res.returncode != 0:
        return False, process.failure(res, "cmake configure (arm-none-eabi, Generic)")
    res = process.run(["cmake", "--build", str(build)], cwd=work, timeout=300)
    if res.returncode != 0:
        hint = ""
        if "undefined reference to `sqrt" in res.stdout + res.stderr:
            hint = (" (libm is not linked: find_library(m) finds nothing in a cross build; "
                    "consider target_link_libraries(<lib> PUBLIC m) on non-MSVC toolchains)")
        return False, process.failure(res, f"cmake build of a firmware image{hint}")
    res = process.run([*QEMU, "-semihosting", "-nographic", "-monitor", "none", "-serial", "none",
                       "-kernel", str(build / "firmware.elf")], cwd=work,
                 timeout=st.options.qemu_timeout)
    if res.returncode != 0:
        return False, process.failure(res, "firmware image built through CMake, under qemu")
    return True, (f"add_subdirectory(c) in a cross CMake build links and runs under qemu: "
                  f"{process.tail(res.stdout, 1)}")


# ----------------------------------------------------------------------------- figures

def nm_prefix(st: M4State) -> tuple[bool, str]:
    bad, prefix = st.figures["m4_foreign"], st.single[0].prefix
    if bad:
        return False, f"exported symbols without the prefix {prefix}_: {', '.join(bad)}"
    return True, (f"every exported symbol starts with {prefix}_ "
                  f"({len(st.figures['m4_symbols'])} symbols)")


def size_and_stack(st: M4State) -> tuple[bool, str]:
    """The library's sections and worst stack; bounded only if every frame is."""
    t, d, b = st.figures["lib"]
    stack = st.figures.get("stack", ())
    worst = max(stack, key=lambda s: s.worst) if stack else None
    detail = f".text {t} B, .data {d} B, .bss {b} B (library object)"
    if worst is not None:
        detail += f"; worst stack {worst.worst} B in {' -> '.join(worst.chain)}"
        if worst.image_worst is not None:
            detail += (f", {worst.image_worst} B with libc/libm "
                       f"({' -> '.join(worst.image_chain)})")
    bounded = bool(stack) and all(s.bounded for s in stack)
    su, dis = st.figures.get("frames_su", {}), st.figures.get("frames_disasm")
    odd = sorted(f for f, b in su.items() if f in (dis or {}) and dis[f] != b)
    if odd:
        bounded = False
        detail += ("; -fstack-usage and the disassembly disagree on a frame: "
                   + ", ".join(f"{f} {su[f]} vs {dis[f]} B" for f in odd))
    if not stack:
        detail += "; no -fstack-usage data for the public functions"
    elif not bounded:
        detail += "; a frame is dynamic or recursive: the worst stack is not bounded"
    return bounded, detail


def summary_lines(report) -> list[str]:
    """The figures below the table of a ``verify`` report: the library's and the test image's
    sections and the worst stack of each public function.

    Parameters
    ----------
    report : VerifyReport
        The report (:class:`ismpc_gen.verify.VerifyReport`): its ``text``..., ``elf_text``...
        and ``stack`` fields (:meth:`M4State.report_fields`).

    Returns
    -------
    list of str
        One line per figure present (none for a report without them).
    """
    out = []
    if report.text is not None:
        out.append(f"  library size (cortex-m4, single): .text {report.text} B, "
                   f".data {report.data} B, .bss {report.bss} B")
    if report.elf_text is not None:
        out.append(f"  test image size: .text {report.elf_text} B, .data {report.elf_data} B, "
                   f".bss {report.elf_bss} B")
    for su in report.stack:
        text = f"  stack {su.function}: {su.worst} B in the library ({' -> '.join(su.chain)})"
        if su.image_worst is not None:
            text += f"; {su.image_worst} B with libc/libm ({' -> '.join(su.image_chain)})"
        elif su.external:
            text += f" + {', '.join(su.external)} (not counted)"
        out.append(text + ("" if su.bounded else " [NOT BOUNDED: dynamic or recursive]"))
    return out


def has_single(st: M4State) -> bool:
    return bool(st.single)


def has_double(st: M4State) -> bool:
    return bool(st.double)


def has_cmake(st: M4State) -> bool:
    return bool(st.single) and bool(shutil.which("cmake")) and (
        st.single[0].root / "c" / "CMakeLists.txt").is_file()


def _has_figure(key: str, st: M4State) -> bool:
    return key in st.figures


# ----------------------------------------------------------------------------- the plan

_NO_SINGLE = "the single-precision rendering failed"
CHECKS: tuple[Check, ...] = (
    Check("render {other}", render_other),
    Check("cortex-m4 vectors single (qemu)", vectors_single, tools=(CC, "qemu-system-arm"),
          requires=has_single, skip_reason=_NO_SINGLE),
    Check("cortex-m4 vectors double (qemu, soft double)", vectors_double,
          tools=(CC, "qemu-system-arm"), requires=has_double,
          skip_reason="the double-precision rendering failed"),
    Check("cortex-m4 fast-math single (qemu)", fastmath_single, tools=(CC, "qemu-system-arm"),
          requires=has_single, skip_reason=_NO_SINGLE),
    Check("cortex-m4 cmake add_subdirectory", cmake_firmware, tools=("cmake", CC),
          requires=has_cmake),
    Check("cortex-m4 nm prefix", nm_prefix, tools=("arm-none-eabi-nm",),
          requires=partial(_has_figure, "m4_foreign")),
    Check("cortex-m4 size and stack", size_and_stack,
          tools=("arm-none-eabi-size", "arm-none-eabi-objdump"),
          requires=partial(_has_figure, "lib")),
)
