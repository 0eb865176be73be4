"""Physical coordinates (issue 27): a spec names its operating point in ``[equilibrium]``, the
tool works in deviations, and the generated C and Python take the physical measurement and
return the physical input; a spec without one is told which equilibrium to name."""

from __future__ import annotations

import json
import math
import os
import re
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from ismpc_gen import reference, render
from ismpc_gen.errors import SpecError
from ismpc_gen.spec import load_spec, parse_spec

ROOT = Path(__file__).resolve().parent.parent
TANK = ROOT / "tests" / "specs" / "tank_physical.toml"
WARN = ["-std=c99", "-pedantic", "-Wall", "-Wextra", "-Werror", "-Wconversion", "-Wshadow",
        "-Wmissing-prototypes", "-Wdouble-promotion"]


def _spec(old: str, new: str) -> str:
    text = TANK.read_text()
    assert old in text, old
    return text.replace(old, new, 1)


def run(*args, cwd=None, timeout=600):
    env = dict(os.environ, PYTHONPATH=str(ROOT))
    return subprocess.run([sys.executable, "-m", "ismpc_gen.cli", *args], capture_output=True,
                          text=True, cwd=cwd or ROOT, env=env, timeout=timeout)


# ----------------------------------------------------------------------------- the spec

def test_physical_spec_is_the_corpus_tank_shifted():
    """The tank in physical variables is the corpus tank (written in deviations by hand)."""
    s, t = load_spec(TANK), load_spec("tank")
    eq = dict(s.equilibrium)
    assert eq["h"] == 12.4
    assert eq["v"] == pytest.approx(0.071 * math.sqrt(2 * 981 * 12.4) / 3.33, rel=1e-15)
    # the box, the breakpoints: physical ones minus the equilibrium, exactly
    assert s.lower[0] == -8.0 and s.upper[0] == 7.0
    assert s.lower[1] == pytest.approx(0.32 - eq["v"], abs=1e-15)
    assert s.breakpoints == t.breakpoints
    assert s.physical_dynamics_text == ("(kp*v - a*sqrt(2*g*h))/A",)
    assert s.units == (("h", "cm"), ("v", "V")) and s.time_unit == "s"
    # the same model: f_physical(x_eq + dx, u_eq + du) = f_corpus(dx, du)
    import sympy as sp

    f_s = sp.lambdify(s.symbols, s.dynamics[0])
    f_t = sp.lambdify(t.symbols, t.dynamics[0])
    for dx, du in ((0.0, 0.0), (-7.5, 1.0), (6.0, -2.9), (0.3, 0.02)):
        assert f_s(dx, du) == pytest.approx(f_t(dx, du), rel=1e-12, abs=1e-15)
    assert f_s(0.0, 0.0) == pytest.approx(0.0, abs=1e-14)      # floats; exact in the proof


def test_equilibrium_entries_may_use_parameters_units_and_each_other():
    s = parse_spec(_spec('h = "12.4 cm"\nv = "a*sqrt(2*g*h)/kp"',
                         'v = "a*sqrt(2*g*h)/kp"\nh = "124/10"'))
    assert dict(s.equilibrium)["h"] == 12.4
    with pytest.raises(SpecError, match=r"^equilibrium.h: refers to itself: h -> v -> h"):
        parse_spec(_spec('h = "12.4 cm"', 'h = "v*3.73"'))
    with pytest.raises(SpecError, match=r"^equilibrium.v: missing"):
        parse_spec(_spec('v = "a*sqrt(2*g*h)/kp"\n', ""))
    with pytest.raises(SpecError, match=r"^equilibrium.w: 'w' is not a state or input"):
        parse_spec(_spec('v = "a*sqrt(2*g*h)/kp"', 'v = "a*sqrt(2*g*h)/kp"\nw = 1'))
    with pytest.raises(SpecError, match=r"^equilibrium.h: 'mm' is not the unit of h"):
        parse_spec(_spec('h = "12.4 cm"', 'h = "124 mm"'))


def test_equilibrium_is_proved_by_interval_arithmetic():
    """A rounded operating input is refused, also when it is within 1e-16 of the true one:
    the origin slab's proof needs f(x_eq, u_eq) = 0 exactly, and arb proves it is not."""
    for v in ("3.3", "3.3256340592359233"):
        with pytest.raises(SpecError, match=r"^dynamics.h: f\(x_eq, u_eq\) = \S+ \(proved "
                                            r"nonzero by interval arithmetic\)") as info:
            parse_spec(_spec('v = "a*sqrt(2*g*h)/kp"', f"v = {v}"))
        assert "write it as that expression" in str(info.value)
    # the heater of tests/specs, its operating power as the energy balance: exact
    heater = (ROOT / "tests" / "specs" / "heater.toml").read_text()
    assert "P0" in heater


def test_box_must_hold_the_equilibrium():
    with pytest.raises(SpecError, match=r"^region.h: \[13, 19.4\] does not contain the "
                                        r"equilibrium h = 12.4 in its interior"):
        parse_spec(_spec('h = ["4.4 cm", "19.4 cm"]', 'h = ["13 cm", "19.4 cm"]'))


def test_partition_is_shifted_too():
    """Explicit breakpoints and operating points are physical, like the box."""
    text = _spec("slabs = 5", 'breakpoints = ["4.4 - 0", 8.4, 10.4, 14.4, 19.4]\n'
                 'operating_points = [{ h = 6 }, { h = "9.4 cm" }, {}, { h = 16 }]')
    s = parse_spec(text)
    assert s.breakpoints == pytest.approx((-8.0, -4.0, -2.0, 2.0, 7.0), abs=1e-12)
    assert [op[0] for op in s.operating_points] == pytest.approx([-6.4, -3.0, 0.0, 3.6])


# ----------------------------------------------------------------------------- no table

BERGMAN = """
name = "bergman"
states = ["g", "x", "i"]
inputs = ["u"]
[parameters]
p1 = 0.028
p2 = 0.025
p3 = 0.000013
n = 0.093
gb = 81.0
ib = 15.0
vi = 12.0
[units]
g = "mg/dL"
i = "mU/L"
u = "mU/min"
time = "min"
[dynamics]
g = "-p1*(g - gb) - x*g"
x = "-p2*x + p3*(i - ib)"
i = "-n*(i - ib) + u/vi"
[region]
g = [51, 201]
x = [-0.01, 0.02]
i = [0, 60]
u = [0, 600]
[partition]
theta = { g = 1 }
slabs = 3
"""


def _table(msg: str) -> str:
    m = re.search(r"`(equilibrium = \{.*?\})`", msg)
    assert m, msg
    return m.group(1)


def test_box_missing_zero_names_an_equilibrium_and_the_table_to_add():
    """The Bergman glucose model around its basal state, as the issue tried it."""
    with pytest.raises(SpecError) as info:
        parse_spec(BERGMAN)
    msg = str(info.value)
    assert msg.startswith("region.g: [51, 201] does not contain 0 in its interior")
    assert "An equilibrium inside the box (root solve): g=" not in msg
    assert "An equilibrium inside the box (root solve): g = " in msg and "mg/dL" in msg
    table = _table(msg)
    # the suggestion is exact: with it the spec loads (the proof of f = 0 passes)
    s = parse_spec(table + "\n" + BERGMAN)
    eq = dict(s.equilibrium)
    assert 51 < eq["g"] < 201 and 0 < eq["u"] < 600
    assert all(lo < 0 < hi for lo, hi in zip(s.lower, s.upper))


def test_origin_not_an_equilibrium_names_one():
    path = ROOT / "tests" / "bad_specs" / "not_equilibrium.toml"
    with pytest.raises(SpecError) as info:
        load_spec(path)
    msg = str(info.value)
    assert msg.startswith("dynamics.x1: f(0,0) = 1, not 0: the origin must be an equilibrium")
    s = parse_spec(_table(msg) + "\n" + path.read_text())
    assert dict(s.equilibrium)["x2"] == -1.0


def test_no_equilibrium_in_the_box_says_so():
    with pytest.raises(SpecError, match="No equilibrium lies in the box: least squares"):
        load_spec(ROOT / "tests" / "bad_specs" / "region_no_zero.toml")


# ----------------------------------------------------------------------------- a design

@pytest.fixture(scope="module")
def tank(tmp_path_factory):
    """The physical tank, designed (15-40 s) and rendered, with its record."""
    out = tmp_path_factory.mktemp("tank") / "tank_physical"
    r = run("design", str(TANK), "-o", str(out), "--no-report", "-q", timeout=900)
    assert r.returncode == 0, r.stderr
    from ismpc_gen import design

    return out, design.load(out)


def test_the_record_carries_the_equilibrium_and_certify_re_derives_it(tank):
    out, d = tank
    system = d.data["system"]
    assert system["equilibrium"] == {"h": 12.4, "v": dict(load_spec(TANK).equilibrium)["v"]}
    assert system["time_unit"] == "s" and d.time == "s"
    r = run("certify", str(out))
    assert r.returncode == 0, r.stdout + r.stderr
    assert "certified for the plant" in r.stdout
    # an edited equilibrium is refused: it is not the spec text's
    tree = json.loads((out / "design.json").read_text())
    tree["system"]["equilibrium"]["v"] = 3.0
    (out.parent / "edited").mkdir(exist_ok=True)
    (out.parent / "edited" / "design.json").write_text(json.dumps(tree))
    r = run("certify", str(out.parent / "edited"), "--fast")
    assert r.returncode == 2 and "system.equilibrium" in r.stdout + r.stderr


def test_generated_python_takes_and_returns_physical_values(tank):
    out, d = tank
    import importlib.util

    path = out / "python" / "tank_physical_ismpc.py"
    spec = importlib.util.spec_from_file_location("tank_physical_ismpc_t", path)
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    h_eq, v_eq = mod.X_EQ[0], mod.U_EQ[0]
    assert (h_eq, v_eq) == tuple(d.xbar_eq)
    c = mod.Controller([h_eq])
    assert c.u == [v_eq]                       # u0 defaults to the equilibrium input
    for _ in range(5):                         # at the equilibrium it stays there
        assert c.step([h_eq]) == pytest.approx([v_eq], rel=0, abs=1e-12)
    assert c.status == mod.OK and c.du == pytest.approx([0.0], abs=1e-12)
    # a level above the set point lowers the pump voltage below the equilibrium's
    c = mod.Controller([14.0])
    u = [c.step([14.0])[0] for _ in range(20)]
    assert u[-1] < v_eq
    assert "physical" in mod.__doc__ and "X_EQ" in mod.__doc__
    # the reference with the generated interface agrees step for step
    ref = reference.controller(d, [14.0])
    for k in range(20):
        assert ref.step([14.0])[0] == u[k]


def test_vectors_are_physical_and_replay_in_python(tank):
    out, d = tank
    vec = render.load_vectors(out / "vectors" / "vectors.json")
    assert vec["equilibrium"] == list(d.xbar_eq)
    seg = vec["segments"][0]
    assert 4.4 < render.decode(seg["x0"])[0] < 19.4 and 0.32 < render.decode(seg["u0"])[0]
    import importlib.util

    path = out / "python" / "tank_physical_ismpc.py"
    spec = importlib.util.spec_from_file_location("tank_physical_ismpc_v", path)
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    count = 0
    for seg in vec["segments"]:
        ctl = mod.Controller(render.decode(seg["x0"]), render.decode(seg["u0"]))
        assert (ctl.status, ctl.outside) == (seg["init_status"], seg["init_outside"])
        for st in seg["steps"]:
            x = render.decode(st["x"])
            s = ctl.surface(x)
            u = ctl.step(x, render.decode([st["dt"]])[0])
            assert (ctl.status, ctl.region, ctl.outside) == (st["status"], st["region"],
                                                             st["outside"])
            for got, want in zip(s + u, render.decode(st["s"]) + render.decode(st["u"])):
                assert got == want or (math.isnan(got) and math.isnan(want)), (seg["label"])
            count += 1
    assert count >= 1000


def _need_gcc() -> str:
    import shutil

    gcc = shutil.which("gcc")
    if gcc is None:
        if os.environ.get("CI") == "true":
            pytest.fail("CI=true and gcc not found on PATH; apt-get install gcc")
        pytest.skip("gcc not found on PATH; apt-get install gcc")
    return gcc


EQUILIBRIUM_MAIN = r"""
#include <math.h>
#include <stdio.h>
#include "tank_physical_ismpc.h"
int main(void)
{
    tank_physical_ismpc_state st;
    tank_physical_ismpc_real x[1] = { TANK_PHYSICAL_ISMPC_X_EQ_H };
    tank_physical_ismpc_real u[1];
    int k, bad = 0;
    if (tank_physical_ismpc_init(&st, x, NULL) != TANK_PHYSICAL_ISMPC_OK) { return 2; }
    for (k = 0; k < 5; ++k) {
        int status = tank_physical_ismpc_step(&st, x, TANK_PHYSICAL_ISMPC_SAMPLE_TIME, u);
        double err = fabs((double)u[0] - (double)TANK_PHYSICAL_ISMPC_U_EQ_V);
        if (status != TANK_PHYSICAL_ISMPC_OK || err > 1e-5 * (double)TANK_PHYSICAL_ISMPC_U_EQ_V
            || st.u[0] != 0) { bad = 1; }
        printf("u = %.17g\n", (double)u[0]);
    }
    tank_physical_ismpc_get_u(&st, u);
    printf("region %d\n", tank_physical_ismpc_region((tank_physical_ismpc_real[2]){
        TANK_PHYSICAL_ISMPC_X_EQ_H, TANK_PHYSICAL_ISMPC_U_EQ_V }));
    return bad;
}
"""


@pytest.mark.toolchain
@pytest.mark.parametrize("precision", ["double", "single"])
def test_generated_c_returns_the_equilibrium_input_and_replays_the_vectors(tank, precision,
                                                                           tmp_path):
    out, d = tank
    gcc = _need_gcc()
    root = tmp_path / precision
    for rel, data in render.render(d, precision=precision).items():
        (root / rel).parent.mkdir(parents=True, exist_ok=True)
        (root / rel).write_bytes(data)
    cdir = root / "c"
    exe = root / "vec"
    subprocess.run([gcc, *WARN, "-O2", "-o", str(exe), str(cdir / "tank_physical_ismpc.c"),
                    str(cdir / "tank_physical_ismpc_test.c"), "-lm"], check=True,
                   capture_output=True, text=True)
    res = subprocess.run([str(exe)], capture_output=True, text=True, timeout=60)
    assert res.returncode == 0 and "PASS" in res.stdout, res.stdout[-2000:]
    (root / "eq.c").write_text(EQUILIBRIUM_MAIN)
    exe = root / "eq"
    subprocess.run([gcc, "-std=c99", "-Wall", "-O2", "-I", str(cdir), "-o", str(exe),
                    str(cdir / "tank_physical_ismpc.c"), str(root / "eq.c"), "-lm"],
                   check=True, capture_output=True, text=True)
    res = subprocess.run([str(exe)], capture_output=True, text=True, timeout=60)
    assert res.returncode == 0, res.stdout
    got = [float(v) for v in re.findall(r"u = (\S+)", res.stdout)]
    want = float(d.xbar_eq[1])
    tol = 1e-15 if precision == "double" else 1e-6
    assert got and all(abs(g - want) <= tol * want for g in got), (got, want)
    assert "region 2" in res.stdout          # the origin slab, from the physical point
    header = (cdir / "tank_physical_ismpc.h").read_text()
    assert "Physical coordinates:" in header and "#define TANK_PHYSICAL_ISMPC_PHYSICAL 1" in header
    assert re.search(r"#define TANK_PHYSICAL_ISMPC_X_EQ_H 12\.(4 |3999996f)", header)


def test_simulate_takes_physical_starts_and_prints_physical_values(tank):
    out, d = tank
    r = run("simulate", str(out), "--x0", "h=15 cm", "-q")
    assert r.returncode == 0, r.stderr
    assert "simulation from h=15 cm, v=3.32563 V" in r.stdout
    assert "|h - h_eq| <= 0.075 cm" in r.stdout and "final h=12.4 cm" in r.stdout
    from ismpc_gen import simulate as sim

    res = sim.simulate(d, "h=15cm", t_end=5.0)
    assert res.x0[0] == pytest.approx(15.0 - 12.4)
    assert res.x_physical[0, 0] == pytest.approx(15.0)
    again = sim.simulate(d, [15.0 - 12.4], t_end=5.0, physical=False)
    assert np.array_equal(again.x, res.x)
    # the sampled loop with the generated Python controller (physical) agrees with the
    # reference (deviations)
    cls = sim.load_generated_controller(out / "python" / "tank_physical_ismpc.py")
    gen = sim.simulate(d, "h=15", t_end=20.0, mode="sampled", controller=cls)
    ref = sim.simulate(d, "h=15", t_end=20.0, mode="sampled")
    np.testing.assert_allclose(gen.u, ref.u, rtol=1e-12, atol=1e-12)
