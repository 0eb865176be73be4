"""Units that mean something (issue 27): a bound carries its [units] unit (or deg for rad,
converted exactly), ``--x0`` refuses any other unit, ``[units]`` names the time unit, the
default horizon follows the design's decay, convergence is judged per variable, and every
warning says what to do."""

from __future__ import annotations

import math
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from ismpc_gen import simulate as sim
from ismpc_gen.errors import InputError, SpecError
from ismpc_gen.spec import load_spec, parse_spec

ROOT = Path(__file__).resolve().parent.parent
PENDULUM = (ROOT / "ismpc_gen" / "examples" / "pendulum.toml").read_text()


def run(*args, cwd=None, timeout=900):
    env = dict(os.environ, PYTHONPATH=str(ROOT))
    return subprocess.run([sys.executable, "-m", "ismpc_gen.cli", *args], capture_output=True,
                          text=True, cwd=cwd or ROOT, env=env, timeout=timeout)


def _pendulum(old: str, new: str) -> str:
    assert old in PENDULUM, old
    return PENDULUM.replace(old, new, 1)


# ----------------------------------------------------------------------------- bounds

def test_a_bound_in_deg_for_a_variable_in_rad_is_converted_exactly():
    """`["-20 deg", "20 deg"]` was `invalid syntax`; now it is -pi/9 .. pi/9 exactly."""
    assert '[units]\nx1 = "rad"' in PENDULUM
    s = parse_spec(_pendulum('x1 = ["-pi/4", "pi/4"]', 'x1 = ["-45 deg", "45deg"]'))
    assert s.lower[0] == -math.pi / 4 and s.upper[0] == math.pi / 4
    assert s.lower == load_spec("pendulum").lower
    s = parse_spec(_pendulum('x1 = ["-pi/4", "pi/4"]', 'x1 = ["-20 deg", "20 deg"]')
                   .replace("slabs = 17", 'breakpoints = ["-pi/9", "-pi/18", "pi/18", "pi/9"]\n'
                            'operating_points = [{ x1 = "-15 deg" }, {}, { x1 = "15 deg" }]'))
    assert s.upper[0] == math.pi / 9
    assert s.operating_points[2][0] == pytest.approx(math.radians(15), rel=1e-15)
    # the declared unit itself is accepted (and changes nothing)
    s = parse_spec(_pendulum("x2 = [-1.5, 1.5]", 'x2 = ["-1.5 rad/s", "1.5 rad/s"]'))
    assert (s.lower[1], s.upper[1]) == (-1.5, 1.5)
    # a literal's exponent is not a unit ("1.4e-3 m^3/s" was read as 1.4 in 'e-3 m^3/s')
    s = parse_spec(_pendulum("x2 = [-1.5, 1.5]", 'x2 = ["-15e-1 rad/s", "1.5E+0rad/s"]'))
    assert (s.lower[1], s.upper[1]) == (-1.5, 1.5)


@pytest.mark.parametrize("bound, message", [
    ('x2 = ["-3 m/s", "3 rad/s"]', r"^region.x2\[0\]: 'm/s' is not the unit of x2: \[units\] "
                                   r"declares x2 = 'rad/s'\. Write the value in rad/s"),
    ('x2 = ["-3 deg", "3 deg"]', r"^region.x2\[0\]: 'deg' is not the unit of x2"),
    ('x1 = ["-2 m", "2"]', r"^region.x1\[0\]: 'm' is not the unit of x1: \[units\] declares "
                           r"x1 = 'rad'\. Write the value in rad or deg"),
])
def test_a_bound_in_another_unit_is_refused(bound, message):
    key = bound.split(" = ")[0]
    old = {"x1": 'x1 = ["-pi/4", "pi/4"]', "x2": "x2 = [-1.5, 1.5]"}[key]
    with pytest.raises(SpecError, match=message):
        parse_spec(_pendulum(old, bound))


def test_a_unit_without_a_units_entry_is_refused():
    chua = load_spec("chua").source
    assert "[units]" not in chua
    old = next(line for line in chua.splitlines() if line.startswith("x1 = ["))
    with pytest.raises(SpecError, match=r"x1 has no unit in \[units\], so '-5 V' cannot carry one"):
        parse_spec(chua.replace(old, 'x1 = ["-5 V", 5]', 1))


def test_units_may_name_the_time_unit():
    s = parse_spec(_pendulum('[units]\n', '[units]\ntime = "min"\n'))
    assert s.time_unit == "min" and "time" not in dict(s.units)
    assert load_spec("pendulum").time_unit == ""
    with pytest.raises(SpecError, match=r"^units.time: 'min\?' is not a unit string"):
        parse_spec(_pendulum('[units]\n', '[units]\ntime = "min?"\n'))
    with pytest.raises(SpecError, match=r"Known: x1, x2, u, and time"):
        parse_spec(_pendulum('[units]\n', '[units]\ntyme = "min"\n'))


# ----------------------------------------------------------------------------- --x0

def test_x0_accepts_the_declared_unit_or_deg_for_rad_and_refuses_any_other():
    units = {"x1": "rad", "x2": "rad/s", "p": "MPa"}
    names = ("x1", "x2", "p")
    got = sim.parse_assignments("x1=82deg,x2=0.5 rad/s,p=5MPa", names, units=units)
    assert got == {"x1": pytest.approx(math.radians(82)), "x2": 0.5, "p": 5.0}
    with pytest.raises(InputError, match=r"^--x0: p: 'deg' is not the unit of p"):
        sim.parse_assignments("p=5deg", names, units=units)
    with pytest.raises(InputError, match=r"^--x0: x2: 'deg' is not the unit of x2"):
        sim.parse_assignments("x2=5deg", names, units=units)


def _design(name: str):
    from ismpc_gen import design

    return design.load(ROOT / "generated" / name)


def test_simulate_refuses_a_foreign_unit_with_exit_2():
    r = run("simulate", "generated/pendulum", "--x0", "x1=0.1 m", "-q")
    assert r.returncode == 2, r.stderr
    lines = [ln for ln in r.stderr.splitlines() if ln.startswith("ismpc-gen: error:")]
    assert lines == ["ismpc-gen: error: --x0: x1: 'm' is not the unit of x1 ([units] declares "
                     "x1 = 'rad'). Give x1 in rad or deg, or as a plain number (in rad); no "
                     "other unit is converted"]


# ----------------------------------------------------------------------------- horizon

def test_the_default_horizon_follows_the_certified_decay_and_is_printed():
    d = _design("pendulum")
    nu = min(d.data["certificate"]["implemented"]["constants"]["decay"])
    t, note = sim.default_horizon(d)
    assert t == pytest.approx(1.5 * 2 * math.log(100) / nu, rel=0.02)
    assert f"nu = {nu:.3g}/s" in note and "--t-end sets another" in note
    r = sim.simulate(d, [0.05, 0.0])
    assert r.t_end == t and r.t_end_note == note
    assert f"t_end = {t:g} s ({note})" in sim.summary_lines(r, d)[0]
    # a slow plant gets a long horizon: the "not converged" at the default 5 s
    chua = _design("chua")
    assert sim.default_horizon(chua)[0] > 5.0


def test_a_marginal_certified_decay_does_not_set_a_horizon_of_a_million_seconds():
    """A certified decay far below the loop's own speed (a certificate with little margin) is a
    lower bound of the rate, not the rate: the horizon follows the nominal closed loop's
    slowest mode (NOMINAL_SHARE of it) instead, and says so."""
    import json

    from ismpc_gen import design as design_mod

    d = _design("pendulum")
    tree = json.loads(d.to_json())
    consts = tree["certificate"]["implemented"]["constants"]
    consts["decay"] = [5.6e-6 for _ in consts["decay"]]
    slow = design_mod.from_dict(tree)
    lam = min(-max(np.linalg.eigvals(np.block([[s.A, s.B], [s.K]])).real) for s in d.slabs)
    floor = sim.NOMINAL_SHARE * 2.0 * lam
    t, note = sim.default_horizon(slow)
    assert t == pytest.approx(1.5 * 2 * math.log(100) / floor, rel=0.02)
    assert t < 1e3 < 1.5 * 2 * math.log(100) / 5.6e-6
    assert "the certified decay is slower" in note
    # a certified decay above that floor is kept as it is
    assert sim.default_horizon(d)[1].count("certificate.implemented") == 1


def test_the_horizon_and_the_times_are_in_the_spec_time_unit():
    d = _design("pendulum")
    import json

    from ismpc_gen import design as design_mod

    tree = json.loads(d.to_json())
    tree["system"]["time_unit"] = "min"
    dm = design_mod.from_dict(tree)
    assert dm.time == "min"
    t, note = sim.default_horizon(dm)
    assert "/min" in note
    r = sim.simulate(dm, [0.05, 0.0], t_end=1.0)
    lines = "\n".join(sim.summary_lines(r, dm))
    assert "t_end = 1 min" in lines and " s\n" not in lines + "\n"


# ----------------------------------------------------------------------------- convergence

def test_convergence_is_judged_per_variable_not_by_a_norm_across_units():
    """The issue's hydraulic cylinder: a norm of half-widths in m and in N made the position
    tolerance larger than its start. Here each state has its own: 1% of its half-width."""
    d = _design("pendulum")
    half = (d.upper - d.lower)[:d.n] / 2
    r = sim.simulate(d, [0.05, 0.0], t_end=6.0)
    assert r.tolerances["x"] == 0.01
    assert r.tolerances["x_abs"] == pytest.approx(list(0.01 * half))
    after = r.t > r.converged_time + 1e-12
    assert np.all(np.abs(r.x[after]) <= 0.01 * half * (1 + 1e-6))
    before = r.t < r.converged_time - 1e-12
    assert np.any(np.max(np.abs(r.x[before]) / (0.01 * half), axis=1) > 1)
    # a start within the old norm tolerance (1% of ||half||) but not within its own variable's
    old = 0.01 * float(np.linalg.norm(half))
    assert 0.01 * half[0] < 0.9 * old
    s = sim.simulate(d, [0.9 * old, 0.0], t_end=0.001)
    assert s.converged_time is None


# ----------------------------------------------------------------------------- warnings

def test_no_sampled_loop_warning_where_the_implemented_loop_is_certified():
    d = _design("pendulum")
    imp = d.certificate.implemented
    assert imp.holds and imp.max_sample_time > d.sample_time
    assert sim.sampled_loop_warnings(d, d.sample_time) == []
    assert sim.sampled_loop_warnings(d, imp.max_sample_time) == []
    for w in sim.sampled_loop_warnings(d, 50 * imp.max_sample_time, 100.0):
        assert "consider" in w


def test_the_explicit_eps_warnings_are_one_line_with_an_action():
    r = run("simulate", "generated/pendulum_paper", "--x0", "x1=0.05", "--t-end", "0.01", "-q")
    warnings = [ln for ln in r.stderr.splitlines() if "warning" in ln]
    assert len(warnings) == 1, r.stderr
    assert "slabs 0, 1, 2, 3, 4" in warnings[0] and 'bounds = "certified"' in warnings[0]
