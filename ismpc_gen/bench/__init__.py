"""Benchmarks: every stage's ``run(quick)`` rows, collected into one table (bench.md).

Benchmarks print figures; they never assert timings. The machines are small and noisy, so the
modules compare ratios measured in the same run where a comparison matters.
"""

from __future__ import annotations

import contextlib
import importlib
import os
import platform
import time
from collections.abc import Iterator

from ..progress import SILENT, Progress


@contextlib.contextmanager
def first_run() -> Iterator[None]:
    """Within the block the bounds stage's default cache is in memory only
    (``ISMPC_GEN_CACHE_DIR=""``): a benchmark times a first run, as a new user waits for it,
    not the sups an earlier run left in the user's cache directory. Restored after."""
    from ..bounds import CACHE_ENV

    saved = os.environ.get(CACHE_ENV)
    os.environ[CACHE_ENV] = ""
    try:
        yield
    finally:
        if saved is None:
            os.environ.pop(CACHE_ENV, None)
        else:
            os.environ[CACHE_ENV] = saved


def row(benchmark: str, value, unit: str, note: str = "") -> dict:
    """One benchmark row."""
    return {"benchmark": benchmark, "value": value, "unit": unit, "note": note}


def committed_designs() -> list:
    """Designs of ``generated/*/design.json`` (the working directory's, else the checkout's)."""
    from pathlib import Path

    from ..design import load as load_design

    for root in (Path.cwd() / "generated", Path(__file__).resolve().parents[2] / "generated"):
        paths = sorted(root.glob("*/design.json"))
        if paths:
            return [load_design(p) for p in paths]
    return []


def write_files(files: dict, root):
    """Write rendered files (relative path -> bytes) under ``root``; returns ``root``."""
    from pathlib import Path

    root = Path(root)
    for rel, data in sorted(files.items()):
        p = root / rel
        p.parent.mkdir(parents=True, exist_ok=True)
        p.write_bytes(data)
    return root


STAGES = ("bounds", "synthesis", "render", "codegen", "simulate", "corpus")


def machine() -> str:
    cpu = platform.processor() or platform.machine()
    try:
        with open("/proc/cpuinfo", encoding="utf-8") as fh:
            for line in fh:
                if line.startswith("model name"):
                    cpu = line.split(":", 1)[1].strip()
                    break
    except OSError:
        pass
    return (f"{cpu}, {os.cpu_count()} cores, Python {platform.python_version()}, "
            f"{platform.system()} {platform.machine()}")


def run_all(*, quick: bool = False, only=None, progress: Progress = SILENT) -> str:
    """Run the benchmarks and return bench.md text."""
    stages = [s for s in STAGES if not only or s in only]
    lines = ["# ismpc-gen benchmarks", "",
             f"Machine: {machine()}.", "",
             f"Mode: {'quick' if quick else 'full'}. Regenerate with "
             f"`ismpc-gen bench{' --quick' if quick else ''}`.", "",
             "| stage | benchmark | value | unit | note |", "|---|---|---|---|---|"]
    with progress.task("benchmarks", total=len(stages)) as task, first_run():
        for stage in stages:
            t0 = time.perf_counter()
            try:
                mod = importlib.import_module(f"{__name__}.{stage}")
                rows = mod.run(quick=quick)
            except Exception as exc:  # noqa: BLE001 - a broken benchmark is a row, not a crash
                rows = [{"benchmark": "(failed)", "value": "", "unit": "",
                         "note": f"{type(exc).__name__}: {exc}"}]
            for r in rows:
                v = r.get("value", "")
                if isinstance(v, float):
                    v = f"{v:.4g}"
                lines.append(f"| {stage} | {r.get('benchmark', '')} | {v} | {r.get('unit', '')} "
                             f"| {r.get('note', '')} |")
            lines.append(f"| {stage} | (stage wall time) | {time.perf_counter() - t0:.1f} | s | |")
            task.advance()
    return "\n".join(lines) + "\n"
