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


def test_decay_rate_holds_on_the_true_sliding_motion(chua):
    """Vdot of the plant's sliding motion <= -mu_i V at points of every slab in the box."""
    rp = prove.palm_from_record(chua)
    k = implemented.loop_data(chua)
    P = np.asarray(chua["certificate"]["theorem2"]["P"], float)
    field = _sliding_field(rp, chua)
    theta = rp.theta
    rng = np.random.default_rng(1)
    pts = rng.uniform(rp.lower, rp.upper, size=(20000, rp.N))
    sig = pts @ theta
    checked = 0
    for i in range(len(chua["slabs"])):
        lo, hi = rp.breakpoints[i], rp.breakpoints[i + 1]
        for xb in pts[(sig >= lo) & (sig <= hi)][:300]:
            V = float(xb @ P @ xb)
            Vdot = float(2.0 * xb @ P @ field(i, xb))
            assert Vdot <= -k.mu[i] * V + 1e-9 * (1.0 + V), (i, xb, Vdot, V)
            checked += 1
    assert checked > 1000


@pytest.mark.slow
def test_sampled_loop_inside_the_certificate(chua):
    """The generated Python controller at half the largest certified sample time, from starts
    inside the implemented-loop set: it stays in X x U and |s| stays below s_max."""
    d = design_mod.load(CHUA / "design.json")
    ctrl = sim.load_generated_controller(CHUA / "python" / f"{d.name}_ismpc.py")
    k = implemented.loop_data(chua)
    dt = 0.5 * chua["certificate"]["implemented"]["max_sample_time"]
    lv = implemented.at_sample_time(k, dt)
    assert lv.holds
    P = np.asarray(chua["certificate"]["theorem2"]["P"], float)
    rng = np.random.default_rng(2)
    starts = []
    while len(starts) < 3:
        xb = rng.uniform(d.lower, d.upper)
        xb[d.n:] = 0.0
        if xb @ P @ xb <= lv.level and xb @ P @ xb >= 0.5 * lv.level:
            starts.append(xb[:d.n])
    for x0 in starts:
        r = sim.simulate(d, x0, t_end=0.05, mode="sampled", sample_time=dt, controller=ctrl)
        assert r.left_region is None and r.status == "completed"
        assert float(np.max(np.linalg.norm(r.s, axis=1))) <= lv.s_max
        xb = np.hstack([r.x, r.u])
        assert float(np.max(np.einsum("ij,jk,ik->i", xb, P, xb))) <= k.c


@pytest.mark.slow
def test_failures_begin_beyond_the_certified_sample_time(chua):
    """Monte Carlo above the certified maximum: where the loop first leaves X x U, the
    certificate must not claim that sample time (the ratio is its conservatism)."""
    d = design_mod.load(CHUA / "design.json")
    ctrl = sim.load_generated_controller(CHUA / "python" / f"{d.name}_ismpc.py")
    top = chua["certificate"]["implemented"]["max_sample_time"]
    P = np.asarray(chua["certificate"]["theorem2"]["P"], float)
    level = chua["certificate"]["implemented"]["continuous"]["level"]
    rng = np.random.default_rng(3)
    starts = []
    while len(starts) < 6:
        xb = rng.uniform(d.lower, d.upper)
        xb[d.n:] = 0.0
        if 0.5 * level <= xb @ P @ xb <= level:
            starts.append(xb[:d.n])
    first_fail = None
    for dt in (1e-3, 4e-3, 1.6e-2, 6.4e-2):
        left = sum(sim.simulate(d, x0, t_end=1.0, mode="sampled", sample_time=dt,
                                controller=ctrl).left_region is not None for x0 in starts)
        if left:
            first_fail = dt
            break
    assert first_fail is not None, "no failure up to 64 ms: the ladder is too short"
    assert first_fail > top
