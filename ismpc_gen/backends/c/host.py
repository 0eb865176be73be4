"""Host checks of the C backend: strict compiles, vector replays, sanitizers, valgrind, nm,
CMake and a ``-ffast-math`` library (see :mod:`ismpc_gen.verify` for what each one proves).

Each check is a :class:`~ismpc_gen.backends.base.Check`; :data:`CHECKS` is their order.
"""

from __future__ import annotations

import json
import re
import shutil
from dataclasses import dataclass, field
from functools import partial
from pathlib import Path

from .. import process
from ..base import Check, PrecisionPair, RunOptions
from . import misra
from . import toolchain as tc
from .targets import SANITIZER_RUNTIME

SAN_ENV = {"ASAN_OPTIONS": "detect_leaks=1:abort_on_error=0:halt_on_error=1",
           "UBSAN_OPTIONS": "print_stacktrace=1:halt_on_error=1"}


@dataclass
class HostState(PrecisionPair):
    """What the host checks share: the committed rendering, the other precision's rendering
    (once rendered), and the objects and programs built so far."""

    design: object
    committed: tc.Rendering
    work: Path
    options: RunOptions
    objs: dict[str, Path] = field(default_factory=dict)
    exes: dict[str, Path] = field(default_factory=dict)
    other: list[tc.Rendering] = field(default_factory=list)

    @property
    def tdir(self) -> Path:
        return tc.templates_dir() / "verify"

    def report_fields(self) -> dict:
        return {"fuzz_steps": self.options.fuzz_steps}


# ----------------------------------------------------------------------------- compile

def lib_c(st: HostState, cc: str) -> tuple[bool, str]:
    """The library under the strict C99 flags at every optimisation level."""
    # some warnings (maybe-uninitialized, array-bounds) only appear when optimising
    r = st.committed
    for opt in tc.OPT_LEVELS:
        out = st.work / f"lib.{cc}{opt}.o"
        res = tc.build(cc, [*tc.STRICT_C, opt], [r.source], out, link=False,
                       includes=r.includes)
        if res.returncode != 0:
            return False, process.failure(res, f"{cc} {opt} {' '.join(tc.STRICT_C)}")
    st.objs[cc] = st.work / f"lib.{cc}-O2.o"
    return True, (f"{r.source.name}: no warnings at {'/'.join(tc.OPT_LEVELS)} "
                  f"under {' '.join(tc.STRICT_C)}")


def lib_cxx(st: HostState, cxx: str) -> tuple[bool, str]:
    """The library as strict C++, and a C++ caller linked against the C object."""
    r = st.committed
    out = st.work / f"lib.{cxx}.o"
    res = tc.build(cxx, [*tc.STRICT_CXX, "-O2"], [r.source], out, link=False,
                   includes=r.includes)
    if res.returncode != 0:
        return False, process.failure(res, f"{cxx} -x c++ (strict)")
    st.objs[cxx] = out
    if "gcc" not in st.objs:
        return True, "library compiles as C++ (C++ link not checked: gcc build failed)"
    exe = st.work / f"cxx_consumer.{cxx}"
    res = process.run([cxx, "-std=c++11", "-Wall", "-Wextra", "-Werror", *tc.harness_macros(r),
                       *r.includes, str(st.tdir / "cxx_consumer.cpp"), str(st.objs["gcc"]),
                       "-o", str(exe), "-lm"], cwd=st.work)
    if res.returncode != 0:
        return False, process.failure(res, "C++ consumer linked against the C library "
                                      "(is the header wrapped in extern \"C\"?)")
    res = process.run([str(exe)], cwd=st.work, timeout=60)
    if res.returncode != 0:
        return False, process.failure(res, "C++ consumer")
    return True, "library compiles as C++; a C++ caller links against the C object"


# ----------------------------------------------------------------------------- vectors

def replay(st: HostState, cc: str, other: bool) -> tuple[bool, str]:
    """The test program of one rendering replaying its vectors."""
    r = st.other[0] if other else st.committed
    tag = r.precision
    exe = st.work / f"test.{tag}.{cc}"
    res = tc.build(cc, [*tc.STRICT_C, "-O2", "-g"], [r.source, r.test_program], exe,
                   link=True, includes=r.includes, libs=["-lm"])
    if res.returncode != 0:
        return False, process.failure(res, f"{cc} build of {r.test_program.name} (strict flags)")
    res = process.run([str(exe)], cwd=st.work, timeout=300)
    st.exes[f"{tag}.{cc}"] = exe
    if res.returncode != 0:
        return False, process.failure(res, f"{r.test_program.name} ({r.precision}) reported "
                                      "mismatches")
    return True, process.tail(res.stdout, 2) or "exit status 0"


def render_other(st: HostState) -> tuple[bool, str]:
    """The other precision, rendered from design.json into the work directory."""
    p = st.other_precision
    st.other.append(tc.render_other(st.options, st.design, st.work / p, p))
    return True, f"render.render(design, precision={p!r}) into a scratch directory"


def wants_other(st: HostState) -> bool:
    """The other rendering is needed by the vectors, sanitize or fastmath groups."""
    return any(st.options.want(g) for g in ("vectors", "sanitize", "fastmath"))


def has_other(st: HostState) -> bool:
    return bool(st.other)


# ----------------------------------------------------------------------------- sanitizers

def _write_fuzz_config(st: HostState, r: tc.Rendering, fdir: Path) -> None:
    (fdir / "fuzz_config.h").write_text(tc.fuzz_config(
        st.design, tc.header_flags(r.header, r.macro), steps=st.options.fuzz_steps,
        seed=st.options.seed, single=r.precision == "single"), encoding="utf-8")


def fuzz(st: HostState, cc: str, other: bool) -> tuple[bool, str]:
    """The fuzz driver and the test program under ASan + UBSan."""
    r = st.other[0] if other else st.committed
    fdir = st.work / f"fuzz.{r.precision}.{cc}"
    fdir.mkdir(exist_ok=True)
    _write_fuzz_config(st, r, fdir)
    exe = fdir / "fuzz"
    res = process.run([cc, "-std=c99", "-Wall", "-Wextra", *tc.SANITIZE, *tc.harness_macros(r),
                       "-I", str(fdir), *r.includes, str(st.tdir / "fuzz_driver.c"), str(r.source),
                       "-o", str(exe), "-lm"], cwd=fdir)
    if res.returncode != 0:
        return False, process.failure(res, f"{cc} sanitizer build of the fuzz driver")
    res = process.run([str(exe)], cwd=fdir, timeout=600, env=SAN_ENV)
    if res.returncode != 0:
        return False, process.failure(res, "fuzz run", head=True)
    exe_t = fdir / "test"
    res2 = tc.build(cc, ["-std=c99", *tc.SANITIZE], [r.source, r.test_program], exe_t,
                    link=True, includes=r.includes, libs=["-lm"])
    if res2.returncode != 0:
        return False, process.failure(res2, f"{cc} sanitizer build of the test program")
    res2 = process.run([str(exe_t)], cwd=fdir, timeout=600, env=SAN_ENV)
    if res2.returncode != 0:
        return False, process.failure(res2, "test program under ASan+UBSan")
    return True, (process.tail(res.stdout, 1) + "; test program clean under ASan+UBSan")


# ----------------------------------------------------------------------------- fast-math

def fastmath(st: HostState, cc: str, other: bool) -> tuple[bool, str]:
    """The library under -ffast-math, in the IEEE-compiled test program and fuzz driver."""
    r = st.other[0] if other else st.committed
    fdir = st.work / f"fastmath.{r.precision}.{cc}"
    fdir.mkdir(exist_ok=True)
    rounding = tc.fastmath_rounding(r.precision, st.design.n, st.design.m,
                                    st.options.rounding_gamma)
    loose = tc.loosened(r, fdir / "tree", rounding=rounding)
    lib = fdir / f"{r.prefix}.o"
    res = tc.build(cc, [*tc.STRICT_C, *tc.FASTMATH], [loose.source], lib, link=False,
                   includes=loose.includes)
    if res.returncode != 0:
        return False, process.failure(res, f"{cc} {' '.join(tc.FASTMATH)} (strict) on "
                                      f"{r.source.name}")
    # linking with -ffast-math adds gcc's crtfastmath.o (flush-to-zero), as firmware would
    link = ["-ffast-math", "-lm"]
    exe = fdir / "test"
    res = tc.build(cc, ["-std=c99", "-O2"], [loose.test_program, lib], exe, link=True,
                   includes=loose.includes, libs=link)
    if res.returncode != 0:
        return False, process.failure(res, f"{cc} build of {r.test_program.name} against the "
                                      "fast-math library")
    vec = process.run([str(exe)], cwd=fdir, timeout=300)
    _write_fuzz_config(st, r, fdir)
    fexe = fdir / "fuzz"
    res = process.run([cc, "-std=c99", "-O2", "-Wall", "-Wextra", *tc.harness_macros(r), "-I",
                       str(fdir), *loose.includes, str(st.tdir / "fuzz_driver.c"), str(lib),
                       "-o", str(fexe), *link], cwd=fdir)
    if res.returncode != 0:
        return False, process.failure(res, f"{cc} build of the fuzz driver against the fast-math "
                                      "library")
    fz = process.run([str(fexe)], cwd=fdir, timeout=600)
    ok = vec.returncode == 0 and fz.returncode == 0
    parts = [f"library {' '.join(tc.FASTMATH)}: no warnings under the strict flags"]
    parts.append(process.tail(vec.stdout, 1) if vec.returncode == 0 else process.failure(
        vec, f"{r.test_program.name} against the fast-math library (rounding "
             f"{rounding:.3g} x scale = 2 gamma_k, statuses and regions exact)"))
    parts.append(process.tail(fz.stdout, 1) if fz.returncode == 0 else process.failure(
        fz, "fuzz driver against the fast-math library", head=True))
    return ok, "\n".join(parts)


# ----------------------------------------------------------------------------- memcheck, nm

def memcheck(st: HostState) -> tuple[bool, str]:
    """valgrind memcheck on the test program (the gcc -O2 -g build)."""
    r = st.committed
    exe = st.exes.get(f"{r.precision}.gcc")
    if exe is None:
        exe = st.work / "test.memcheck"
        res = tc.build("gcc", ["-std=c99", "-O2", "-g"], [r.source, r.test_program], exe,
                       link=True, includes=r.includes, libs=["-lm"])
        if res.returncode != 0:
            return False, process.failure(res, "gcc build of the test program for valgrind")
    res = process.run(["valgrind", "--tool=memcheck", "--error-exitcode=99", "--leak-check=full",
                       "--errors-for-leak-kinds=definite,indirect", "--track-origins=yes", "-q",
                       str(exe)], cwd=st.work, timeout=900)
    if res.returncode != 0:
        return False, process.failure(res, "valgrind memcheck")
    return True, "0 errors, no leaks"


def nm_prefix(st: HostState) -> tuple[bool, str]:
    """Every exported symbol (C and C++ objects) and header name carries the prefix."""
    r = st.committed
    bad: list[str] = []
    shown = []
    for tag in ("gcc", "clang", "g++", "clang++"):
        obj = st.objs.get(tag)
        if obj is None:
            continue
        syms = tc.exported_symbols(obj)
        bad += [f"{tag}: {s}" for s in tc.foreign_symbols(syms, r.prefix)]
        shown.append(f"{tag} {len(syms)}")
    if not shown:
        return False, "not run: no library object was built"
    header = tc.header_names(r.header.read_text(encoding="utf-8", errors="replace"))
    bad += [f"header: {h}" for h in header
            if not (h.startswith(r.prefix + "_") or h.startswith(r.macro + "_"))]
    shown.append(f"header {len(header)}")
    if bad:
        return False, (f"names without the prefix {r.prefix}_ "
                       f"(or {r.macro}_):\n" + "\n".join(bad))
    return True, (f"every exported symbol and header name starts with "
                  f"{r.prefix}_/{r.macro}_ ({', '.join(shown)} names)")


# ----------------------------------------------------------------------------- misra

def run_misra(st: HostState) -> tuple[bool, str]:
    """MISRA C:2012 (cppcheck's addon, :data:`.misra.MISRA_CPPCHECK`) on the library: nothing
    outside the header's Advisory deviation table (:func:`.misra.misra_verdict`)."""
    r = st.committed
    res = process.run(["cppcheck", *misra.MISRA_CPPCHECK, "-I", str(r.root / "c"),
                       str(r.source)], cwd=st.work, timeout=600)
    if res.returncode != 0:
        return False, process.failure(res, "cppcheck --addon=misra")
    declared = misra.misra_deviations(r.header.read_text(encoding="utf-8", errors="replace"))
    ok, detail = misra.misra_verdict(misra.misra_findings(res.stdout + res.stderr), declared)
    return ok, f"{r.source.name} + {r.header.name}: {detail}"


# ----------------------------------------------------------------------------- cmake

def has_cmake(st: HostState) -> bool:
    """The rendering has a ``c/CMakeLists.txt`` (a missing cmake makes the check SKIPPED)."""
    return (st.committed.root / "c" / "CMakeLists.txt").is_file()


def _cmake_build_consumer(r: tc.Rendering, work: Path) -> tuple[Path | None, str]:
    """Configure and build a consumer project that ``add_subdirectory``-s ``c/``."""
    src = work / "src"
    src.mkdir(parents=True, exist_ok=True)
    shutil.copy(r.test_program, src / "test.c")
    (src / "CMakeLists.txt").write_text(
        "cmake_minimum_required(VERSION 3.13)\n"
        "project(ismpc_verify_consumer C)\n"
        f"add_subdirectory(\"{(r.root / 'c').as_posix()}\" ismpc)\n"
        "add_executable(consumer test.c)\n"
        f"target_include_directories(consumer PRIVATE \"{(r.root / 'vectors').as_posix()}\")\n"
        f"target_link_libraries(consumer PRIVATE {r.prefix})\n", encoding="utf-8")
    build = work / "build"
    res = process.run(["cmake", "-S", str(src), "-B", str(build), "-DCMAKE_BUILD_TYPE=",
                       "-DCMAKE_C_FLAGS=-O1 -DCALLER_FLAG_SENTINEL=1",
                       "-DCMAKE_EXPORT_COMPILE_COMMANDS=ON"], cwd=work, timeout=300)
    if res.returncode != 0:
        return None, process.failure(res, "cmake configure")
    res = process.run(["cmake", "--build", str(build)], cwd=work, timeout=300)
    if res.returncode != 0:
        return None, process.failure(res, "cmake build")
    return build, ""


def _flags_added(r: tc.Rendering, build: Path) -> tuple[bool, list[str]]:
    """Whether the library target sees the caller's flags, and the flags it adds itself."""
    added: list[str] = []
    try:
        cmds = json.loads((build / "compile_commands.json").read_text(encoding="utf-8"))
    except (OSError, json.JSONDecodeError):
        cmds = []
    for c in cmds:
        if Path(c.get("file", "")).name != r.source.name:
            continue
        words = c.get("command", "").split()
        if "-DCALLER_FLAG_SENTINEL=1" not in words:
            return False, []
        added = sorted({w for w in words if re.match(r"^-(O|W|f|m|g)", w)} - {"-O1"})
    return True, added


def cmake_subdirectory(st: HostState) -> tuple[bool, str]:
    """add_subdirectory(c) builds the static library with the caller's flags only."""
    r, work = st.committed, st.work / "cmake"
    build, failure = _cmake_build_consumer(r, work)
    if build is None:
        return False, failure
    if not (build / "ismpc" / f"lib{r.prefix}.a").is_file():
        return False, f"no static library lib{r.prefix}.a from target {r.prefix}"
    res = process.run([str(build / "consumer")], cwd=work, timeout=300)
    if res.returncode != 0:
        return False, process.failure(res, "test program built through CMake")
    sees_caller, added = _flags_added(r, build)
    if not sees_caller:
        return False, "the library target does not see the caller's CMAKE_C_FLAGS"
    if added:
        return False, ("the library's CMakeLists.txt adds compiler flags of its own: "
                       + " ".join(added))
    return True, f"static library {r.prefix} builds with the caller's flags only; " \
                 "test program passes"


# ----------------------------------------------------------------------------- the plan

CHECKS: tuple[Check, ...] = (
    Check("gcc C99 strict", partial(lib_c, cc="gcc"), "compile", ("gcc",)),
    Check("clang C99 strict", partial(lib_c, cc="clang"), "compile", ("clang",)),
    Check("g++ C++ strict", partial(lib_cxx, cxx="g++"), "compile", ("g++",)),
    Check("clang++ C++ strict", partial(lib_cxx, cxx="clang++"), "compile", ("clang++",)),
    Check("vectors {this} (gcc)", partial(replay, cc="gcc", other=False), "vectors", ("gcc",)),
    Check("vectors {this} (clang)", partial(replay, cc="clang", other=False), "vectors",
          ("clang",)),
    Check("render {other}", render_other, requires=wants_other,
          if_failed=("vectors {other}", "the rendering failed")),
    Check("vectors {other} (gcc)", partial(replay, cc="gcc", other=True), "vectors", ("gcc",),
          requires=has_other),
    Check("vectors {other} (clang)", partial(replay, cc="clang", other=True), "vectors",
          ("clang",), requires=has_other),
    Check("asan+ubsan fuzz {this} (clang)", partial(fuzz, cc="clang", other=False),
          "sanitize", ("clang", SANITIZER_RUNTIME)),
    Check("asan+ubsan fuzz {this} (gcc)", partial(fuzz, cc="gcc", other=False), "sanitize",
          ("gcc",)),
    Check("asan+ubsan fuzz {other} (clang)", partial(fuzz, cc="clang", other=True),
          "sanitize", ("clang", SANITIZER_RUNTIME), requires=has_other),
    Check("fast-math {this} (gcc)", partial(fastmath, cc="gcc", other=False), "fastmath",
          ("gcc",)),
    Check("fast-math {this} (clang)", partial(fastmath, cc="clang", other=False), "fastmath",
          ("clang",)),
    Check("fast-math {other} (gcc)", partial(fastmath, cc="gcc", other=True), "fastmath",
          ("gcc",), requires=has_other),
    Check("fast-math {other} (clang)", partial(fastmath, cc="clang", other=True), "fastmath",
          ("clang",), requires=has_other),
    Check("valgrind memcheck", memcheck, "memcheck", ("valgrind", "gcc")),
    Check("nm prefix", nm_prefix, "nm", ("nm",)),
    Check("misra c:2012 (cppcheck)", run_misra, "misra", ("cppcheck",)),
    Check("cmake add_subdirectory", cmake_subdirectory, "cmake", ("cmake",),
          requires=has_cmake),
)
