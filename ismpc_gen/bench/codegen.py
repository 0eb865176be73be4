"""Benchmarks of the generated code: host ns/step and callgrind instructions/step of the C
step against a CasADi-generated C function of the same step semantics, Python us/step of the
generated module, and Cortex-M4 code size and stack.

``run(quick=False)`` returns rows ``{"benchmark", "value", "unit", "note"}``; it prints
figures, it never asserts timings. Designs come from the committed ``generated/*/design.json``
(or pass ``designs=``). The step is Theorem 1 (eq. ``cont``/``errd``) on the integral surface
of eq. ``resurf``, as in :mod:`ismpc_gen.reference`.

The CasADi comparator: one SX function per slab (the law and the integrand of eq. ``resurf``
with the same constants as :func:`ismpc_gen.reference.constants`), selected by a
``Function.conditional`` switch on the slab index (the number of interior breakpoints below
``theta^T xbar``), wrapped in an MX function and emitted with ``casadi.CodeGenerator``. It
has no NaN/dt guards and no overflow check, so it does slightly less work than the generated
step. Both are compiled by the same compiler with the same flags and driven by the same
harness (``templates/verify/bench_step.c``).
"""

from __future__ import annotations

import importlib.util
import math
import re
import shutil
import statistics
import subprocess
import sys
import tempfile
import time
from collections.abc import Sequence
from pathlib import Path

import numpy as np

from .. import reference
from ..backends.base import symbol_prefix
from ..design import Design
from ..verify import templates_dir
from . import committed_designs, row, write_files

CFLAGS = ("-std=c99", "-O2")




def bench_config(design: Design) -> str:
    """``bench_config.h`` for the timing harness: sizes, the box over x, the sample time."""
    n = design.n
    lo = ", ".join(repr(float(v)) for v in design.lower[:n])
    hi = ", ".join(repr(float(v)) for v in design.upper[:n])
    return ("/* written by ismpc_gen.bench.codegen; do not edit */\n"
            f"#define BENCH_NX {n}\n#define BENCH_NU {design.m}\n"
            f"#define BENCH_SAMPLE_TIME {design.sample_time!r}\n"
            f"static const double BENCH_LO[{n}] = {{{lo}}};\n"
            f"static const double BENCH_HI[{n}] = {{{hi}}};\n")


# ----------------------------------------------------------------------------- CasADi step

def casadi_step_function(design: Design):
    """The step as a CasADi Function ``casadi_step(x, dt, xbar0, I, u) -> (u+, I+)``.

    Same constants and arithmetic as :class:`ismpc_gen.reference.Controller` (steps 1-5), the
    slab picked by a ``Function.conditional`` switch; no NaN/dt/overflow guards.
    """
    import casadi as ca

    c = reference.constants(design)
    n, m, N = c.n, c.m, c.N
    x = ca.SX.sym("x", n)
    dt = ca.SX.sym("dt")
    xb0 = ca.SX.sym("xbar0", N)
    integ = ca.SX.sym("I", m)
    u = ca.SX.sym("u", m)
    xb = ca.vertcat(x, u)
    s = ca.mtimes(ca.DM(c.S), xb - xb0) - integ
    branches = []
    for i in range(c.slab_count):
        gain = (c.gamma + float(c.alpha[i]) + float(c.upsilon_coeff[i]) * ca.norm_2(xb)) / (
            ca.norm_2(s) + c.delta)
        udot = (ca.mtimes(ca.DM(c.K[i]), xb) + ca.DM(c.D[i])
                - gain * ca.mtimes(ca.DM(c.Su_inv), s))
        i_new = integ + dt * (ca.mtimes(ca.DM(c.M[i]), xb) + ca.DM(c.c[i]))
        branches.append(ca.Function(f"slab{i}", [x, dt, xb0, integ, u], [u + dt * udot, i_new]))
    switch = ca.Function.conditional("slab_switch", branches[:-1], branches[-1])
    X = ca.MX.sym("x", n)
    DT = ca.MX.sym("dt")
    XB0 = ca.MX.sym("xbar0", N)
    II = ca.MX.sym("I", m)
    U = ca.MX.sym("u", m)
    XBAR = ca.vertcat(X, U)
    sigma = ca.dot(ca.DM(c.theta), XBAR)
    index = 0
    for b in c.breakpoints[1:-1]:
        index = index + ca.if_else(sigma >= float(b), 1, 0)
    for j, bj in c.directions:      # a partition into cells: row-major, theta's slab first
        index = index * (len(bj) - 1)
        for b in bj[1:-1]:
            index = index + ca.if_else(XBAR[int(j)] >= float(b), 1, 0)
    out = switch(index, X, DT, XB0, II, U)
    return ca.Function("casadi_step", [X, DT, XB0, II, U], list(out),
                       ["x", "dt", "xbar0", "I", "u"], ["u_next", "I_next"])


def casadi_agreement(design: Design, steps: int = 300, seed: int = 0) -> float:
    """Worst relative difference of ``u`` between the CasADi step and the NumPy reference."""
    f = casadi_step_function(design)
    c = reference.constants(design)
    rng = np.random.default_rng(seed)
    lo, hi = design.lower[:c.n], design.upper[:c.n]
    x0 = lo + (hi - lo) * (0.1 + 0.8 * rng.random(c.n))
    ctl = reference.Controller(c, x0, np.zeros(c.m))
    xb0 = np.concatenate([x0, np.zeros(c.m)])
    integ, u = np.zeros(c.m), np.zeros(c.m)
    worst = 0.0
    for _ in range(steps):
        x = lo + (hi - lo) * (0.1 + 0.8 * rng.random(c.n))
        ref_u = ctl.step(x, c.sample_time)
        un, In = f(x, c.sample_time, xb0, integ, u)
        u, integ = np.array(un).ravel(), np.array(In).ravel()
        worst = max(worst, float(np.max(np.abs(u - ref_u) / (1.0 + np.abs(ref_u)))))
    return worst


def generate_casadi(design: Design, root: Path, real: str = "double") -> Path:
    """Emit ``casadi_step.c``/``.h`` with ``casadi.CodeGenerator`` into ``root``
    (``real="float"`` sets CasADi's ``casadi_real`` option)."""
    import casadi as ca

    f = casadi_step_function(design)
    cg = ca.CodeGenerator("casadi_step.c", {"with_header": True, "casadi_real": real})
    cg.add(f)
    cg.generate(str(root) + "/")
    return root / "casadi_step.c"


# ----------------------------------------------------------------------------- builds

def _cc(cmd: Sequence[str], cwd: Path) -> None:
    res = subprocess.run(list(cmd), cwd=cwd, capture_output=True, text=True)
    if res.returncode != 0:
        raise RuntimeError(f"{' '.join(cmd[:3])} ...: {res.stderr.strip()[-800:]}")


def build_harnesses(design: Design, root: Path, cc: str = "gcc") -> dict[str, Path]:
    """Build the timing harness for the generated step and for the CasADi step."""
    from .. import render

    gen = root / "gen"
    write_files(render.render(design, precision="double"), gen)
    prefix = symbol_prefix(design.name)
    (root / "bench_config.h").write_text(bench_config(design), encoding="utf-8")
    harness = templates_dir() / "verify" / "bench_step.c"
    exe_gen = root / f"bench_ismpc.{cc}"
    _cc([cc, *CFLAGS, "-g", "-I", str(root), "-I", str(gen / "c"), "-DBENCH_CASADI=0",
         f'-DFUZZ_HEADER="{prefix}.h"', f"-DFUZZ_P={prefix}_", str(harness),
         str(gen / "c" / f"{prefix}.c"), "-o", str(exe_gen), "-lm"], root)
    cas = root / "casadi"
    cas.mkdir(exist_ok=True)
    src = generate_casadi(design, cas)
    exe_cas = root / f"bench_casadi.{cc}"
    _cc([cc, *CFLAGS, "-g", "-I", str(root), "-I", str(cas), "-DBENCH_CASADI=1", str(harness),
         str(src), "-o", str(exe_cas), "-lm"], root)
    return {"ismpc": exe_gen, "casadi": exe_cas, "gen": gen}


#: qemu ``-icount shift=0`` runs one guest instruction per ns of virtual time, and the
#: mps2-an386 SysTick counts the 25 MHz processor clock: one tick is 40 instructions.
QEMU_INSNS_PER_TICK = 40


def m4_instructions(design: Design, root: Path, *, precision: str, casadi: bool,
                    steps: int = 20_000) -> tuple[float, float]:
    """Instructions per step on the Cortex-M4 (qemu mps2-an386, ``-icount shift=0``) and the
    run's checksum, for the generated step or the CasADi one in ``precision``."""
    from .. import render, verify

    fw = templates_dir() / "firmware"
    root.mkdir(parents=True, exist_ok=True)
    (root / "bench_config.h").write_text(bench_config(design), encoding="utf-8")
    harness = templates_dir() / "verify" / "bench_step.c"
    prefix = symbol_prefix(design.name)
    if casadi:
        src = generate_casadi(design, root, "float" if precision == "single" else "double")
        extra = ["-DBENCH_CASADI=1", "-I", str(root)]
    else:
        write_files(render.render(design, precision=precision), root / "gen")
        src = root / "gen" / "c" / f"{prefix}.c"
        extra = ["-DBENCH_CASADI=0", "-I", str(root / "gen" / "c"),
                 f'-DFUZZ_HEADER="{prefix}.h"', f"-DFUZZ_P={prefix}_"]
    elf = root / "bench.elf"
    _cc(["arm-none-eabi-gcc", *verify.M4_FLAGS, *CFLAGS, "-ffunction-sections",
         "-fdata-sections", "-I", str(root), *extra, "-DBENCH_M4=1", f"-DBENCH_STEPS={steps}L",
         "--specs=nano.specs", "--specs=rdimon.specs", "-nostartfiles", "-u", "_printf_float",
         "-T", str(fw / "mps2_an386.ld"), "-Wl,--gc-sections", str(fw / "startup_mps2_an386.c"),
         str(harness), str(src), "-lm", "-o", str(elf)], root)
    out = subprocess.run(["qemu-system-arm", "-M", "mps2-an386", "-icount", "shift=0",
                          "-semihosting", "-nographic", "-monitor", "none", "-serial", "none",
                          "-kernel", str(elf)], capture_output=True, text=True, timeout=300,
                         check=True).stdout
    ticks = float(re.search(r"ticks_per_step (\S+)", out)[1])
    return ticks * QEMU_INSNS_PER_TICK, float(re.search(r"checksum (\S+)", out)[1])


def time_harness(exe: Path, steps: int, repeats: int) -> tuple[float, float]:
    """Minimum ns/step over ``repeats`` runs of ``steps`` steps, and the run's checksum (the
    sum of ``u[0]`` over the steps, equal for two implementations of the same step)."""
    best, checksum = math.inf, math.nan
    for _ in range(repeats):
        out = subprocess.run([str(exe), str(steps)], capture_output=True, text=True,
                             check=True).stdout
        best = min(best, float(re.search(r"ns_per_step (\S+)", out)[1]))
        checksum = float(re.search(r"checksum (\S+)", out)[1])
    return best, checksum


def callgrind_per_step(exe: Path, function: str, steps: int, workdir: Path) -> float | None:
    """Instructions per call of ``function`` (inclusive of its callees), from callgrind."""
    if shutil.which("valgrind") is None:
        return None
    out = workdir / f"callgrind.{function}.out"
    subprocess.run(["valgrind", "--tool=callgrind", f"--toggle-collect={function}",
                    f"--callgrind-out-file={out}", str(exe), str(steps)], capture_output=True,
                   text=True, check=True)
    text = out.read_text(encoding="utf-8", errors="replace")
    m = re.search(r"^(?:summary|totals):\s*(\d+)", text, flags=re.M)
    return None if m is None else int(m[1]) / steps


def python_us_per_step(gen: Path, design: Design, steps: int, repeats: int) -> float:
    """Minimum us/step of the generated pure-Python ``Controller.step``."""
    prefix = symbol_prefix(design.name)
    spec = importlib.util.spec_from_file_location(f"_bench_{prefix}",
                                                  gen / "python" / f"{prefix}.py")
    mod = importlib.util.module_from_spec(spec)
    sys.modules[spec.name] = mod
    try:
        spec.loader.exec_module(mod)
        return _time_controller(lambda x0: mod.Controller(list(x0)), design, steps, repeats)
    finally:
        sys.modules.pop(spec.name, None)


def numpy_us_per_step(design: Design, steps: int, repeats: int) -> float:
    c = reference.constants(design)
    return _time_controller(lambda x0: reference.Controller(c, x0), design, steps, repeats)


def _time_controller(make, design: Design, steps: int, repeats: int) -> float:
    rng = np.random.default_rng(1)
    lo, hi = design.lower[:design.n], design.upper[:design.n]
    table = [list(map(float, lo + (hi - lo) * (0.1 + 0.8 * rng.random(design.n))))
             for _ in range(256)]
    best = math.inf
    for _ in range(repeats):
        ctl = make(table[0])
        t0 = time.perf_counter()
        for k in range(steps):
            ctl.step(table[k & 255], design.sample_time)
        best = min(best, (time.perf_counter() - t0) / steps * 1e6)
    return best


# ----------------------------------------------------------------------------- entry point

def bench_design(design: Design, *, quick: bool = False) -> list[dict]:
    """All rows for one design (see the module docstring)."""
    name = design.name
    rows: list[dict] = []
    steps = 100_000 if quick else 2_000_000
    repeats = 3 if quick else 7
    with tempfile.TemporaryDirectory(prefix="ismpc-bench-") as tmp:
        root = Path(tmp)
        rows.append(row(f"{name}: CasADi step vs reference", casadi_agreement(design),
                         "max rel. diff of u", "300 steps; checks the comparator itself"))
        compilers = [cc for cc in (("gcc",) if quick else ("gcc", "clang"))
                     if shutil.which(cc)]
        gen = None
        for cc in compilers:
            exes = build_harnesses(design, root / cc, cc)
            gen = exes["gen"]
            t_gen, sum_gen = time_harness(exes["ismpc"], steps, repeats)
            t_cas, sum_cas = time_harness(exes["casadi"], steps, repeats)
            rows.append(row(f"{name}: generated vs CasADi C, sum of u ({cc})",
                             abs(sum_gen - sum_cas) / max(1.0, abs(sum_gen)), "rel. diff",
                             f"same {steps} inputs through both (sum {sum_gen:.6g}); 0 means "
                             "the same trajectory"))
            note = f"min of {repeats} runs x {steps} steps, {cc} {' '.join(CFLAGS)}"
            rows.append(row(f"{name}: generated C step ({cc} -O2, double)", round(t_gen, 2),
                             "ns/step", note))
            rows.append(row(f"{name}: CasADi-generated C step ({cc} -O2, double)",
                             round(t_cas, 2), "ns/step", note))
            rows.append(row(f"{name}: generated / CasADi time ({cc})",
                             round(t_gen / t_cas, 3), "ratio", "below 1: generated is faster"))
            if cc == "gcc":
                cg_steps = 2_000 if quick else 20_000
                step_fn = f"{symbol_prefix(name)}_step"
                for tag, fn in (("ismpc", step_fn), ("casadi", "casadi_step")):
                    ir = callgrind_per_step(exes[tag], fn, cg_steps, root / cc)
                    label = "generated C step" if tag == "ismpc" else "CasADi-generated C step"
                    rows.append(row(f"{name}: {label} instructions (gcc -O2)",
                                     None if ir is None else round(ir, 1), "instr/step",
                                     f"callgrind --toggle-collect={fn}, {cg_steps} steps, "
                                     "inclusive of sqrt" if ir is not None
                                     else "valgrind missing"))
        if gen is None:
            from .. import render
            gen = root / "gen"
            write_files(render.render(design, precision="double"), gen)
        py_steps = 2_000 if quick else 20_000
        rows.append(row(f"{name}: generated Python step", round(python_us_per_step(
            gen, design, py_steps, repeats), 2), "us/step",
            f"min of {repeats} runs x {py_steps} steps, CPython {sys.version.split()[0]}"))
        rows.append(row(f"{name}: NumPy reference step", round(numpy_us_per_step(
            design, py_steps // 4, repeats), 2), "us/step", "ismpc_gen.reference.Controller"))
        if not quick and shutil.which("arm-none-eabi-gcc") and shutil.which("qemu-system-arm"):
            from .. import render, verify

            d = root / "m4"
            write_files(render.render(design, precision="double"), d)
            (d / "design.json").write_bytes(design.to_json())
            rep = verify.verify(d, target="cortex-m4")
            note = "arm-none-eabi-gcc -O2 " + " ".join(verify.M4_FLAGS) + ", single precision"
            rows.append(row(f"{name}: Cortex-M4 library .text", rep.text, "bytes", note))
            rows.append(row(f"{name}: Cortex-M4 library .data + .bss",
                             None if rep.data is None else rep.data + rep.bss, "bytes", note))
            m4_steps = 20_000
            for prec in ("single", "double"):
                ins_gen, sum_gen = m4_instructions(design, root / f"m4i.{prec}.gen",
                                                   precision=prec, casadi=False, steps=m4_steps)
                ins_cas, sum_cas = m4_instructions(design, root / f"m4i.{prec}.cas",
                                                   precision=prec, casadi=True, steps=m4_steps)
                inote = (f"qemu -icount shift=0, SysTick, {m4_steps} steps incl. harness loop; "
                         "instructions, not cycles")
                rows.append(row(f"{name}: Cortex-M4 generated step ({prec})",
                                 round(ins_gen, 1), "instr/step", inote))
                rows.append(row(f"{name}: Cortex-M4 CasADi step (casadi_real "
                                 f"{'float' if prec == 'single' else 'double'})",
                                 round(ins_cas, 1), "instr/step", inote + (
                                     "; CasADi float code still calls double sqrt"
                                     if prec == "single" else "")))
                rows.append(row(f"{name}: Cortex-M4 generated vs CasADi, sum of u ({prec})",
                                 abs(sum_gen - sum_cas) / max(1.0, abs(sum_gen)), "rel. diff",
                                 f"same inputs through both on the target; sum {sum_gen:.6g}"))
            step_fn = f"{symbol_prefix(name)}_step"
            step_use = [s for s in rep.stack if s.function == step_fn]
            rows.append(row(f"{name}: Cortex-M4 worst stack ({step_fn}, library)",
                             step_use[0].worst if step_use else None, "bytes",
                             "-fstack-usage along -fcallgraph-info"
                             + ("" if rep.ok else "; verify FAILED")))
            rows.append(row(f"{name}: Cortex-M4 worst stack ({step_fn}, with libm)",
                             step_use[0].image_worst if step_use else None, "bytes",
                             "linked image disassembly: " + (" -> ".join(
                                 step_use[0].image_chain) if step_use else "")))
    return rows


def run(quick: bool = False, designs: Sequence[Design] | None = None) -> list[dict]:
    """Benchmark rows for every committed design (or ``designs``)."""
    designs = committed_designs() if designs is None else list(designs)
    if not designs:
        return [row("codegen", None, "", "no generated/*/design.json: run `ismpc-gen design "
                     "pendulum -o generated/pendulum` first")]
    rows: list[dict] = []
    for d in sorted(designs, key=lambda d: d.name):
        try:
            rows += bench_design(d, quick=quick)
        except (RuntimeError, OSError, subprocess.SubprocessError) as exc:
            rows.append(row(f"{d.name}: codegen benchmark", None, "",
                             f"failed: {type(exc).__name__}: {str(exc)[:300]}"))
    if len(designs) > 1:
        ratios = [r["value"] for r in rows if r["benchmark"].endswith("time (gcc)")]
        if ratios:
            rows.append(row("codegen: median generated / CasADi time (gcc)",
                             round(statistics.median(ratios), 3), "ratio", ""))
    return rows


if __name__ == "__main__":  # pragma: no cover - manual use
    for r in run(quick="--quick" in sys.argv):
        print(f"{r['benchmark']:<60} {r['value']!s:>12} {r['unit']:<20} {r['note']}")
