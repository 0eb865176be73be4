"""The certificate of the implemented loop (``ismpc_gen.implemented``) against the plant."""

from __future__ import annotations

import copy
import json
from pathlib import Path

import numpy as np
import pytest
import sympy as sp

from ismpc_gen import design as design_mod
from ismpc_gen import implemented, prove
from ismpc_gen import simulate as sim

ROOT = Path(__file__).resolve().parent.parent
CHUA = ROOT / "generated" / "chua"


@pytest.fixture(scope="module")
def chua() -> dict:
    return json.loads((CHUA / "design.json").read_text())


def test_record_is_rederived(chua):
    stored = chua["certificate"]["implemented"]
    again = implemented.certificate(chua)
    assert json.loads(json.dumps(again)) == stored
    assert all(c.ok for c in implemented.checks(chua))
    # the continuous-time limit is certified; the Euler limit is s_max = delta a_max / gamma
    k = implemented.loop_data(chua)
    cont = implemented.at_sample_time(k, 0.0)
    assert cont.holds and cont.level > 0.0
    assert cont.s_max == pytest.approx(k.delta * k.a_max / k.gamma, rel=1e-12)


def test_a_record_that_claims_more_fails(chua):
    bad = copy.deepcopy(chua)
    imp = bad["certificate"]["implemented"]
    imp["holds"] = True
    imp["sampled"]["holds"] = True
    imp["sampled"]["level"] = 2.0 * bad["certificate"]["invariant_set"]["level"]
    imp["max_sample_time"] = 10.0 * imp["max_sample_time"] + 1.0
    rows = {c.label: c for c in implemented.checks(bad)}
    assert not rows["implemented.loop"].ok
    assert not rows["implemented.max_dt"].ok


def test_levels_shrink_with_the_sample_time(chua):
    k = implemented.loop_data(chua)
    top = implemented.max_sample_time(k, float(chua["gains"]["sample_time"]))
    assert top > 0.0
    levels = [implemented.at_sample_time(k, f * top) for f in (0.0, 0.25, 0.5, 0.99)]
    assert all(lv.holds for lv in levels)
    assert all(a.level >= b.level for a, b in zip(levels, levels[1:]))
    assert all(a.s_max <= b.s_max for a, b in zip(levels, levels[1:]))
    assert not implemented.at_sample_time(k, 1.01 * top).holds


def _sliding_field(rp: prove.RecordPalm, data: dict):
    """The true sliding motion (eq. ``eqslm``) of slab i at xbar, from the model text."""
    n, N = rp.n, rp.N
    f = sp.lambdify(rp.symbols, list(rp.f), "numpy")
    S = np.asarray(data["gains"]["S"], float)
    Su_inv = np.linalg.inv(S[:, n:])
    Sx = S[:, :n]

    def field(i: int, xb: np.ndarray) -> np.ndarray:
        s = data["slabs"][i]
        A = np.asarray(s["A"], float).reshape(n, n)
        B = np.asarray(s["B"], float).reshape(n, N - n)
        C = np.asarray(s["C"], float).reshape(n)
        K = np.asarray(data["gains"]["K"][i], float).reshape(N - n, N)
        D = np.asarray(data["gains"]["D"][i], float)
        fx = np.asarray(f(*xb), float).ravel()
        e = fx - A @ xb[:n] - B @ xb[n:] - C
        return np.concatenate([fx, K @ xb + D - Su_inv @ Sx @ e])

    return field


def assert_decay_on_the_true_sliding_motion(data: dict, seed: int = 1) -> None:
    """Vdot of the plant's sliding motion <= -mu_i V (mu_i the decay the record's Theorem 2
    blocks certify) at sampled points of every slab in the box."""
    rp = prove.palm_from_record(data)
    k = implemented.loop_data(data)
    assert min(k.mu) > 0.0
    P = np.asarray(data["certificate"]["theorem2"]["P"], float)
    field = _sliding_field(rp, data)
    rng = np.random.default_rng(seed)
    pts = rng.uniform(rp.lower, rp.upper, size=(20000, rp.N))
    sig = pts @ rp.theta
    checked = 0
    for i in range(len(data["slabs"])):
        lo, hi = rp.breakpoints[i], rp.breakpoints[i + 1]
        for xb in pts[(sig >= lo) & (sig <= hi)][:300]:
            V = float(xb @ P @ xb)
            Vdot = float(2.0 * xb @ P @ field(i, xb))
            assert Vdot <= -k.mu[i] * V + 1e-9 * (1.0 + V), (i, xb, Vdot, V)
            checked += 1
    assert checked > 1000


def test_decay_rate_holds_on_the_true_sliding_motion(chua):
    """Vdot of the plant's sliding motion <= -mu_i V at points of every slab in the box."""
    assert_decay_on_the_true_sliding_motion(chua)


def _starts(d, P: np.ndarray, level: float, count: int, seed: int) -> list[np.ndarray]:
    """``count`` states with ``0.5 level <= V <= level`` at ``u = 0`` (what ``init`` gives)."""
    rng = np.random.default_rng(seed)
    out = []
    while len(out) < count:
        xb = rng.uniform(d.lower, d.upper)
        xb[d.n:] = 0.0
        if 0.5 * level <= xb @ P @ xb <= level:
            out.append(xb[:d.n])
    return out


def _shipped(name: str):
    root = ROOT / "generated" / name
    data = json.loads((root / "design.json").read_text())
    d = design_mod.load(root / "design.json")
    ctrl = sim.load_generated_controller(root / "python" / f"{d.name}_ismpc.py")
    return data, d, ctrl, np.asarray(data["certificate"]["theorem2"]["P"], float)


@pytest.mark.slow
@pytest.mark.parametrize("name, t_end", [("chua", 0.1), ("pendulum", 1.0)])
def test_monte_carlo_at_the_spec_sample_time(name, t_end):
    """The issue's test: the generated Python controller under zero-order hold at the spec's
    sample time, 100 starts inside the implemented-loop set: every one stays in X x U, with
    |s| <= s_max and V <= c at every sample (the certificate, re-derived here, holds there)."""
    data, d, ctrl, P = _shipped(name)
    dt = float(data["gains"]["sample_time"])
    lv = implemented.at_sample_time(implemented.loop_data(data), dt)
    assert lv.holds, lv.reason
    c = data["certificate"]["invariant_set"]["level"]
    for x0 in _starts(d, P, lv.level, 100, seed=2):
        r = sim.simulate(d, x0, t_end=t_end, mode="sampled", sample_time=dt, controller=ctrl)
        assert r.left_region is None and r.status == "completed", x0
        assert float(np.max(np.linalg.norm(r.s, axis=1))) <= lv.s_max
        xb = np.hstack([r.x, r.u])
        assert float(np.max(np.einsum("ij,jk,ik->i", xb, P, xb))) <= c


@pytest.mark.slow
@pytest.mark.parametrize("name, t_end, ladder", [
    ("chua", 1.0, (1e-3, 4e-3, 1.6e-2, 6.4e-2)),
    ("pendulum", 3.0, (4e-3, 1.6e-2, 6.4e-2, 0.256))])
def test_failures_begin_beyond_the_certified_sample_time(name, t_end, ladder):
    """Monte Carlo above the certified maximum: where the loop first leaves X x U, the
    certificate must not claim that sample time (the ratio is its conservatism)."""
    data, d, ctrl, P = _shipped(name)
    top = data["certificate"]["implemented"]["max_sample_time"]
    assert top >= float(data["gains"]["sample_time"])
    starts = _starts(d, P, data["certificate"]["implemented"]["continuous"]["level"], 6, 3)
    first_fail = None
    for dt in ladder:
        left = sum(sim.simulate(d, x0, t_end=t_end, mode="sampled", sample_time=dt,
                                controller=ctrl).left_region is not None for x0 in starts)
        if left:
            first_fail = dt
            break
    assert first_fail is not None, f"no failure up to {ladder[-1]} s: the ladder is too short"
    assert first_fail > top

def _one_sample(data: dict, name: str, starts: int, seed: int):
    """Step 3' checked on the true plant: from x_bar_k on a slab inside {V <= vmax^2} and any
    ||s_k|| <= s_bar, one sample of the generated Python step and the plant under zero-order
    hold (integrated to 1e-11) obeys (W_k+1 - W_k) / dt <= -qa v^2 + qb v + qc and
    ||s_k+1|| <= s_bar. Returns the largest ratio of the change of W to its bound."""
    from scipy.integrate import solve_ivp

    root = ROOT / "generated" / name
    d = design_mod.load(root / "design.json")
    ctrl = sim.load_generated_controller(root / "python" / f"{d.name}_ismpc.py")([0.0] * d.n)
    rp = prove.palm_from_record(data)
    f = sp.lambdify(rp.symbols, list(rp.f), "math")
    k = implemented.loop_data(data)
    dt = float(data["gains"]["sample_time"])
    b = implemented.sampled_bounds(k, dt)
    assert not isinstance(b, str), b
    n, N = rp.n, rp.N
    P = np.asarray(data["certificate"]["theorem2"]["P"], float)
    S = np.asarray(data["gains"]["S"], float)
    lift = np.zeros((N, N - n))
    lift[n:] = np.linalg.inv(S[:, n:])                   # R2 S_u^-1
    reach = np.array(implemented._half_widths(P, b.vmax ** 2))
    rng = np.random.default_rng(seed)
    worst, done = -np.inf, 0
    while done < starts:
        xb = rng.uniform(-reach, reach)
        v2 = float(xb @ P @ xb)
        if v2 > b.vmax ** 2:
            continue
        dirn = rng.normal(size=N - n)
        s_k = dirn / np.linalg.norm(dirn) * b.s_bar * rng.uniform(0.0, 1.0) ** 0.5
        ctrl.init(list(xb[:n]), list(xb[n:]))
        ctrl.integral = list(-s_k)                       # s = S (xbar - xbar0) - I = s_k
        assert np.allclose(ctrl.surface(list(xb[:n])), s_k, rtol=0, atol=1e-15)
        u_new = np.array(ctrl.step(list(xb[:n]), dt))
        slab = ctrl.region
        sol = solve_ivp(lambda t, x, u=u_new: f(*x, *u), (0.0, dt), xb[:n], method="DOP853",
                        rtol=1e-12, atol=1e-12)
        x1 = sol.y[:, -1]
        s1 = np.array(ctrl.surface(list(x1)))
        z0 = xb - lift @ s_k
        z1 = np.concatenate([x1, u_new]) - lift @ s1
        dW = (float(z1 @ P @ z1) - float(z0 @ P @ z0)) / dt
        r = b.rates[slab]
        v = v2 ** 0.5
        bound = -r.qa * v * v + r.qb * v + r.qc
        assert dW <= bound + 1e-9 * (1.0 + abs(bound)), (slab, xb, s_k, dW, bound)
        assert float(np.linalg.norm(s1)) <= b.s_bar * (1 + 1e-9)
        worst = max(worst, dW / abs(bound))
        done += 1
    return worst


@pytest.mark.parametrize("name", ["chua", "pendulum"])
def test_one_sample_obeys_the_sampled_bound(name):
    data = json.loads((ROOT / "generated" / name / "design.json").read_text())
    _one_sample(data, name, starts=150, seed=7)


def test_sampled_decay_tends_to_at_least_the_continuous_one(chua):
    """As dt -> 0 the sampled S-procedure (the exact sliding motion, Theorem 2's multipliers)
    is implied by the paper's bound, so mu_d >= mu; at the spec's dt it is still positive."""
    k = implemented.loop_data(chua)
    sd = k.sampled
    for m, r in zip(sd.models, k.slabs):
        tiny = implemented.discrete_decay(sd, m, implemented._step(sd, m, 1e-8), 1e-8)
        assert tiny >= r.mu * (1.0 - 1e-4)
    dt = float(chua["gains"]["sample_time"])
    assert min(chua["certificate"]["implemented"]["constants"]["sampled_decay"]) > 0.0
    assert chua["certificate"]["implemented"]["constants"]["sampled_decay"] == [
        implemented.discrete_decay(sd, m, implemented._step(sd, m, dt), dt) for m in sd.models]


@pytest.mark.parametrize("name", ["chua", "pendulum"])
def test_error_lipschitz_bounds_the_jacobian(name):
    """Le_x, Le_u (the enclosure near a slab) bound ||df/dx - A_i||, ||df/du - B_i|| at points
    of the certified set's bounding box on the slab."""
    data = json.loads((ROOT / "generated" / name / "design.json").read_text())
    rp = prove.palm_from_record(data)
    jac = sp.lambdify(rp.symbols, [list(r) for r in rp.jacobian], "numpy")
    k = implemented.loop_data(data)
    sd = k.sampled
    reach = np.array(data["certificate"]["implemented"]["constants"]["enclosed_on"])
    rng = np.random.default_rng(4)
    pts = rng.uniform(-reach, reach, size=(4000, rp.N))
    n = rp.n
    hits = 0
    for m in sd.models:
        lex, leu = sd.enc.error_lipschitz(n, m.A, m.B, m.Q, m.f, 0.0)
        on = np.abs(pts @ m.Q + m.f) <= 1.0
        for xb in pts[on][:100]:
            J = np.asarray(jac(*xb), float)
            assert np.linalg.norm(J[:, :n] - m.A) <= lex
            assert np.linalg.norm(J[:, n:] - m.B) <= leu + 1e-300
            hits += 1
    assert hits > 200
