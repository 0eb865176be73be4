"""Verification targets of the C backend: the host toolchains and a Cortex-M4 under qemu.

The checks themselves live in :mod:`.host` and :mod:`.m4` and use the verifier's builders;
they are imported when a target runs, so reading the registry stays cheap.
"""

from __future__ import annotations

from ..base import RunOptions, Target

HOST_TOOLS = ("gcc", "g++", "clang", "clang++", "nm", "valgrind")
M4_TOOLS = ("arm-none-eabi-gcc", "arm-none-eabi-size", "arm-none-eabi-objdump",
            "arm-none-eabi-nm", "qemu-system-arm")
#: Groups of host checks, for ``verify(..., checks=...)``; ``nm`` implies ``compile``.
HOST_GROUPS = ("compile", "vectors", "sanitize", "memcheck", "nm", "cmake", "fastmath")

HOST_PACKAGES = {"gcc": "gcc", "g++": "g++", "clang": "clang", "clang++": "clang",
                 "nm": "binutils", "valgrind": "valgrind", "cmake": "cmake"}
M4_PACKAGES = {"arm-none-eabi-gcc": "gcc-arm-none-eabi",
               "arm-none-eabi-size": "binutils-arm-none-eabi",
               "arm-none-eabi-objdump": "binutils-arm-none-eabi",
               "arm-none-eabi-nm": "binutils-arm-none-eabi",
               "qemu-system-arm": "qemu-system-arm",
               "newlib (rdimon.specs)": "libnewlib-arm-none-eabi"}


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


HOST = Target("host", HOST_TOOLS, HOST_PACKAGES, _host_checks, _host_state, HOST_GROUPS,
              {"nm": ("compile",)})
CORTEX_M4 = Target("cortex-m4", M4_TOOLS, M4_PACKAGES, _m4_checks, _m4_state,
                   extra_toolchain=_m4_newlib)
