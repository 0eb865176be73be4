"""Verification targets of the C backend: the host toolchains and a Cortex-M4 under qemu.

The checks themselves live in :mod:`.host` and :mod:`.m4` and use the C toolchain's builders
(:mod:`.toolchain`); they are imported when a target runs, so reading the registry stays cheap.
"""

from __future__ import annotations

import shutil
import subprocess
import tempfile
from functools import cache
from pathlib import Path

from ..base import RunOptions, Target

#: The clang sanitizer runtime (ASan + UBSan), a component, not a program: probed by a link.
SANITIZER_RUNTIME = "clang sanitizer runtime"
HOST_TOOLS = ("gcc", "g++", "clang", "clang++", "nm", "valgrind", "cppcheck", SANITIZER_RUNTIME)
#: Without these nothing runs; every other host tool only makes its checks SKIPPED.
HOST_CORE = ("gcc",)
M4_TOOLS = ("arm-none-eabi-gcc", "arm-none-eabi-size", "arm-none-eabi-objdump",
            "arm-none-eabi-nm", "qemu-system-arm")
#: Groups of host checks, for ``verify(..., checks=...)``; ``nm`` implies ``compile``.
HOST_GROUPS = ("compile", "vectors", "sanitize", "memcheck", "nm", "cmake", "fastmath",
               "misra")

HOST_PACKAGES = {"gcc": "gcc", "g++": "g++", "clang": "clang", "clang++": "clang",
                 "nm": "binutils", "valgrind": "valgrind", "cmake": "cmake",
                 "cppcheck": "cppcheck", SANITIZER_RUNTIME: "libclang-rt-dev"}
M4_PACKAGES = {"arm-none-eabi-gcc": "gcc-arm-none-eabi",
               "arm-none-eabi-size": "binutils-arm-none-eabi",
               "arm-none-eabi-objdump": "binutils-arm-none-eabi",
               "arm-none-eabi-nm": "binutils-arm-none-eabi",
               "qemu-system-arm": "qemu-system-arm",
               "newlib (rdimon.specs)": "libnewlib-arm-none-eabi"}


@cache
def has_clang_sanitizers() -> bool:
    """Whether clang links a program with ``-fsanitize=address,undefined`` (the runtime is a
    separate Debian package, ``libclang-rt-dev``)."""
    clang = shutil.which("clang")
    if clang is None:
        return False
    with tempfile.TemporaryDirectory(prefix="ismpc-probe-") as tmp:
        src = Path(tmp) / "probe.c"
        src.write_text("int main(void) { return 0; }\n", encoding="ascii")
        try:
            res = subprocess.run([clang, "-fsanitize=address,undefined", str(src), "-o",
                                  str(Path(tmp) / "probe")], capture_output=True, timeout=120)
        except (OSError, subprocess.TimeoutExpired):
            return False
        return res.returncode == 0


def _host_checks():
    from . import host
    return host.CHECKS


def _host_state(design, committed, work, options: RunOptions):
    from . import host
    return host.HostState(design, committed, work, options)


def _m4_checks():
    from . import m4
    return m4.CHECKS


def _m4_state(design, committed, work, options: RunOptions):
    from . import m4
    return m4.M4State(design, committed, work, options)


def _m4_newlib() -> None:
    from . import m4
    m4.require_newlib()


def _m4_summary(report) -> list[str]:
    from . import m4
    return m4.summary_lines(report)


def _rendering(root: Path, name: str):
    """The committed C rendering (:func:`.toolchain.open_rendering`, precision from its
    header)."""
    from . import toolchain
    return toolchain.open_rendering(root, name)


HOST = Target("host", HOST_TOOLS, HOST_PACKAGES, _host_checks, _host_state, HOST_GROUPS,
              {"nm": ("compile",)}, core=HOST_CORE,
              probes={SANITIZER_RUNTIME: has_clang_sanitizers}, rendering=_rendering)
CORTEX_M4 = Target("cortex-m4", M4_TOOLS, M4_PACKAGES, _m4_checks, _m4_state,
                   extra_toolchain=_m4_newlib, rendering=_rendering, summary=_m4_summary)
