"""The loop the firmware runs: the generated C step in single precision, compiled on the host,
closing the loop on the nonlinear plant under zero-order hold at the spec's sample time.

For every committed design whose implemented-loop certificate holds at its own sample time
(``certificate.implemented``, rounding "single"), starts inside the implemented-loop set (on
its boundary along each axis, and random inside) must stay in X x U at every sample and
between samples (``simulate``'s event location), keep ``V(xbar) <= c`` and enter the
certified ultimate set ``{W <= c_ult}`` (``W = V(xbar - R2 S_u^-1 s)``).
"""

from __future__ import annotations

import ctypes
import shutil
import subprocess
from pathlib import Path

import numpy as np
import pytest

from ismpc_gen import design as design_mod
from ismpc_gen import implemented, render, simulate

ROOT = Path(__file__).resolve().parents[1]
#: Committed designs (generated/*/); each is checked when its certificate holds at its dt.
NAMES = sorted(p.parent.name for p in (ROOT / "generated").glob("*/design.json"))


def _compile(d: design_mod.Design, out: Path) -> ctypes.CDLL:
    cc = shutil.which("gcc") or shutil.which("cc")
    if cc is None:
        pytest.skip("no C compiler (apt-get install gcc)")
    for rel, blob in render.render(d, precision="single").items():
        (out / rel).parent.mkdir(parents=True, exist_ok=True)
        (out / rel).write_bytes(blob)
    src = out / "c" / f"{d.name}_ismpc.c"
    lib = out / "libctrl.so"
    subprocess.run([cc, "-std=c99", "-O2", "-shared", "-fPIC", "-o", str(lib), str(src), "-lm"],
                   check=True, capture_output=True)
    return ctypes.CDLL(str(lib))


def _controller_class(lib: ctypes.CDLL, prefix: str, n: int, m: int, N: int, nslabs: int):
    """A ``simulate(..., controller=...)`` adapter around the compiled single-precision step:
    the caller-owned state struct, ``init``, ``step``, ``surface`` (all in float)."""
    real = ctypes.c_float

    class State(ctypes.Structure):
        _fields_ = [("xbar0", real * N), ("integral", real * m), ("u", real * m),
                    ("region", ctypes.c_int), ("outside", ctypes.c_int),
                    ("status", ctypes.c_int)]

    for fn, args in (("init", [ctypes.POINTER(State), real * n, real * m]),
                     ("step", [ctypes.POINTER(State), real * n, real, real * m]),
                     ("surface", [ctypes.POINTER(State), real * n, real * m])):
        f = getattr(lib, f"{prefix}_{fn}")
        f.argtypes = args
        f.restype = None if fn == "surface" else ctypes.c_int

    class Controller:
        def __init__(self, x0, u0):
            self.st = State()
            rc = lib[f"{prefix}_init"](ctypes.byref(self.st), (real * n)(*x0), (real * m)(*u0))
            assert rc == 0, rc

        @property
        def u(self):
            return [float(v) for v in self.st.u]

        @property
        def status(self):
            return int(self.st.status)

        def surface(self, x):
            s = (real * m)()
            lib[f"{prefix}_surface"](ctypes.byref(self.st), (real * n)(*x), s)
            return [float(v) for v in s]

        def step(self, x, dt):
            u = (real * m)()
            lib[f"{prefix}_step"](ctypes.byref(self.st), (real * n)(*x), real(dt), u)
            return [float(v) for v in u]

    return Controller


def _starts(P: np.ndarray, level: float, count: int, seed: int, n: int, N: int):
    """Starts x0 (input u0 = 0) with V([x0; 0]) <= level: 0.98 of the axis intercept along
    each state axis (alternating signs), then uniform samples of the x-slice of the ellipsoid."""
    out = []
    for k in range(n):
        x0 = np.zeros(n)
        x0[k] = (-1.0) ** k * 0.98 * (level / P[k, k]) ** 0.5
        out.append(x0)
    rng = np.random.default_rng(seed)
    Px = P[:n, :n]
    w, V = np.linalg.eigh(Px)
    while len(out) < n + count:
        y = rng.normal(size=n)
        y *= rng.uniform() ** (1.0 / n) / np.linalg.norm(y)
        out.append(V @ (y * np.sqrt(level / w)))
    return out


def check_single_precision_loop(d: design_mod.Design, tmp_path: Path) -> int:
    """The closed-loop check of the module docstring on one design whose implemented-loop
    certificate holds at its sample time; returns the number of starts run."""
    data = d.data
    imp = data["certificate"]["implemented"]
    assert imp["holds"] and imp["rounding"] == "single"
    n, N = d.n, d.n + d.m
    lib = _compile(d, tmp_path)
    ctrl = _controller_class(lib, f"{d.name}_ismpc", n, d.m, N, len(data["slabs"]))
    dt = float(data["gains"]["sample_time"])
    P, c = implemented.loop_set(data)        # Theorem 2's P, or the sampled-data P_d
    level = float(imp["sampled"]["level"])
    ult = float(imp["sampled"]["ultimate_level"])
    S = np.asarray(data["gains"]["S"], float)
    lift = np.zeros((N, d.m))
    lift[n:] = np.linalg.inv(S[:, n:])
    decay = min(imp["constants"]["sampled_decay"])
    # W decays at about the certified sampled rate: twice the time it takes at that rate
    # to come from the start level to the ultimate one
    t_end = min(max(2.0 / decay * np.log(max(level / ult, 2.0)), 50 * dt), 20000 * dt)
    starts = _starts(P, level, 2, seed=5, n=n, N=N)
    for x0 in starts:
        r = simulate.simulate(d, x0, t_end=t_end, mode="sampled", sample_time=dt,
                              controller=ctrl)
        assert r.left_region is None and r.status == "completed", (d.name, x0, r.status)
        xb = np.hstack([r.x, r.u])
        assert float(np.max(np.einsum("ij,jk,ik->i", xb, P, xb))) <= c, (d.name, x0)
        z = xb - r.s @ lift.T
        W = np.einsum("ij,jk,ik->i", z, P, z)
        assert float(np.min(W)) <= ult, (d.name, x0, float(W[-1]), ult)
    return len(starts)


@pytest.mark.slow
@pytest.mark.toolchain
@pytest.mark.parametrize("name", NAMES)
def test_single_precision_c_step_keeps_the_certified_sets(name, tmp_path):
    d = design_mod.load(ROOT / "generated" / name / "design.json")
    if not d.data["certificate"]["implemented"].get("holds"):
        pytest.skip(f"{name}: implemented loop not certified at its sample time")
    assert check_single_precision_loop(d, tmp_path) >= d.n
