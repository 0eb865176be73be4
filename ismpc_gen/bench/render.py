"""Benchmarks of the renderer: render time, file sizes, and how closely every backend agrees
with the NumPy reference (:mod:`ismpc_gen.reference`) over the rendered test vectors.

``run(quick=False, designs=None)`` returns rows ``{"benchmark", "value", "unit", "note"}``;
figures only, no assertions. Designs come from the committed ``generated/*/design.json`` unless
given. The C figures need gcc (rows say so when it is missing).
"""

from __future__ import annotations

import importlib.util
import math
import re
import shutil
import subprocess
import tempfile
import time
from collections.abc import Sequence
from pathlib import Path

from .. import render
from ..backends import registry
from ..backends.base import symbol_prefix
from ..design import Design
from . import committed_designs, row, write_files

CFLAGS = ("-std=c99", "-O2", "-Wall", "-Wextra", "-Werror", "-Wconversion",
          "-Wdouble-promotion")




def _backend_folders() -> tuple[str, ...]:
    """``c/``, ``python/``...: the folder named after each registered backend."""
    return tuple(f"{b.name}/" for b in registry.backends())


def _rel(got: float, want: float) -> float:
    if math.isnan(want) or math.isnan(got):
        return 0.0 if math.isnan(want) and math.isnan(got) else math.inf
    if math.isinf(want) or math.isinf(got):
        return 0.0 if got == want else math.inf
    return abs(got - want) / max(abs(want), 1.0)


def python_agreement(root: Path, name: str, vec: dict) -> tuple[float, int]:
    """Worst relative difference (u and s) of the generated Python against the vectors, and
    the number of status/region mismatches."""
    prefix = symbol_prefix(name)
    spec = importlib.util.spec_from_file_location(f"_bench_{prefix}",
                                                  root / "python" / f"{prefix}.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    worst, bad = 0.0, 0
    for seg in vec["segments"]:
        ctl = mod.Controller(render.decode(seg["x0"]), render.decode(seg["u0"]))
        for st in seg["steps"]:
            x = render.decode(st["x"])
            s = ctl.surface(x)
            u = ctl.step(x, render.decode([st["dt"]])[0])
            bad += (ctl.status, ctl.region) != (st["status"], st["region"])
            for g, w in zip(s + u, render.decode(st["s"]) + render.decode(st["u"])):
                worst = max(worst, _rel(g, w))
    return worst, bad


def c_agreement(root: Path, name: str) -> tuple[float, str]:
    """Worst relative error printed by the generated C test program (gcc)."""
    exe, prefix = root / "t", symbol_prefix(name)
    subprocess.run(["gcc", *CFLAGS, "-o", str(exe), str(root / "c" / f"{prefix}.c"),
                    str(root / "c" / f"{prefix}_test.c"), "-lm"], check=True,
                   capture_output=True)
    out = subprocess.run([str(exe)], capture_output=True, text=True, timeout=120).stdout
    m = re.search(r"worst relative error (\S+) \(tolerance \S+\): (\w+)", out)
    return (float(m[1]), m[2]) if m else (math.nan, "no summary")


def run(quick: bool = False, designs: Sequence[Design] | None = None) -> list[dict]:
    designs = list(committed_designs() if designs is None else designs)
    if not designs:
        return [row("designs", 0, "", "no generated/*/design.json committed yet")]
    rows = []
    gcc = shutil.which("gcc") is not None
    for d in designs:
        for precision in render.PRECISIONS:
            t0 = time.perf_counter()
            files = render.render(d, precision=precision)
            dt = time.perf_counter() - t0
            rows.append(row(f"{d.name} render ({precision})", round(dt * 1e3, 1), "ms",
                             f"{len(files)} files"))
            if precision == "double":
                for rel in sorted(files):
                    if rel.startswith(_backend_folders()) and not rel.endswith("_test.c"):
                        rows.append(row(f"{d.name} {rel}", len(files[rel]), "bytes"))
            with tempfile.TemporaryDirectory() as tmp:
                root = write_files(files, Path(tmp))
                vec = render.load_vectors(root / "vectors" / "vectors.json")
                steps = sum(len(s["steps"]) for s in vec["segments"]
                            if precision in s["precisions"])
                if precision == "double":
                    rows.append(row(f"{d.name} vector steps", steps, "steps",
                                     f"{len(vec['segments'])} segments, dt_fast "
                                     f"{vec['dt_fast']:.3g} s"))
                    if not quick:
                        worst, bad = python_agreement(root, d.name, vec)
                        rows.append(row(f"{d.name} generated Python vs reference", worst,
                                         "rel", f"{bad} status/region mismatches"))
                if gcc:
                    worst, verdict = c_agreement(root, d.name)
                    rows.append(row(f"{d.name} C ({precision}) vs reference", worst, "rel",
                                     f"{steps} steps, {verdict} at tolerance "
                                     f"{render.TOLERANCE[precision]:g}"))
                else:
                    rows.append(row(f"{d.name} C ({precision}) vs reference", "", "",
                                     "gcc not found"))
    return rows


if __name__ == "__main__":  # pragma: no cover
    for r in run():
        print(r)
