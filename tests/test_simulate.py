"""Closed-loop simulation: events, honesty at the box, sampled vs continuous, outputs.

The designs here are fixtures with a *hand-made* certificate: an LQR gain on the origin slab of
the augmented system (used on every slab), ``S = R2^T P`` from a Lyapunov solve of that closed
loop, and the set ``{xbar^T P xbar <= level}`` with ``level`` half the largest that fits in the
box. They are plausible, not certified; real designs are tested when ``generated/<name>/`` has
one. ``test_montecarlo`` and ``test_report`` import the builders from this module.
"""

from __future__ import annotations

import json
import math
from functools import cache
from pathlib import Path

import numpy as np
import pytest
import scipy.linalg as sla

from ismpc_gen import design as design_mod
from ismpc_gen import reference
from ismpc_gen import simulate as sim
from ismpc_gen.errors import InputError
from ismpc_gen.spec import parse_dynamics

ROOT = Path(__file__).resolve().parents[1]
PI = math.pi
PEND_PARAMS = [("g", "9.8"), ("M", "4"), ("m", "2"), ("l", "0.5"), ("a", "1/(M + m)")]
PEND_UNITS = {"x1": "rad", "x2": "rad/s", "u": "N"}     # as the spec declares them
PEND_DYN = {"x1": "x2", "x2": "(g*sin(x1) - a*m*l*x2**2*sin(2*x1)/2 - a*cos(x1)*u)"
                              "/(4*l/3 - a*m*l*cos(x1)**2)"}


def _pendulum_f(x1, x2, u):
    """The paper's pendulum written out by hand (g=9.8, M=4, m=2, l=0.5, a=1/6)."""
    g, m, l, a = 9.8, 2.0, 0.5, 1.0 / 6.0
    num = g * math.sin(x1) - a * m * l * x2 ** 2 * math.sin(2 * x1) / 2 - a * math.cos(x1) * u
    return np.array([x2, num / (4 * l / 3 - a * m * l * math.cos(x1) ** 2)])


def build(name, states, inputs, params, dyn, lower, upper, bps, ops, *, r=1e-6,
          level_scale=0.5, gamma=1.0, delta=0.02, sample_time=1e-3, checks=None, units=None):
    """A fixture design tree (layout of ``assemble.from_synthesis``) with an invariant set."""
    n, m = len(states), len(inputs)
    N = n + m
    symbols, exprs = parse_dynamics(states, inputs, params, [dyn[s] for s in states])
    import sympy as sp

    f = sp.Matrix(exprs)
    J = f.jacobian(sp.Matrix(symbols))
    fl, Jl = sp.lambdify(symbols, f, "numpy"), sp.lambdify(symbols, J, "numpy")
    theta = np.zeros(N)
    theta[0] = 1.0
    slabs = []
    for i, op in enumerate(ops):
        op = np.asarray(op, float)
        Jv, fv = np.array(Jl(*op), float), np.array(fl(*op), float).ravel()
        A, B = Jv[:, :n], Jv[:, n:]
        lo, hi = bps[i], bps[i + 1]
        origin = bool(lo <= 0.0 <= hi)
        C = np.zeros(n) if origin else fv - A @ op[:n] - B @ op[n:]
        slabs.append({"index": i, "lower": lo, "upper": hi, "theta": theta,
                      "operating_point": op, "contains_origin": origin, "A": A, "B": B, "C": C,
                      "Q": (2 * theta / (hi - lo)).reshape(1, N), "f": -(hi + lo) / (hi - lo),
                      "error_ratio": {"lower": 0.1, "upper": 0.11},
                      "error_abs": None if origin else {"lower": 0.2, "upper": 0.21},
                      "eps": {"f": 0.0, "g": 0.0}})
    lower, upper = np.asarray(lower, float), np.asarray(upper, float)
    h = (upper - lower) / 2
    o = next(s for s in slabs if s["contains_origin"])
    Aa = np.zeros((N, N))
    Aa[:n, :n], Aa[:n, n:] = o["A"], o["B"]
    Ba = np.vstack([np.zeros((n, m)), np.eye(m)])
    X = sla.solve_continuous_are(Aa, Ba, np.diag(1 / h ** 2), r * np.eye(m))
    K = -(Ba.T @ X) / r
    P = sla.solve_continuous_lyapunov((Aa + Ba @ K).T, -np.diag(1 / h ** 2))
    P = (P + P.T) / 2
    level = float(np.min(h ** 2 / np.diag(np.linalg.inv(P)))) * level_scale
    L = len(slabs)
    chk = checks or [{"label": "lemma1.origin", "slab": None, "value": -1.0}]
    data = {
        "schema": design_mod.SCHEMA,
        "system": {"name": name, "states": list(states), "inputs": list(inputs),
                   "spec_sha256": "0" * 64,
                   "parameters": [{"name": k, "expr": e} for k, e in params],
                   "dynamics": dict(dyn), **({"units": units} if units else {})},
        "region": {"lower": lower, "upper": upper},
        "partition": {"theta": theta, "breakpoints": np.asarray(bps, float)},
        "slabs": slabs,
        "bounds": {"mode": "explicit", **{k: {"value": 0.0, "lower": None, "upper": None,
                                              "method": "explicit"}
                                          for k in ("eps_f0", "eps_f", "eps_g")}},
        "gains": {"K": [K] * L, "D": [np.zeros(m)] * L, "S": P[n:, :], "gamma": gamma,
                  "delta": delta, "alpha": [0.0] * L, "upsilon_coeff": [0.0] * L,
                  "sample_time": sample_time},
        "certificate": {"scaling": h, "margin": 1e-6,
                        "lemma1": {"W": np.linalg.inv(X), "H": [K @ np.linalg.inv(X)] * L,
                                   "lambda": [None] * L, "max_eig": chk},
                        "theorem2": {"P": P, "eta0": 1.0, "eta": [None] * L,
                                     "eps": [[0.0, 0.0]] * L, "max_eig": []},
                        "invariant_set": {"P": P, "level": level,
                                          "axis_intercepts": np.sqrt(level / np.diag(P)),
                                          "extent": np.sqrt(level * np.diag(np.linalg.inv(P))),
                                          "max_eig": []}},
        "provenance": {"tool": "ismpc-gen", "solver": "fixture", "sdp_count": 0,
                       "attempts": [], "options": {}},
    }
    return design_mod.from_dict(json.loads(design_mod.dumps(data)))


@cache
def pendulum(level_scale: float = 0.5):
    """The paper's pendulum and slabs, with the fixture gains."""
    bps = [-PI / 2, -5 * PI / 12, -PI / 3, PI / 3, 5 * PI / 12, PI / 2]
    ops = [[x, 0, 0] for x in (-13 * PI / 30, -PI / 3, 0, PI / 3, 13 * PI / 30)]
    return build("pendulum", ("x1", "x2"), ("u",), PEND_PARAMS, PEND_DYN,
                 [-PI / 2, -3, -300], [PI / 2, 3, 300], bps, ops, level_scale=level_scale,
                 units=PEND_UNITS)


@cache
def chua():
    """Chua's circuit (FACTS.md parameters), 13 uniform slabs on x1, u in [-50, 50]."""
    params = [("C1", "1/10.4"), ("L", "1/16.5"), ("a", "-1.16"), ("c", "0.041")]
    dyn = {"x1": "((x2 - x1) - (a*x1 + c*x1**3) - u)/C1", "x2": "(x1 - x2) - x3",
           "x3": "x2/L"}
    bps = list(np.linspace(-5, 5, 14))
    ops = [[(bps[i] + bps[i + 1]) / 2, 0, 0, 0] for i in range(13)]
    return build("chua", ("x1", "x2", "x3"), ("u",), params, dyn, [-5, -5, -5, -50],
                 [5, 5, 5, 50], bps, ops)


def certified_x1(design, fraction=0.9):
    """A start on the x1 axis at ``fraction`` of the largest certified |x1(0)|."""
    inv = design.data["certificate"]["invariant_set"]
    a = math.sqrt(inv["level"] / inv["P"][0][0])
    x0 = np.zeros(design.n)
    x0[0] = fraction * a
    return x0


def real_design(name):
    p = ROOT / "generated" / name / "design.json"
    if not p.exists():
        pytest.skip(f"no committed design {p}")
    return design_mod.load(p)


# ----------------------------------------------------------------------------- parsing

UNITS = {"x1": "rad", "x2": "rad"}


def test_parse_assignments_units_and_defaults():
    got = sim.parse_assignments("x1=82deg, x2=-0.5rad", ("x1", "x2"), units=UNITS)
    assert got == {"x1": pytest.approx(math.radians(82)), "x2": -0.5}
    assert sim.parse_assignments("x2=1e-3", ("x1", "x2")) == {"x2": 1e-3}
    assert sim.parse_assignments("", ("x1",)) == {}
    assert sim.parse_assignments("p=5 MPa", ("p",), units={"p": "MPa"}) == {"p": 5.0}


@pytest.mark.parametrize("text, message", [
    ("x3=1", r"--x0: unknown variable 'x3'; expected one of x1, x2"),
    ("x1=82dg", r"--x0: x1: 'dg' is not the unit of x1 \(\[units\] declares x1 = 'rad'\)"),
    ("x1=a1", r"--x0: x1: cannot read 'a1' as a number"),
    ("x1", r"--x0: expected NAME=VALUE, got 'x1'"),
    ("x1=1,x1=2", r"--x0: x1 is given twice"),
])
def test_parse_assignments_errors_name_the_field(text, message):
    with pytest.raises(InputError, match=message):
        sim.parse_assignments(text, ("x1", "x2"), units=UNITS)


@pytest.mark.parametrize("text, units, message", [
    ("p=5deg", {"p": "MPa"}, r"--x0: p: 'deg' is not the unit of p \(\[units\] declares "
                             r"p = 'MPa'\)\. Give p in MPa, or as a plain number"),
    ("p=5 kPa", {"p": "MPa"}, r"'kPa' is not the unit of p"),
    ("x=82deg", {}, r"--x0: x: '82deg' has the unit 'deg', but the spec declares no unit for x"),
])
def test_parse_assignments_refuses_any_other_unit(text, units, message):
    """Issue 27: "p=5deg" for a pressure in MPa was silently read as 0.0873."""
    with pytest.raises(InputError, match=message):
        sim.parse_assignments(text, tuple(text.split("=")[:1]), units=units)


def test_bad_arguments_are_input_errors():
    d = pendulum()
    with pytest.raises(InputError, match=r"--mode: unknown mode 'fast'"):
        sim.simulate(d, [0.1, 0], mode="fast")
    with pytest.raises(InputError, match=r"--x0: expected 2 values \(x1, x2\), got 3"):
        sim.simulate(d, [0.1, 0, 0])
    with pytest.raises(InputError, match=r"--t-end: t_end must be a positive number"):
        sim.simulate(d, [0.1, 0], t_end=-1)


# ----------------------------------------------------------------------------- the plant

def test_plant_matches_the_paper_equations():
    plant = sim.Plant(pendulum())
    rng = np.random.default_rng(3)
    for _ in range(20):
        xb = rng.uniform([-1.5, -3, -300], [1.5, 3, 300])
        np.testing.assert_allclose(plant.f(xb), _pendulum_f(*xb), rtol=1e-12, atol=1e-12)
        # The Jacobian against central differences of the hand-written f.
        J = np.column_stack([(_pendulum_f(*(xb + e)) - _pendulum_f(*(xb - e))) / 2e-6
                             for e in np.eye(3) * 1e-6])
        np.testing.assert_allclose(plant.jacobian(xb), J, rtol=1e-5, atol=1e-6)


def test_plant_rows_are_the_plant_at_each_row():
    """The NumPy form the Monte Carlo's batch integrator evaluates, against the scalar one."""
    plant = sim.Plant(pendulum())
    rows = np.random.default_rng(4).uniform([-1.5, -3, -300], [1.5, 3, 300], size=(9, 3))
    np.testing.assert_allclose(plant.f_rows(rows), [plant.f(xb) for xb in rows],
                               rtol=1e-14, atol=1e-14)
    out = np.full((9, 5), 7.0)
    assert plant.f_rows(rows, out=out) is out and np.all(out[:, 2:] == 7.0)


# ----------------------------------------------------------------------------- continuous

def test_start_inside_the_certified_set_stays_converges_and_slides():
    d = pendulum()
    x0 = certified_x1(d)
    r = sim.simulate(d, x0, t_end=6.0)
    assert r.status == "completed" and r.left_region is None
    xb = np.hstack([r.x, r.u])
    assert np.all(xb >= d.lower) and np.all(xb <= d.upper)
    assert r.converged_time is not None and r.converged_time < 6.0
    assert np.all(np.abs(r.final_state) < r.tolerances["x_abs"])
    # s(0) = 0 and the smoothed sign keeps it inside the boundary layer throughout.
    assert r.s[0] == pytest.approx(0.0, abs=1e-15)
    assert r.max_abs_s < r.tolerances["s"] and r.sliding_time == 0.0
    # s as recorded is S (xbar - xbar0) - I: re-derive I by integrating surface_rate (of the
    # continuous law: the step's one-sample corrections are not in a continuous run)
    c = reference.constants(d, step=False)
    rates = np.array([reference.surface_rate(c, int(i), z) for i, z in zip(r.region, xb)])
    integral = np.concatenate([[0.0], np.cumsum(0.5 * (rates[1:] + rates[:-1]).ravel()
                                                * np.diff(r.t))])
    s_again = (xb - xb[0]) @ d.S.ravel() - integral
    assert np.max(np.abs(s_again - r.s.ravel())) < 0.02 * r.max_abs_s  # trapezoid error


def test_continuous_mode_integrates_the_law_not_the_sampled_step():
    """The continuous run is eqs. nonl + cont + resurf with the design's K_i, D_i and the
    integrand S [Abar_i; K_i], S [C_i; D_i]: not the step's gains H_i K_i (gains.input_hold)
    nor its one-sample drift dM_i, which belong to a sample of the design's dt. Checked
    against an independent integration of the law on the origin slab."""
    from scipy.integrate import solve_ivp

    d = design_mod.load(Path(__file__).parent.parent / "generated" / "pendulum" / "design.json")
    law, step = reference.constants(d, step=False), reference.constants(d)
    S = np.asarray(d.S, float)
    for i, sl in enumerate(d.slabs):
        assert np.array_equal(law.K[i], sl.K) and np.array_equal(law.D[i], sl.D)
        rows = np.vstack([np.hstack([sl.A, sl.B]), sl.K])
        assert np.array_equal(law.M[i], reference.matmul(S, rows))
    assert any(not np.array_equal(a, b) for a, b in zip(law.K, step.K))   # H_i != I here
    x0 = np.zeros(d.n)
    x0[0] = 0.1 * d.invariant_set.axis_intercepts[0]
    t_end = 0.05
    r = sim.simulate(d, x0, t_end=t_end, rtol=1e-11, atol=1e-13)
    assert r.status == "completed" and set(np.asarray(r.region).tolist()) == {d.origin_slab}
    plant = sim.Plant(d)
    n, m = d.n, d.m
    xb0 = np.concatenate([x0, np.zeros(m)])

    def rhs(c):
        def f(t, z):
            xb, integral = z[:n + m], z[n + m:]
            sv = S @ (xb - xb0) - integral
            return np.concatenate([plant.f(xb), reference.udot(c, d.origin_slab, xb, sv),
                                   reference.surface_rate(c, d.origin_slab, xb)])
        return f

    z0 = np.concatenate([xb0, np.zeros(m)])
    ends = {name: solve_ivp(rhs(c), (0.0, t_end), z0, method="Radau", rtol=1e-11,
                            atol=1e-13).y[:n + m, -1] for name, c in (("law", law), ("step", step))}
    got = np.concatenate([r.final_state, r.final_input])
    off_law = float(np.max(np.abs(got - ends["law"])))
    off_step = float(np.max(np.abs(got - ends["step"])))
    assert off_law < 1e-7 and off_step > 100 * off_law, (off_law, off_step)


@pytest.mark.parametrize("deg", [82.0, 88.0])
def test_pendulum_far_out_reports_leaving_the_box_with_a_time(deg):
    d = pendulum()
    r = sim.simulate(d, f"x1={deg}deg", t_end=5.0)
    assert r.status == "left_region"
    assert r.left_region["bound"] == "x1 upper"
    t_out = r.left_region["time"]
    assert 0.0 < t_out < 5.0
    # The run stops at the exit, on the face, and nothing was clipped before it.
    assert r.t[-1] == pytest.approx(t_out)
    assert r.final_state[0] == pytest.approx(PI / 2, abs=1e-9)
    assert np.all(r.x[:, 0] <= PI / 2 + 1e-9)
    assert r.converged_time is None
    # Located precisely: just before the exit the same run is still inside.
    before = sim.simulate(d, f"x1={deg}deg", t_end=t_out - 1e-4)
    assert before.left_region is None and before.x[-1, 0] < PI / 2


def test_physics_no_admissible_input_holds_82_degrees():
    """FACTS.md: holding x1 at rest needs u > g tan(x1)/a, above 300 at 82 deg."""
    need = 9.8 * math.tan(math.radians(82)) * 6.0
    assert need > 300
    d = pendulum()
    r = sim.simulate(d, "x1=82deg")
    assert r.left_region is not None


@pytest.mark.parametrize("x0, path", [([1.1, -1.0], [2]), ([1.0, 1.0], [3, 4])])
def test_region_switch_events_sit_on_the_breakpoints(x0, path):
    d = pendulum()
    r = sim.simulate(d, x0, t_end=3.0)
    assert [w["to"] for w in r.switches] == path
    for w in r.switches:
        k = int(np.argmin(np.abs(r.t - w["time"])))
        assert r.t[k] == pytest.approx(w["time"], abs=1e-12)
        b = d.breakpoints[max(w["from"], w["to"])]
        assert d.theta @ np.concatenate([r.x[k], r.u[k]]) == pytest.approx(b, abs=1e-8)
        assert abs(w["from"] - w["to"]) == 1
    # Between switches the recorded region is the slab of the state.
    c = reference.constants(d)
    inner = [k for k in range(len(r.t))
             if min(abs(r.t[k] - w["time"]) for w in r.switches) > 1e-9]
    for k in inner:
        assert reference.locate(c, np.concatenate([r.x[k], r.u[k]]))[0] == r.region[k]


def test_sliding_and_converged_times_are_last_crossings():
    d = pendulum()
    x0 = certified_x1(d)
    base = sim.simulate(d, x0, t_end=4.0)
    tol = 0.3 * base.max_abs_s
    r = sim.simulate(d, x0, t_end=4.0, s_tol=tol, x_tol=1e-3)
    half = (d.upper - d.lower)[:d.n] / 2
    assert r.tolerances["x_abs"] == pytest.approx(list(1e-3 * half))
    # each state against its own tolerance: the largest |x_k| / (1e-3 h_k)
    sn, xn = np.abs(r.s[:, 0]), np.max(np.abs(r.x) / (1e-3 * half), axis=1)
    assert r.sliding_time is not None and r.sliding_time > 0
    assert np.all(sn[r.t > r.sliding_time + 1e-12] <= tol * (1 + 1e-6))
    assert np.any(sn[r.t < r.sliding_time] > tol)
    assert r.converged_time is not None
    assert np.all(xn[r.t > r.converged_time + 1e-12] <= 1 + 1e-6)
    assert np.any(xn[r.t < r.converged_time] > 1)
    short = sim.simulate(d, x0, t_end=0.2, x_tol=1e-3)
    assert short.converged_time is None and short.status == "completed"


def test_start_outside_the_box_is_reported_at_time_zero():
    r = sim.simulate(pendulum(), [0.0, 3.5])
    assert r.left_region == {"time": 0.0, "bound": "x2 upper"}
    assert r.status == "left_region" and len(r.t) == 1


def test_chua_paper_start_and_methods_agree():
    d = chua()
    rr = sim.simulate(d, [4.0, 0.0, 1.0], t_end=3.0, t_eval=[3.0])
    for method in ("BDF", "LSODA"):
        rb = sim.simulate(d, [4.0, 0.0, 1.0], t_end=3.0, method=method, rtol=1e-9)
        assert rr.status == rb.status == "completed"
        assert rr.switches and [w["to"] for w in rr.switches] == [w["to"] for w in rb.switches]
        np.testing.assert_allclose([w["time"] for w in rr.switches],
                                   [w["time"] for w in rb.switches], rtol=1e-6)
        np.testing.assert_allclose(rr.final_state, rb.final_state, rtol=1e-5, atol=1e-6)


def test_two_inputs_and_theta_over_inputs(mimo_design):
    r = sim.simulate(mimo_design, [0.5, -1.0], t_end=2.0)
    assert r.x.shape[1] == 2 and r.u.shape[1] == 2 and r.s.shape[1] == 2
    assert r.status in ("completed", "left_region")


# ----------------------------------------------------------------------------- sampled

def test_sampled_approaches_continuous_with_first_order():
    d = pendulum()
    x0 = certified_x1(d)
    T = 0.5
    ref = sim.simulate(d, x0, t_end=T, rtol=1e-11, atol=1e-12)
    errs = []
    dts = (4e-3, 2e-3, 1e-3, 5e-4)
    for dt in dts:
        r = sim.simulate(d, x0, t_end=T, mode="sampled", sample_time=dt)
        assert r.status == "completed" and r.t[-1] == pytest.approx(T)
        errs.append(float(np.linalg.norm(r.x[-1] - ref.final_state)))
    orders = [math.log2(a / b) for a, b in zip(errs, errs[1:])]
    assert all(b < a for a, b in zip(errs, errs[1:]))
    assert all(0.8 < p < 1.2 for p in orders), orders   # ZOH + forward Euler: order 1


def test_sampled_mode_is_the_reference_controller():
    d = pendulum()
    x0 = certified_x1(d)
    r = sim.simulate(d, x0, t_end=0.05, mode="sampled", sample_time=1e-3)
    ctrl = reference.Controller(d, x0)
    for k in range(len(r.t) - 1):
        s = ctrl.surface(r.x[k])
        np.testing.assert_allclose(r.s[k], s, rtol=1e-12, atol=1e-15)
        u = ctrl.step(r.x[k], 1e-3)
        np.testing.assert_allclose(r.u[k + 1], u, rtol=1e-12)


def test_sampled_warns_when_the_input_loop_is_unstable():
    d = pendulum()
    G = float(d.slabs[0].K[0, 2])
    dt = 1.5 * 2.0 / abs(G)
    assert not sim.sampled_loop_warnings(d, 0.5 * 2.0 / abs(G))
    r = sim.simulate(d, [0.05, 0.0], t_end=10 * dt, mode="sampled", sample_time=dt)
    assert any("sampled input loop of slab 0 is unstable" in w for w in r.warnings)
    assert r.summary()["warnings"] == list(r.warnings)


def test_sampled_leaves_the_box_with_a_located_time():
    d = pendulum()
    r = sim.simulate(d, "x1=88deg", mode="sampled", sample_time=1e-3)
    c = sim.simulate(d, "x1=88deg")
    assert r.left_region["bound"] == "x1 upper"
    assert r.final_state[0] == pytest.approx(PI / 2, abs=1e-9)
    assert r.left_region["time"] == pytest.approx(c.left_region["time"], abs=5e-3)


# ----------------------------------------------------------------------------- outputs

def test_summary_json_matches_the_events_and_is_deterministic(tmp_path):
    d = pendulum()
    r = sim.simulate(d, "x1=60deg", t_end=3.0)
    paths = sim.write_outputs(r, d, tmp_path / "a")
    again = sim.write_outputs(sim.simulate(d, "x1=60deg", t_end=3.0), d, tmp_path / "b")
    for key in paths:
        assert paths[key].read_bytes() == again[key].read_bytes(), key
    text = paths["summary"].read_text()
    tree = json.loads(text)
    rnd = 0.5 * 10.0 ** (1 - sim.COMPUTED_DIGITS)     # computed numbers are rounded to these
    assert list(tree) == sorted(tree)
    for key in ("left_region", "sliding_time", "converged_time", "max_abs_u", "max_abs_s",
                "final_state", "mode"):
        assert key in tree
    if r.left_region is None:
        assert tree["left_region"] is None
    else:
        assert tree["left_region"]["bound"] == r.left_region["bound"]
        assert tree["left_region"]["time"] == pytest.approx(r.left_region["time"], rel=rnd)
    for key in ("sliding_time", "converged_time"):
        v = getattr(r, key)
        assert (tree[key] is None) == (v is None)
        if v is not None:
            assert tree[key] == pytest.approx(v, rel=rnd)
    assert tree["max_abs_u"] == pytest.approx(np.max(np.abs(r.u)), rel=rnd)
    for got, want, tol in zip(tree["final_state"], r.x[-1], r.tolerances["x_abs"]):
        assert got == pytest.approx(want, rel=rnd, abs=sim.NOISE_FLOOR * tol)
    assert tree["region_switches"] == len(r.switches)
    assert tree["mode"] == "continuous"
    for key in ("states", "input", "surface", "phase"):
        assert paths[key].read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
        assert b"matplotlib" not in paths[key].read_bytes()


# ----------------------------------------------------------------------------- real designs

@pytest.mark.slow
def test_committed_pendulum_design_from_82_and_88_degrees():
    d = real_design("pendulum_paper")          # the paper's box: |u| <= 300
    for deg in (82, 88):
        r = sim.simulate(d, f"x1={deg}deg")
        assert r.left_region is not None, f"{deg} deg should leave X x U with |u| <= 300"
        assert 0 < r.left_region["time"] <= 5.0


def test_sampled_with_the_generated_python_module_matches_the_reference(tmp_path):
    from ismpc_gen import render

    d = pendulum()
    files = render.render(d)
    rel = next(k for k in sorted(files) if k.startswith("python/") and k.endswith(".py"))
    path = tmp_path / Path(rel).name
    path.write_bytes(files[rel])
    Generated = sim.load_generated_controller(path)
    x0 = certified_x1(d)
    ref = sim.simulate(d, x0, t_end=0.3, mode="sampled")
    gen = sim.simulate(d, x0, t_end=0.3, mode="sampled", controller=Generated)
    np.testing.assert_allclose(gen.u, ref.u, rtol=1e-12, atol=1e-12)
    np.testing.assert_allclose(gen.x, ref.x, rtol=1e-12, atol=1e-14)
    with pytest.raises(InputError, match=r"controller: .* defines no Controller class"):
        empty = tmp_path / "empty.py"
        empty.write_text("x = 1\n")
        sim.load_generated_controller(empty)


@pytest.mark.slow
@pytest.mark.parametrize("name", ["chua", "pendulum"])
def test_committed_design_converges_from_a_certified_start(name):
    d = real_design(name)
    if not d.data["certificate"].get("invariant_set"):
        pytest.skip(f"{name} has no certified set")
    r = sim.simulate(d, certified_x1(d), t_end=30.0)
    assert r.stayed and r.converged_time is not None, r.message


@pytest.mark.slow
def test_committed_chua_sampled_stability_warning_follows_its_input_loop():
    d = real_design("chua")
    G = max(abs(np.linalg.eigvals(s.K[:, d.n:])).max() for s in d.slabs)
    ok = sim.simulate(d, [1.0, 0.0, 0.0], t_end=0.05, mode="sampled")
    assert d.sample_time * G < 2 and not ok.warnings
    bad = sim.simulate(d, [1.0, 0.0, 0.0], t_end=1.0, mode="sampled", sample_time=3.0 / G)
    assert any("sampled input loop" in w and "unstable" in w for w in bad.warnings)
