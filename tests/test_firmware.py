"""The bare-metal Cortex-M4F integration example (tests/firmware/), built and run under qemu."""

from __future__ import annotations

import os
import re
import shutil
import subprocess
from pathlib import Path

import numpy as np
import pytest

from ismpc_gen import design as design_mod
from ismpc_gen import render, simulate

ROOT = Path(__file__).resolve().parent.parent
FIRMWARE = ROOT / "tests" / "firmware"
TOOLS = ("arm-none-eabi-gcc", "qemu-system-arm", "make")


def _need() -> None:
    missing = [t for t in TOOLS if shutil.which(t) is None]
    if missing:
        msg = (f"missing {', '.join(missing)}; apt-get install gcc-arm-none-eabi "
               f"libnewlib-arm-none-eabi qemu-system-arm make")
        if os.environ.get("CI") == "true":
            pytest.fail(f"CI=true and {msg}")
        pytest.skip(msg)


@pytest.fixture(scope="module")
def run(tmp_path_factory) -> tuple[str, int]:
    """Render generated/chua in single precision, build the example with its Makefile, run it."""
    _need()
    build = tmp_path_factory.mktemp("firmware")
    d = design_mod.load(ROOT / "generated" / "chua" / "design.json")
    gen = build / "gen"
    for rel, data in render.render(d, precision="single").items():
        out = gen / rel
        out.parent.mkdir(parents=True, exist_ok=True)
        out.write_bytes(data)
    made = subprocess.run(["make", "-C", str(FIRMWARE), f"BUILD={build}", f"GEN={gen / 'c'}",
                           f"ROOT={ROOT}", f"{build}/firmware.elf"],
                          capture_output=True, text=True, timeout=300)
    assert made.returncode == 0, made.stdout + made.stderr
    res = subprocess.run(["qemu-system-arm", "-M", "mps2-an386", "-cpu", "cortex-m4",
                          "-semihosting", "-nographic", "-monitor", "none", "-serial", "none",
                          "-kernel", str(build / "firmware.elf")],
                         capture_output=True, text=True, timeout=300)
    print(res.stdout)
    return res.stdout, res.returncode


@pytest.mark.toolchain
def test_example_runs_to_the_end_inside_the_certified_set(run):
    out, code = run
    assert code == 0, out
    assert "stop: completed after 20000 steps" in out
    margin = float(re.search(r"max margin ([0-9.]+)", out).group(1))
    assert 0.0 < margin <= 1.0
    assert "outside index -1" in out


@pytest.mark.slow
@pytest.mark.toolchain
def test_example_agrees_with_the_host_simulation(run):
    """The firmware's final state against the same loop simulated on the host (sampled mode,
    the reference step, CasADi's integrator): same trajectory to single-precision accuracy."""
    out, code = run
    start = re.search(r"start x = \[([^\]]+)\], certified margin ([0-9.]+)", out)
    x0 = np.array([float(v) for v in start.group(1).split(",")])
    final = re.search(r"final x = \[([^\]]+)\]", out)
    xf = np.array([float(v) for v in final.group(1).split(",")])
    d = design_mod.load(ROOT / "generated" / "chua" / "design.json")
    r = simulate.simulate(d, x0, t_end=2.0, mode="sampled")
    assert r.left_region is None
    scale = max(1.0, float(np.linalg.norm(x0)))
    assert float(np.linalg.norm(xf - r.final_state)) <= 1e-3 * scale
    # the margin the firmware printed at the start is the design's V/level
    P = np.asarray(d.data["certificate"]["invariant_set"]["P"], float)
    level = float(d.data["certificate"]["invariant_set"]["level"])
    xb = np.concatenate([x0, np.zeros(d.m)])
    assert float(start.group(2)) == pytest.approx(float(xb @ P @ xb) / level, rel=1e-4)
