"""Pinned numerics: the same design on every x86-64 machine.

The design search is a chain of decisions on floating-point results (is this SDP feasible, is
this eigenvalue below zero, which eps split next), so a difference in the last bit of a BLAS or
libm result can send it down another branch and give a different certified design. The
committed designs under ``generated/`` were made with the numerics that :func:`pin` selects;
with them, a design made on another x86-64 machine follows the same search path.

What is pinned, and why (all through environment variables, which the libraries read once, when
they are loaded; so :func:`pin` must run before NumPy is imported, and ``ismpc_gen/__init__.py``
calls it first thing):

``OPENBLAS_CORETYPE=Haswell``
    NumPy's and SciPy's wheels bundle OpenBLAS built with ``DYNAMIC_ARCH``: at load time it
    picks the kernels for the CPU it finds (``SkylakeX`` on an AVX-512 machine, ``Haswell`` on
    an AVX2 one, ``Zen``...), and those kernels sum in different orders and use FMA differently,
    so GEMM, the LAPACK factorisations (and Clarabel, which calls LAPACK through SciPy's
    ``cython_lapack``) differ in the last bits. Measured: on an AVX-512 machine without this,
    ``ismpc-gen design pendulum`` branched differently from the committed design (certified
    ``|x1|`` 0.2437 vs 0.2415). The Haswell kernels need AVX2 and FMA, so this is set only on
    x86-64 CPUs that have both (read from ``/proc/cpuinfo``; where that file is missing, as on
    macOS or Windows, it is left alone and :func:`pinned` says so).
``OPENBLAS_NUM_THREADS=1``, ``OMP_NUM_THREADS=1``
    A threaded GEMM splits its sums by the number of threads, i.e. by the machine's core count;
    one thread makes the order of the sums fixed. OpenMP: SCS, PIQP and CasADi may use it.
``NPY_DISABLE_CPU_FEATURES="X86_V4 AVX512_ICL AVX512_SPR"``
    NumPy dispatches its float64 transcendental ufuncs to AVX-512 versions on CPUs that have
    them, and these round differently from the AVX2 versions an AVX2-only machine runs:
    measured on an AVX-512 machine (NumPy 2.4.6, 200,000 float64 arguments), ``np.exp``,
    ``np.log``, ``np.expm1``, ``np.log1p``, ``np.tan``, ``np.arctan``, ``np.arcsin``,
    ``np.sinh``, ``np.cosh`` and ``np.power`` (``x**3``, ``x**4`` included) give other bits
    with it than without; ``np.sin``, ``np.cos``, ``np.sqrt`` and ``x**2`` give the same. The
    built-in examples' outputs did not depend on it (their models are evaluated through
    CasADi and python-flint in the search; ``design pendulum`` and ``design chua`` wrote the
    same bytes with and without it), but a model with ``exp`` or ``tanh`` reaches NumPy's
    ufuncs in the simulations and the Monte Carlo, so every machine runs the AVX2 (X86_V3)
    versions. Disabling a feature the CPU lacks is accepted silently (checked).

Not pinned (cannot be from here): CasADi's and python-flint's own code, the C library's
``libm`` (Python's ``math`` module), and the package versions themselves (``constraints.txt``
at the top of the repository names the versions the committed designs were made with; a
different NumPy or SciPy wheel also means a different bundled OpenBLAS).

Variables already set by the user are overwritten, except when ``ISMPC_GEN_NATIVE_NUMERICS=1``
is set: then nothing is touched (the machine's fastest kernels and all its cores, at the price
of designs that may differ in their last digits, or in the branch the search takes, from the
committed ones). Note that the pin applies to the whole process: a program that imports
``ismpc_gen`` before NumPy gets single-threaded Haswell BLAS for its own NumPy work too.

If NumPy was imported before ``ismpc_gen`` (a notebook that imported NumPy first), the
libraries are already loaded and nothing can be pinned any more: :func:`pinned` is then False
and :func:`explanation` says why, in one line, for the CLI or the API to show. Nothing is
printed on import.
"""

from __future__ import annotations

import os
import platform
import sys

__all__ = ["ENV_OPT_OUT", "explanation", "pin", "pinned", "settings"]

#: Set to ``1`` to leave the numerics to the machine (no variable is touched).
ENV_OPT_OUT = "ISMPC_GEN_NATIVE_NUMERICS"

_state: dict = {"pinned": False, "reason": "ismpc_gen.numerics.pin() has not run"}


def _cpu_flags() -> set[str] | None:
    """The CPU's feature flags from ``/proc/cpuinfo`` (None where it cannot be read)."""
    try:
        with open("/proc/cpuinfo", encoding="ascii", errors="replace") as fh:
            for line in fh:
                if line.startswith("flags"):
                    return set(line.split(":", 1)[1].split())
    except OSError:
        return None
    return None


def _is_x86_64() -> bool:
    return platform.machine().lower() in ("x86_64", "amd64")


def settings() -> tuple[dict[str, str], str | None]:
    """The variables this machine gets, and why the pin is incomplete here (None when it is
    complete). Reads ``/proc/cpuinfo``; changes nothing."""
    env = {"OPENBLAS_NUM_THREADS": "1", "OMP_NUM_THREADS": "1"}
    if not _is_x86_64():
        return env, (f"this is not an x86-64 machine ({platform.machine()}): its BLAS and libm "
                     "results may differ in the last digits from the committed designs'")
    flags = _cpu_flags()
    if flags is None:
        return env, ("the CPU's features could not be read (/proc/cpuinfo): OpenBLAS picks its "
                     "own kernels, so results may differ in the last digits from the committed "
                     "designs'")
    if not {"avx2", "fma"} <= flags:
        return env, ("this CPU lacks AVX2+FMA, so OpenBLAS cannot run the Haswell kernels the "
                     "committed designs were made with: results may differ in the last digits")
    env["OPENBLAS_CORETYPE"] = "Haswell"
    env["NPY_DISABLE_CPU_FEATURES"] = "X86_V4 AVX512_ICL AVX512_SPR"
    return env, None


def pin() -> bool:
    """Set the variables of the module docstring, unless NumPy is already loaded or the user
    opted out (``ISMPC_GEN_NATIVE_NUMERICS=1``). Idempotent; returns :func:`pinned`."""
    if _state["pinned"]:
        return True
    if os.environ.get(ENV_OPT_OUT, "") not in ("", "0"):
        _state.update(pinned=False, reason=f"{ENV_OPT_OUT} is set: numerics left to the "
                      "machine, so designs may differ from the committed ones in the last digits")
        return False
    if "numpy" in sys.modules:
        env, why = settings()
        if why is None and all(os.environ.get(k) == v for k, v in env.items()):
            _state.update(pinned=True, reason="")  # set by the user before NumPy loaded
            return True
        _state.update(pinned=False, reason=(
            "NumPy was imported before ismpc_gen, so its BLAS kernels and threads could not be "
            "pinned: import ismpc_gen first (or start Python with OPENBLAS_CORETYPE=Haswell "
            "OPENBLAS_NUM_THREADS=1) to reproduce the committed designs bit for bit"))
        return False
    env, why = settings()
    os.environ.update(env)
    _state.update(pinned=why is None, reason=why or "")
    return _state["pinned"]


def pinned() -> bool:
    """True when every variable of the module docstring was in place before NumPy loaded."""
    return bool(_state["pinned"])


def explanation() -> str:
    """One line saying why the numerics are not pinned ("" when they are)."""
    return "" if _state["pinned"] else str(_state["reason"])
