"""The certificate of the implemented loop (``ismpc_gen.implemented``) against the plant."""

from __future__ import annotations

import copy
import json
import math
from pathlib import Path

import numpy as np
import pytest
import sympy as sp

from ismpc_gen import design as design_mod
from ismpc_gen import implemented, prove, reference
from ismpc_gen import simulate as sim

ROOT = Path(__file__).resolve().parent.parent
CHUA = ROOT / "generated" / "chua"

#: Re-derived numbers against the committed ones: the same on the pinned numerics
#: (ismpc_gen.numerics), within 6e-14 relative on other BLAS kernels (measured, AVX-512 without
#: the pin); a wrong derivation is off by far more.
RTOL = 1e-9


def assert_same_record(got, want, path="record"):
    """Same structure, strings, bools and ints exactly; floats to :data:`RTOL`."""
    if isinstance(want, dict):
        assert isinstance(got, dict) and sorted(got) == sorted(want), path
        for k in want:
            assert_same_record(got[k], want[k], f"{path}.{k}")
    elif isinstance(want, list):
        assert isinstance(got, list) and len(got) == len(want), path
        for i, (g, w) in enumerate(zip(got, want)):
            assert_same_record(g, w, f"{path}[{i}]")
    elif isinstance(want, float) and not isinstance(got, bool) and isinstance(got, (int, float)):
        assert got == pytest.approx(want, rel=RTOL, abs=0.0), path
    else:
        assert type(got) is type(want) and got == want, path


@pytest.fixture(scope="module")
def chua() -> dict:
    return json.loads((CHUA / "design.json").read_text())


def test_record_is_rederived(chua):
    stored = chua["certificate"]["implemented"]
    again = implemented.certificate(chua)
    assert_same_record(json.loads(json.dumps(again)), stored, "implemented")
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


@pytest.mark.slow
def test_levels_shrink_with_the_sample_time(chua):
    k = implemented.loop_data(chua)
    top = implemented.max_sample_time(k, float(chua["gains"]["sample_time"]))
    assert top > 0.0
    levels = [implemented.at_sample_time(k, f * top) for f in (0.0, 0.25, 0.5, 0.99)]
    assert all(lv.holds for lv in levels)
    assert all(a.level >= b.level for a, b in zip(levels, levels[1:]))
    # the bound of s is least at the spec's sample time, where the step's integrand takes the
    # drift of s out exactly (gains.integrand_dM/dc), and grows away from it on both sides
    dt = float(chua["gains"]["sample_time"])
    at_dt = implemented.at_sample_time(k, dt)
    assert 0.25 * top < dt < 0.99 * top
    assert at_dt.s_max < levels[1].s_max and at_dt.s_max < levels[3].s_max
    assert levels[2].s_max <= levels[3].s_max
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
    |s| <= s_max and V <= c at every sample (the certificate, re-derived here, holds there),
    and sqrt(V) at most the cap the s bound assumed (proved back by the state argument)."""
    data, d, ctrl, P = _shipped(name)
    dt = float(data["gains"]["sample_time"])
    k = implemented.loop_data(data)
    lv = implemented.at_sample_time(k, dt)
    assert lv.holds, lv.reason
    b = implemented.sampled_bounds(k, dt)
    cap = data["certificate"]["implemented"]["constants"]["s_sampling_cap"]
    assert b.s.v == cap and b.vmax <= cap <= math.sqrt(k.c)
    c = data["certificate"]["invariant_set"]["level"]
    top = 0.0
    for x0 in _starts(d, P, lv.level, 100, seed=2):
        r = sim.simulate(d, x0, t_end=t_end, mode="sampled", sample_time=dt, controller=ctrl)
        assert r.left_region is None and r.status == "completed", x0
        assert float(np.max(np.linalg.norm(r.s, axis=1))) <= lv.s_max
        xb = np.hstack([r.x, r.u])
        V = np.einsum("ij,jk,ik->i", xb, P, xb)
        assert float(np.max(V)) <= c
        top = max(top, float(np.sqrt(np.max(V))))
    assert top <= cap, (top, cap)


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

def _one_sample(data: dict, name: str, starts: int, seed: int, lyapunov: str = "theorem2"):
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
    k = implemented.loop_data(data, lyapunov=lyapunov)
    dt = float(data["gains"]["sample_time"])
    b = implemented.sampled_bounds(k, dt)
    assert not isinstance(b, str), b
    n, N = rp.n, rp.N
    P = k.P                                      # Theorem 2's, or the sampled-data P_d
    S = np.asarray(data["gains"]["S"], float)
    lift = np.zeros((N, N - n))
    lift[n:] = np.linalg.inv(S[:, n:])                   # R2 S_u^-1
    reach = np.array(implemented.set_extent(P, b.vmax ** 2))
    level = (b.vmax - b.rho) ** 2                        # the certified start level
    c = k.c
    rng = np.random.default_rng(seed)
    worst, done = -np.inf, 0
    while done < starts:
        xb = rng.uniform(-reach, reach)
        v2 = float(xb @ P @ xb)
        if v2 > b.vmax ** 2:
            continue
        dirn = rng.normal(size=N - n)
        s_k = dirn / np.linalg.norm(dirn) * b.s_bar * rng.uniform(0.0, 1.0) ** 0.5
        zk = xb - lift @ s_k
        if float(zk @ P @ zk) > level:                   # the argument's premise: W_k <= level
            continue
        ctrl.init(list(xb[:n]), list(xb[n:]))
        ctrl.integral = list(-s_k)                       # s = S (xbar - xbar0) - I = s_k
        assert np.allclose(ctrl.surface(list(xb[:n])), s_k, rtol=0, atol=1e-15)
        u_new = np.array(ctrl.step(list(xb[:n]), dt))
        slab = ctrl.region
        sol = solve_ivp(lambda t, x, u=u_new: f(*x, *u), (0.0, dt), xb[:n], method="DOP853",
                        rtol=1e-12, atol=1e-12, dense_output=True)
        x1 = sol.y[:, -1]
        # between the samples the plant sees u_k+1: xbar(t) stays in {V <= c}
        held = np.vstack([sol.sol(np.linspace(0.0, dt, 41)),
                          np.repeat(u_new.reshape(-1, 1), 41, axis=1)]).T
        assert float(np.max(np.einsum("ij,jk,ik->i", held, P, held))) <= c * (1 + 1e-9)
        s1 = np.array(ctrl.surface(list(x1)))
        z0 = xb - lift @ s_k
        z1 = np.concatenate([x1, u_new]) - lift @ s1
        dW = (float(z1 @ P @ z1) - float(z0 @ P @ z0)) / dt
        r = b.rate(slab)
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


@pytest.fixture(scope="module")
def pendulum_pd():
    """The committed pendulum record with a sampled-data P_d solved for it (the synthesis
    stage's solve) and its implemented-loop certificate re-derived with it."""
    from ismpc_gen.synthesis import sampled
    from ismpc_gen.synthesis.sdp import Solver

    data = json.loads((ROOT / "generated" / "pendulum" / "design.json").read_text())
    got = list(sampled.solve(data, Solver()))
    assert got, "no sampled-data P_d for the pendulum at its sample time"
    data["certificate"]["sampled_lyapunov"] = got[0].record()
    data["certificate"]["implemented"] = implemented.certificate(data)
    return data, got


def test_sampled_lyapunov_decreases_over_one_sample(pendulum_pd):
    """P_d's S-procedure means what it says: on each slab that meets its set, for xbar on the
    slab in the box and every PALM error the slab's eps admit, V_d(Phi xbar + phi + Pi Gamma
    e) <= (1 - nu dt) V_d(xbar), nu the decrease re-derived from the stored multipliers; the
    solver's candidates are in decreasing decay."""
    data, got = pendulum_pd
    assert [g.decay for g in got] == sorted((g.decay for g in got), reverse=True)
    k = implemented.loop_data(data, lyapunov="sampled")
    assert k.solved_at == float(data["gains"]["sample_time"]) and np.allclose(
        k.P, data["certificate"]["sampled_lyapunov"]["P"])
    sd, dt = k.sampled, k.solved_at
    lower = np.asarray(data["region"]["lower"], float)
    upper = np.asarray(data["region"]["upper"], float)
    assert k.in_set and all(k.slabs[i].mu > 0.0 for i in k.in_set)
    rng = np.random.default_rng(3)
    r = sd.E.shape[1]
    checked = 0
    for i in k.in_set:
        m = sd.models[i]
        st = implemented.one_sample_map(sd, m, dt)
        pts = rng.uniform(lower, upper, size=(4000, lower.size))
        pts = pts[np.abs(pts @ m.Q + m.f) <= 1.0][:200]
        for xb in pts:
            nx = float(np.linalg.norm(xb))
            e1, e2 = rng.normal(size=r), rng.normal(size=r)
            e1 *= m.ef * nx * rng.uniform() ** 0.5 / np.linalg.norm(e1)
            e2 *= (0.0 if m.origin else m.eg) * rng.uniform() ** 0.5 / np.linalg.norm(e2)
            nxt = st.Phi @ xb + st.phi + st.PiG @ (sd.E @ (e1 + e2))
            V0, V1 = float(xb @ k.P @ xb), float(nxt @ k.P @ nxt)
            assert V1 <= (1.0 - dt * k.slabs[i].mu) * V0 * (1 + 1e-9) + 1e-15, (i, xb)
            checked += 1
    assert checked > 100


def test_sampled_lyapunov_record_is_one_truth(pendulum_pd):
    """The P_d record re-checks (``implemented.checks``, every derived field); P_d or a
    multiplier changed after the fact changes the re-derived certificate, so the stored one
    no longer matches; a P_d that is not positive definite is refused by name."""
    from ismpc_gen import derived

    data, _ = pendulum_pd
    imp = data["certificate"]["implemented"]
    assert imp["lyapunov"] == "sampled"
    assert all(c.ok for c in implemented.checks(data))
    assert all(c.ok for c in derived.compare(data) if c.label == "record.derived")
    P, c = implemented.loop_set(data)
    assert np.allclose(P, data["certificate"]["sampled_lyapunov"]["P"]) and c > 0.0
    for path, edit in (("P", lambda sl: sl["P"][0].__setitem__(0, 0.7 * sl["P"][0][0])),
                       ("eta", lambda sl: sl["eta"][0].__setitem__(0, 0.0))):
        bad = copy.deepcopy(data)
        edit(bad["certificate"]["sampled_lyapunov"])
        rows = derived.compare(bad)
        assert any(not c.ok and "certificate.implemented" in str(c.detail) for c in rows), path
    bad = copy.deepcopy(data)
    bad["certificate"]["sampled_lyapunov"]["P"][0][0] = -1.0
    with pytest.raises(ValueError, match="sampled_lyapunov.P"):
        implemented.loop_data(bad, lyapunov="sampled")


def test_one_sample_obeys_the_sampled_bound_with_p_d(pendulum_pd):
    """Step 3' with the sampled-data P_d in place of Theorem 2's P, on the true plant."""
    data, _ = pendulum_pd
    _one_sample(data, "pendulum", starts=100, seed=9, lyapunov="sampled")


def test_sampled_decay_tends_to_at_least_the_continuous_one(chua):
    """As dt -> 0 the sampled S-procedure (the exact sliding motion, Theorem 2's multipliers)
    is implied by the paper's bound, so mu_d >= mu; at the spec's dt it is still positive."""
    k = implemented.loop_data(chua)
    sd = k.sampled
    for m, r in zip(sd.models, k.slabs):
        tiny = implemented.discrete_decay(sd, m, implemented.one_sample_map(sd, m, 1e-8), 1e-8)
        assert tiny >= r.mu * (1.0 - 1e-4)
    dt = float(chua["gains"]["sample_time"])
    assert min(chua["certificate"]["implemented"]["constants"]["sampled_decay"]) > 0.0
    assert_same_record(
        [implemented.discrete_decay(sd, sd.models[i], implemented.one_sample_map(
            sd, sd.models[i], dt), dt) for i in k.in_set],
        chua["certificate"]["implemented"]["constants"]["sampled_decay"], "sampled_decay")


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
        lex, leu, cols = sd.enc.error_columns(n, m.A, m.B, m.Q, m.f, 0.0)
        assert (lex, leu) == sd.enc.error_lipschitz(n, m.A, m.B, m.Q, m.f, 0.0)
        assert np.all(cols <= lex * (1 + 1e-12))        # a column is at most the whole
        on = np.abs(pts @ m.Q + m.f) <= 1.0
        for xb in pts[on][:100]:
            J = np.asarray(jac(*xb), float)
            assert np.linalg.norm(J[:, :n] - m.A) <= lex
            assert np.linalg.norm(J[:, n:] - m.B) <= leu + 1e-300
            assert np.all(np.linalg.norm(J[:, :n] - m.A, axis=0) <= cols + 1e-300)
            hits += 1
    assert hits > 200


def test_kernel_sup_bounds_the_kernel_and_beats_the_exponential():
    """sup_tau ||M e^{A tau}|| over [0, dt]: above every dense sample, never above ||M||
    e^{||A|| dt}, and far below it for a stiff oscillator (the flexible joint's kind)."""
    from scipy.linalg import expm

    rng = np.random.default_rng(3)
    cases = [(np.array([[0.0, 1.0], [-1.0e4, -2.0]]), 0.002),       # stiff, lightly damped
             (rng.normal(size=(4, 4)) * 30.0, 0.01), (np.diag([-5.0, 3.0]), 0.5)]
    for A, dt in cases:
        M = rng.normal(size=(2, A.shape[0]))
        bound = implemented.kernel_sup(M, A, dt)
        crude = np.linalg.norm(M, 2) * np.exp(np.linalg.norm(A, 2) * dt)
        dense = max(np.linalg.norm(M @ expm(A * tau), 2) for tau in np.linspace(0, dt, 2001))
        assert dense <= bound <= crude * (1 + 1e-12)
    A, dt = cases[0]
    assert implemented.kernel_sup(np.eye(2), A, dt) < 0.2 * np.exp(np.linalg.norm(A, 2) * dt)


@pytest.mark.parametrize("name", ["chua", "pendulum"])
def testbox_reach_bounds_the_state_motion(name):
    """||P^1/2 R1 xdot|| <= box_reach on the certified set's bounding box (every |f_j| there
    is enclosed), sampled densely."""
    data = json.loads((ROOT / "generated" / name / "design.json").read_text())
    rp = prove.palm_from_record(data)
    f = sp.lambdify(rp.symbols, list(rp.f), "numpy")
    k = implemented.loop_data(data)
    reach = np.array(data["certificate"]["implemented"]["constants"]["enclosed_on"])
    pts = np.random.default_rng(8).uniform(-reach, reach, size=(3000, rp.N))
    M = k.sampled.Ph[:, :rp.n]
    top = max(np.linalg.norm(M @ np.asarray(f(*xb), float)) for xb in pts)
    assert top <= implemented.box_reach(k.sampled)


def _s_one_sample(data: dict, name: str, starts: int, seed: int) -> dict:
    """Step 2 checked on the true plant: from x_bar_k in the certified set {V <= c} and any
    ||s_k|| <= s_bar, one sample of the generated Python step (double precision, so the
    double-precision rounding bounds of step 2' apply) and the plant under zero-order hold
    (integrated to 1e-13). With dt w_k = s_k+1 - s_k + dt (gamma + a_k) sgn_delta(s_k):

    - ||S_x e_i(xbar_k)|| <= a_k (what the switching gain dominates);
    - each piece of w_k - S_x e_i(xbar_k) by its bound: the exact linear map L xbar + l, the
      PALM error through (Gamma/dt - I), the switching term through the held input;
    - the rest (the PALM error's change within the sample and the rounding) by its bound;
    - ||w_k - S_x e_i(xbar_k)|| <= d (the sampling error the recursion uses) and
      ||s_k+1|| <= s_bar.

    Returns, per check, the largest ratio of the quantity to its bound."""
    from scipy.integrate import solve_ivp
    from scipy.linalg import expm

    root = ROOT / "generated" / name
    d = design_mod.load(root / "design.json")
    ctrl = sim.load_generated_controller(root / "python" / f"{d.name}_ismpc.py")([0.0] * d.n)
    rp = prove.palm_from_record(data)
    f = sp.lambdify(rp.symbols, list(rp.f), "math")
    k = implemented.loop_data(data, precision="double")
    dt = float(data["gains"]["sample_time"])
    b = implemented.sampled_bounds(k, dt)
    assert not isinstance(b, str), b
    sb = b.s
    n, N = rp.n, rp.N
    P = np.asarray(data["certificate"]["theorem2"]["P"], float)
    S = np.asarray(data["gains"]["S"], float)
    Sx = S[:, :n]
    gains = data["gains"]
    E = k.sampled.E
    off = [j for j in range(n) if not E[j].any()]            # rows whose PALM error is 0
    reach = np.array(implemented.set_extent(P, k.c))
    steps = [implemented.s_step(k, i, dt, sb.sigma, sb.eu) for i in range(len(data["slabs"]))]
    rng = np.random.default_rng(seed)
    worst = dict.fromkeys(("gain", "matched", "lin", "err", "sw", "rest", "d", "s"), 0.0)
    done = 0
    while done < starts:
        xb = rng.uniform(-reach, reach)
        v2 = float(xb @ P @ xb)
        if v2 > k.c:
            continue
        dirn = rng.normal(size=N - n)
        s_k = dirn / np.linalg.norm(dirn) * sb.s_bar * rng.uniform(0.0, 1.0) ** 0.5
        ctrl.init(list(xb[:n]), list(xb[n:]))
        ctrl.integral = list(-s_k)                       # s = S (xbar - xbar0) - I = s_k
        u_new = np.array(ctrl.step(list(xb[:n]), dt))
        i = ctrl.region
        sl = data["slabs"][i]
        sol = solve_ivp(lambda t, x, u=u_new: f(*x, *u), (0.0, dt), xb[:n], method="DOP853",
                        rtol=1e-13, atol=1e-14)
        s1 = np.array(ctrl.surface(list(sol.y[:, -1])))
        a_k = float(gains["alpha"][i]) + float(gains["upsilon_coeff"][i]) * np.linalg.norm(xb)
        sgn = s_k / (np.linalg.norm(s_k) + k.delta)
        w = (s1 - s_k + dt * (k.gamma + a_k) * sgn) / dt
        A = np.asarray(sl["A"], float).reshape(n, n)
        B = np.asarray(sl["B"], float).reshape(n, N - n)
        C = np.asarray(sl["C"], float).reshape(n)
        e = np.asarray(f(*xb), float) - A @ xb[:n] - B @ xb[n:] - C
        assert np.allclose(e[off], 0.0, rtol=0.0, atol=1e-12 * (1 + np.abs(xb).max()))
        st = steps[i]
        v = v2 ** 0.5
        lin = st.L @ xb + st.l
        err = st.Em @ (E.T @ e)
        sw = -st.Q @ ((k.gamma + a_k) * sgn)
        # the map is exact: on slab i's PALM with its error frozen at e_i(xbar_k) (solved in
        # closed form), w_k - S_x e = L xbar + l + Em E^T e - Q (gamma + a_k) sgn up to the
        # rounding of the double step (step 2') and of this check; every term of the map counts
        Mz = np.zeros((2 * n, 2 * n))
        Mz[:n, :n], Mz[:n, n:] = A, np.eye(n)
        Xz = expm(Mz * dt)
        x_palm = Xz[:n, :n] @ xb[:n] + Xz[:n, n:] @ (B @ u_new + C + e)
        w_palm = (np.array(ctrl.surface(list(x_palm))) - s_k + dt * (k.gamma + a_k) * sgn) / dt
        terms = [Sx @ e, lin, err, sw]
        scale = sum(np.linalg.norm(t) for t in terms)
        gap = np.linalg.norm(w_palm - sum(terms))
        room = np.linalg.norm(st.QB, 2) * sb.eu / dt + sb.rounding + 1e-12 * scale
        assert gap <= room, (i, xb, gap, room, scale)
        rest = w - Sx @ e - lin - err - sw
        tol = 1e-9
        assert k.meets(i), (i, xb)          # a state of the set is on a slab that meets it
        got = {"gain": (np.linalg.norm(Sx @ e), a_k),
               "matched": (np.linalg.norm(Sx @ e), k.a_e),
               "lin": (np.linalg.norm(lin), st.lin1 * v + st.lin0),
               "err": (np.linalg.norm(err), st.err1 * v + st.err0),
               "sw": (np.linalg.norm(sw), st.sw),
               "rest": (np.linalg.norm(rest), st.rem1 * v + st.rem0
                        + np.linalg.norm(st.QB, 2) * sb.eu / dt + sb.rounding),
               # a slab whose switching step through the plant is kept exact (gain I + Q_i)
               # carries the rest of w as its disturbance
               "d": (np.linalg.norm(w - Sx @ e - (sw if sb.through[i] else 0.0)), sb.d),
               "s": (np.linalg.norm(s1), sb.s_bar)}
        for key, (q, bound) in got.items():
            assert q <= bound * (1.0 + tol) + 1e-300, (key, i, xb, s_k, q, bound)
            worst[key] = max(worst[key], q / bound if bound > 0 else 0.0)
        assert np.linalg.norm(w - Sx @ e) <= st.bound(v) + sb.rounding
        done += 1
    return worst


@pytest.mark.parametrize("name", ["chua", "pendulum"])
def test_one_sample_of_s_obeys_its_exact_map(name):
    data = json.loads((ROOT / "generated" / name / "design.json").read_text())
    worst = _s_one_sample(data, name, starts=150, seed=11)
    # the bounds are not vacuous: the switching term reaches most of its bound; the linear map
    # is what the integrand correction (gains.integrand_dM/dc) leaves of the rectangle rule's
    # drift, rounding-sized (test_the_step_keeps_s_over_a_sample_of_its_slabs_palm)
    assert worst["sw"] > 0.5, worst
    kk = implemented.loop_data(data, precision=None)
    dt = float(data["gains"]["sample_time"])
    n = len(data["system"]["states"])
    S = np.asarray(data["gains"]["S"], float)
    for i, m in enumerate(kk.sampled.models):
        full, _ = implemented.one_sample_drift(m.A, m.B, m.C, m.K, m.D, S[:, :n], dt,
                                               step=(m.Ks, m.Ds, S[:, n:]))
        left = implemented.s_step(kk, i, dt, 0.0).lin1
        assert left <= 1e-6 * np.linalg.norm(full @ kk.sampled.Pih, 2), (i, left)
    # the switching step through the plant is kept exact (gain I + Q_i) on some slab here, so
    # the check above exercises that branch of the recursion
    k = implemented.loop_data(data, precision="double")
    b = implemented.sampled_bounds(k, float(data["gains"]["sample_time"]))
    assert any(b.s.through), b.s


def _step_f32(c, xbar, xbar0, integral, dt):
    """The generated step's arithmetic (templates/c/ismpc.c.j2, left to right) in single
    precision, with the constants rounded to single as the renderer prints them."""
    f = np.float32
    N, m = c.N, c.m
    i = int(np.searchsorted(np.asarray(c.breakpoints[1:-1], np.float32),
                            f(sum((f(t) * x for t, x in zip(c.theta, xbar)), f(0))),
                            side="right"))
    s = []
    for r in range(m):
        acc = f(0)
        for k in range(N):
            acc = f(acc + f(f(c.S[r][k]) * f(xbar[k] - xbar0[k])))
        s.append(f(acc - integral[r]))

    def norm2(v):
        acc = f(0)
        for x in v:
            acc = f(acc + f(x * x))
        return f(np.sqrt(acc))

    gain = f(f(f(f(c.gamma + c.alpha[i]) + f(f(c.upsilon_coeff[i]) * norm2(xbar)))
               / f(norm2(s) + f(c.delta))))
    unew, inew = [], []
    for r in range(m):
        kx = mx = sw = f(0)
        for k in range(N):
            kx = f(kx + f(f(c.K[i][r][k]) * xbar[k]))
            mx = f(mx + f(f(c.M[i][r][k]) * xbar[k]))
        for k in range(m):
            sw = f(sw + f(f(c.Su_inv[r][k]) * s[k]))
        inew.append(f(integral[r] + f(f(dt) * f(mx + f(c.c[i][r])))))
        unew.append(f(xbar[c.n + r] + f(f(dt) * f(f(kx + f(c.D[i][r])) - f(gain * sw)))))
    return i, np.array(s, float), np.array(unew, float), np.array(inew, float)


@pytest.mark.parametrize("name", ["chua", "pendulum"])
def test_rounding_bounds_hold_for_the_single_precision_step(name):
    """Step 2': the single-precision step (emulated in numpy.float32) at random states of the
    certified set (xbar, xbar0 in {V <= c}, ||s|| <= s_bar) differs from the exact step by at
    most the certificate's ds (the computed s), eu (the applied input) and eI (the integral)."""
    from ismpc_gen import reference

    root = ROOT / "generated" / name
    data = json.loads((root / "design.json").read_text())
    c = reference.constants(design_mod.load(root / "design.json"))
    k = implemented.loop_data(data, precision="single")
    dt = float(data["gains"]["sample_time"])
    b = implemented.sampled_bounds(k, dt)
    assert not isinstance(b, str), b
    sb = b.s
    n, N = c.n, c.N
    P = k.P
    S = np.asarray(data["gains"]["S"], float)
    Su_inv = np.linalg.inv(S[:, n:])
    reach = np.array(implemented.set_extent(P, k.c))
    rng = np.random.default_rng(5)
    worst = np.zeros(3)

    def in_set():
        while True:
            xb = rng.uniform(-reach, reach).astype(np.float32).astype(float)
            if xb @ P @ xb <= k.c:
                return xb

    for _ in range(300):
        xb, xb0 = in_set(), in_set()
        dirn = rng.normal(size=N - n)
        s_goal = dirn / np.linalg.norm(dirn) * 0.99 * sb.s_bar * rng.uniform() ** 0.5
        integral = (S @ (xb - xb0) - s_goal).astype(np.float32).astype(float)
        i, s_hat, u_hat, i_hat = _step_f32(c, [np.float32(v) for v in xb],
                                           [np.float32(v) for v in xb0],
                                           [np.float32(v) for v in integral], dt)
        sl = data["slabs"][i]
        A = np.asarray(sl["A"], float).reshape(n, n)
        B = np.asarray(sl["B"], float).reshape(n, N - n)
        K = np.asarray(data["gains"]["K"][i], float).reshape(N - n, N)
        D = np.asarray(data["gains"]["D"][i], float)
        C = np.asarray(sl["C"], float).reshape(n)
        s = S @ (xb - xb0) - integral                        # the exact s of the stored state
        a = float(data["gains"]["alpha"][i]) + float(data["gains"]["upsilon_coeff"][i]) \
            * np.linalg.norm(xb)
        Ks, Ds = c.K[i], c.D[i]            # the step's gains H_i K_i, H_i D_i
        udot = Ks @ xb + Ds - (k.gamma + a) * Su_inv @ s / (np.linalg.norm(s) + k.delta)
        u_ex = xb[n:] + dt * udot
        dM = np.asarray(data["gains"]["integrand_dM"][i], float).reshape(N - n, N)
        dc = np.asarray(data["gains"]["integrand_dc"][i], float)
        i_ex = integral + dt * (S @ np.concatenate([A @ xb[:n] + B @ xb[n:] + C, K @ xb + D])
                                + dM @ xb + dc)
        got = np.array([np.linalg.norm(s_hat - s), np.linalg.norm(u_hat - u_ex),
                        np.linalg.norm(i_hat - i_ex)])
        bound = np.array([sb.ds, sb.eu, sb.eI])
        assert np.all(got <= bound), (name, xb, got, bound)
        worst = np.maximum(worst, got / bound)
    assert np.all(worst > 1e-3), worst         # the bounds are not absurdly loose


def test_slabs_meeting_the_set_are_exactly_those_it_reaches():
    """A slab |q^T xbar + f| <= 1 meets {xbar^T P xbar <= c} iff |f| <= 1 + sqrt(c q^T P^-1 q):
    the unit disc meets the slab x in [-2.9, -0.9] and not x in [-3.5, -1.5]; a stretched P
    moves the answer with its own axis; and on a committed design every sampled state of the
    set lies on a slab the argument keeps."""
    from ismpc_gen.implemented.loopdata import slabs_meeting

    q = np.array([1.0, 0.0])
    assert slabs_meeting(np.eye(2), 1.0, [(q, 1.9), (q, 2.5), (q, -1.9), (q, 0.0)]) == (
        True, False, True, True)
    assert slabs_meeting(np.diag([0.25, 1.0]), 1.0, [(q, 2.5), (q, 3.1)]) == (True, False)
    data = json.loads((ROOT / "generated" / "pendulum" / "design.json").read_text())
    k = implemented.loop_data(data)
    P = np.asarray(data["certificate"]["theorem2"]["P"], float)
    reach = np.array(implemented.set_extent(P, k.c))
    pts = np.random.default_rng(2).uniform(-reach, reach, size=(20000, reach.size))
    pts = pts[np.einsum("ij,jk,ik->i", pts, P, pts) <= k.c]
    for m, on in zip(k.sampled.models, k.active):
        hit = np.abs(pts @ m.Q + m.f) <= 1.0
        assert on or not hit.any()


def test_the_cap_on_v_is_proved_back_and_only_tightens(pendulum_pd):
    """The s bound may assume sqrt(V(xbar_k)) <= cap only where the state argument brings every
    sample back under it (vmax <= cap); then its sampling error, its bound of s and the
    ultimate level are no larger than with the cap sqrt(c) the set alone gives, and a cap the
    argument does not prove back is never the one used."""
    from ismpc_gen.implemented import sampled_state as ss

    data, _ = pendulum_pd
    k = implemented.loop_data(data, lyapunov="sampled")
    dt = float(data["gains"]["sample_time"])
    vc = math.sqrt(k.c)
    wide = ss._bounds_at(k, dt, vc)
    got = implemented.sampled_bounds(k, dt)
    assert not isinstance(wide, str) and not isinstance(got, str)
    assert got.vmax <= got.s.v <= vc
    assert got.s.d <= wide.s.d and got.s_bar <= wide.s_bar
    assert max(r.edge for r in got.rates) <= max(r.edge for r in wide.rates)
    if got.s.v < vc:
        assert got.s.d < wide.s.d, "a smaller cap lowers the v-dependent sampling error"
        # just below the accepted cap's own vmax, the argument does not prove the cap back
        low = ss._bounds_at(k, dt, 0.5 * got.vmax)
        assert isinstance(low, str) or low.vmax > 0.5 * got.vmax


@pytest.mark.parametrize("name", ["chua", "pendulum"])
def test_the_step_keeps_s_over_a_sample_of_its_slabs_palm(name):
    """gains.integrand_dM/dc take the one-sample drift of s out of the integral term: from
    s_k = 0 (no switching), one step of the generated Python controller and the exact zero-order
    hold of the slab's own PALM (no error) leave s_k+1 = 0 to rounding, where the rectangle
    rule alone drifts by dt ||L_i xbar + l_i|| (one_sample_drift), orders of magnitude more."""
    from scipy.linalg import expm

    data = json.loads((ROOT / "generated" / name / "design.json").read_text())
    root = ROOT / "generated" / name
    d = design_mod.load(root / "design.json")
    ctrl = sim.load_generated_controller(root / "python" / f"{d.name}_ismpc.py")([0.0] * d.n)
    n, N = d.n, d.n + d.m
    dt = float(data["gains"]["sample_time"])
    S = np.asarray(data["gains"]["S"], float)
    lower = np.asarray(data["region"]["lower"], float)
    upper = np.asarray(data["region"]["upper"], float)
    rng = np.random.default_rng(5)
    seen = set()
    for xb in rng.uniform(0.5 * lower, 0.5 * upper, size=(400, N)):
        ctrl.init(list(xb[:n]), list(xb[n:]))           # xbar0 = xbar, I = 0: s = 0
        u1 = np.array(ctrl.step(list(xb[:n]), dt))
        i = ctrl.region
        sl = d.slabs[i]
        blk = np.zeros((n + 1, n + 1))
        blk[:n, :n] = sl.A
        blk[:n, n] = sl.B @ u1 + sl.C
        x1 = (expm(blk * dt) @ np.concatenate([xb[:n], [1.0]]))[:n]   # the PALM under ZOH
        s1 = np.array(ctrl.surface(list(x1)))
        Ks, Ds = reference.step_gains(sl.H, sl.K, sl.D)
        L, l_ = implemented.one_sample_drift(sl.A, sl.B, sl.C, sl.K, sl.D, S[:, :n], dt,
                                             step=(Ks, Ds, S[:, n:]))
        drift = dt * float(np.linalg.norm(L @ xb + l_))
        moved = np.abs(np.concatenate([x1, u1]) - xb)          # the terms s sums
        scale = float(np.max(np.abs(S) @ moved))
        assert float(np.linalg.norm(s1)) <= 1e-11 * (scale + 1.0), (i, s1, drift)
        if drift > 1e3 * (float(np.linalg.norm(s1)) + 1e-300):
            seen.add(i)
    assert len(seen) >= 2, seen          # on several slabs the correction is what keeps s


def test_input_hold_is_the_exact_hold_of_the_input_loop():
    """H = phi(G dt): I + dt H G = e^{G dt} (the input's own loop over a sample, exactly), also
    for a singular or unstable G; H -> I as dt -> 0 (forward Euler's limit)."""
    from scipy.linalg import expm

    rng = np.random.default_rng(3)
    for m in (1, 2, 3):
        for scale in (0.1, 3.0, 40.0):          # |G dt| from well below to far above Euler's 2
            G = rng.normal(size=(m, m)) * scale
            dt = 0.1
            H = implemented.input_hold(G, dt)
            np.testing.assert_allclose(np.eye(m) + dt * H @ G, expm(G * dt),
                                       rtol=1e-10, atol=1e-12 * np.exp(scale))
    Z = np.zeros((2, 2))
    np.testing.assert_allclose(implemented.input_hold(Z, 0.5), np.eye(2), atol=1e-15)
    G = np.array([[-6126.0]])
    assert abs(float(implemented.input_hold(G, 1e-9)[0, 0]) - 1.0) < 1e-5
    assert float(implemented.input_hold(G, 1e-3)[0, 0]) == pytest.approx(
        (1.0 - np.exp(-6.126)) / 6.126, rel=1e-12)


@pytest.mark.parametrize("name", ["chua", "pendulum", "pendulum_paper"])
def test_the_record_holds_its_input_loop_at_its_sample_time(name):
    """The design stage stores H_i = phi(G_i dt) at the spec's dt, and the generated step's
    gains are H_i K_i, H_i D_i: its input loop is e^{G_i dt}, whose spectral radius is below 1
    on every slab (the nominal loop's G_i is Hurwitz), while the step's update of u in the
    generated Python is u + dt (H_i (K_i xbar + D_i) - switching)."""
    from scipy.linalg import expm

    root = ROOT / "generated" / name
    d = design_mod.load(root / "design.json")
    dt = d.sample_time
    c = reference.constants(d)
    for i, sl in enumerate(d.slabs):
        G = sl.K[:, d.n:]
        assert sl.H is not None
        np.testing.assert_allclose(sl.H, implemented.input_hold(G, dt), rtol=1e-13, atol=1e-15)
        np.testing.assert_allclose(np.eye(d.m) + dt * c.K[i][:, d.n:], expm(G * dt),
                                   rtol=1e-9, atol=1e-12)
        np.testing.assert_allclose(c.K[i], sl.H @ sl.K, rtol=1e-13, atol=1e-15)
        assert max(abs(np.linalg.eigvals(expm(G * dt)))) < 1.0


def test_rounding_bounds_follow_the_pair_evaluated_not_the_records():
    """The search evaluates many (gamma, delta) on one record: the rounding bounds of the
    switching term must be those of the pair evaluated (measured: the record's initial pair was
    used, and three_tank's search refused the pair its own record then certified)."""
    from dataclasses import replace

    data = json.loads((ROOT / "generated" / "chua" / "design.json").read_text())
    dt = float(data["gains"]["sample_time"])
    g, dl = 3.0 * float(data["gains"]["gamma"]), 0.5 * float(data["gains"]["delta"])
    other = copy.deepcopy(data)
    other["gains"]["gamma"], other["gains"]["delta"] = g, dl
    a = implemented.at_sample_time(replace(implemented.loop_data(data), gamma=g, delta=dl), dt)
    b = implemented.at_sample_time(implemented.loop_data(other), dt)
    assert a.s_max == b.s_max and a.level == b.level and a.ultimate == b.ultimate
