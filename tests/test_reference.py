"""The NumPy reference step (Theorem 1 eq. ``cont``, eq. ``errd``, eq. ``resurf``)."""

from __future__ import annotations

import math

import numpy as np
import pytest

from ismpc_gen import reference
from ismpc_gen.reference import BAD_DT, NONFINITE, OK, OUTSIDE_REGION, Controller


def test_constants_against_design_matrices(fixture_design):
    d = fixture_design
    c = reference.constants(d)
    n = d.n
    Sx, Su = d.S[:, :n], d.S[:, n:]
    np.testing.assert_allclose(c.Su_inv @ Su, np.eye(d.m), atol=1e-12)
    for i, sl in enumerate(d.slabs):
        # M_i = S [A_i B_i; K_i] = S_x [A_i B_i] + S_u K_i, c_i = S_x C_i + S_u D_i
        np.testing.assert_allclose(c.M[i], Sx @ np.hstack([sl.A, sl.B]) + Su @ sl.K,
                                   rtol=1e-13, atol=1e-13 * np.abs(c.M[i]).max())
        np.testing.assert_allclose(c.c[i], Sx @ sl.C + Su @ sl.D, rtol=1e-13, atol=1e-12)
    assert c.slab_count == len(d.slabs) and c.N == d.N
    with pytest.raises(ValueError, match="read-only"):
        c.M[0][0, 0] = 1.0


def test_locate_counts_breakpoints_and_flags_the_box(fixture_design):
    c = reference.constants(fixture_design)
    bps = c.breakpoints
    k = int(np.argmax(np.abs(c.theta)))
    for j, bp in enumerate(bps):
        xb = np.zeros(c.N)
        for value, want in ((bp, min(j, c.slab_count - 1)),
                            (np.nextafter(bp, -np.inf), max(j - 1, 0)),
                            (np.nextafter(bp, np.inf), min(j, c.slab_count - 1))):
            xb[:] = 0.0
            xb[k] = value / c.theta[k]
            sigma = float(c.theta @ xb)
            i, _ = reference.locate(c, xb)
            expect = int(np.searchsorted(bps, sigma, side="right")) - 1
            assert i == min(max(expect, 0), c.slab_count - 1)
            if sigma == value:
                assert i == want
    inside = (c.lower + c.upper) / 2
    assert reference.locate(c, inside)[1] is False
    assert reference.locate(c, c.lower)[1] is False and reference.locate(c, c.upper)[1] is False
    for j in range(c.N):
        out = inside.copy()
        out[j] = c.upper[j] + 1e-9 * max(1.0, abs(c.upper[j]))
        assert reference.locate(c, out)[1] is True
    nan = inside.copy()
    nan[0] = math.nan
    assert reference.locate(c, nan) == (0, True)


def test_udot_is_eq_cont(mimo_design):
    d = mimo_design
    c = reference.constants(d)
    rng = np.random.default_rng(3)
    for i, sl in enumerate(d.slabs):
        xb = rng.normal(size=d.N)
        s = rng.normal(size=d.m) * 0.1
        rho = d.gamma + sl.alpha + sl.upsilon_coeff * math.sqrt(sum(v * v for v in xb))
        want = sl.K @ xb + sl.D - rho * np.linalg.solve(d.S[:, d.n:], s) / (
            math.sqrt(sum(v * v for v in s)) + d.delta)
        np.testing.assert_allclose(reference.udot(c, i, xb, s), want, rtol=1e-12)


def _palm_plant_step(d, i, x, u, dt):
    sl = d.slabs[i]
    return x + dt * (sl.A @ x + sl.B @ u + sl.C)


def test_step_on_the_palm_obeys_the_sliding_recursion(fixture_design):
    """On the PALM itself (Euler, same dt), eqs. ``resurf`` and ``cont`` give exactly
    s_{k+1} = (1 - dt rho_k / (||s_k|| + delta)) s_k, on every slab; a measurement offset
    starts s != 0."""
    d = fixture_design
    c = reference.constants(d)
    width = d.upper[: d.n] - d.lower[: d.n]
    for i in range(len(d.slabs)):
        x = np.array(d.slabs[i].operating_point[: d.n]) + 0.001 * width
        k = int(np.argmax(np.abs(d.theta[: d.n])))       # centre sigma in slab i
        x[k] += ((d.breakpoints[i] + d.breakpoints[i + 1]) / 2 - d.theta[: d.n] @ x) / d.theta[k]
        ctl = Controller(d, x)
        np.testing.assert_allclose(ctl.surface(x), 0.0, atol=0.0)
        dt = 0.05 / max(1.0, float(np.abs(c.K[i][:, d.n:]).max()), d.gamma / d.delta)
        x = x + 1e-3 * width                                 # offset: s becomes non-zero
        s = ctl.surface(x)
        assert np.linalg.norm(s) > 0
        for k in range(30):
            xb = np.concatenate([x, ctl.u])
            j, outside = reference.locate(c, xb)        # the plant may drift to a neighbour
            assert not outside and (k > 0 or j == i)
            rho = d.gamma + c.alpha[j] + c.upsilon_coeff[j] * np.linalg.norm(xb)
            shrink = 1.0 - dt * rho / (np.linalg.norm(s) + d.delta)
            u_before = ctl.u.copy()
            ctl.step(x, dt)
            assert ctl.status == OK and ctl.region == j
            x = _palm_plant_step(d, j, x, u_before, dt)
            s_next = ctl.surface(x)
            np.testing.assert_allclose(s_next, shrink * s, rtol=1e-6,
                                       atol=1e-9 * np.abs(d.S).max())
            s = s_next


def test_step_updates_integral_and_u(mimo_design):
    d = mimo_design
    x0 = np.array([0.1, -0.2])
    u0 = np.array([0.5, -0.5])
    ctl = Controller(d, x0, u0)
    assert ctl.status == OK and ctl.region == -1
    np.testing.assert_array_equal(ctl.xbar0, np.concatenate([x0, u0]))
    x = np.array([0.3, 0.1])
    dt = 1e-3
    xb = np.concatenate([x, u0])
    i = int(np.count_nonzero(d.breakpoints[1:-1] <= d.theta @ xb))
    sl = d.slabs[i]
    s = d.S @ (xb - ctl.xbar0)
    rho = d.gamma + sl.alpha + sl.upsilon_coeff * np.linalg.norm(xb)
    ud = sl.K @ xb + sl.D - rho * np.linalg.inv(d.S[:, d.n:]) @ s / (np.linalg.norm(s) + d.delta)
    integrand = d.S @ np.concatenate([sl.A @ x + sl.B @ u0 + sl.C, sl.K @ xb + sl.D])
    u = ctl.step(x, dt)
    np.testing.assert_allclose(u, u0 + dt * ud, rtol=1e-13)
    np.testing.assert_allclose(ctl.integral, dt * integrand, rtol=1e-12)
    assert ctl.region == i and ctl.status == OK
    u[0] = 99.0                      # step returns a copy
    assert ctl.u[0] != 99.0


def test_default_u0_and_dt(pendulum_design):
    d = pendulum_design
    a = Controller(d, [0.1, 0.0])
    b = Controller(d, [0.1, 0.0], [0.0])
    np.testing.assert_array_equal(a.u, [0.0])
    np.testing.assert_array_equal(a.step([0.12, 0.1]), b.step([0.12, 0.1], d.sample_time))


@pytest.mark.parametrize("bad", [math.nan, math.inf, -math.inf])
def test_nonfinite_input_keeps_the_state(pendulum_design, bad):
    ctl = Controller(pendulum_design, [0.1, 0.0])
    ctl.step([0.11, 0.05], 1e-4)
    u, integral = ctl.u.copy(), ctl.integral.copy()
    out = ctl.step([bad, 0.0], 1e-4)
    assert ctl.status == NONFINITE and ctl.region == -1
    np.testing.assert_array_equal(out, u)
    np.testing.assert_array_equal(ctl.integral, integral)


@pytest.mark.parametrize("dt", [0.0, -1e-3, math.nan, math.inf])
def test_bad_dt_keeps_the_state(pendulum_design, dt):
    ctl = Controller(pendulum_design, [0.1, 0.0])
    ctl.step([0.11, 0.05], 1e-4)
    u = ctl.u.copy()
    np.testing.assert_array_equal(ctl.step([0.1, 0.0], dt), u)
    assert ctl.status == BAD_DT
    ctl.step([math.nan, 0.0], dt)
    assert ctl.status == BAD_DT | NONFINITE
    assert reference.flag_names(ctl.status) == "NONFINITE|BAD_DT"


def test_outside_box_uses_nearest_slab_and_flags(pendulum_design):
    d = pendulum_design
    ctl = Controller(d, [0.0, 0.0])
    ctl.step([d.upper[0] + 0.2, 0.0], 1e-5)
    assert ctl.status == OUTSIDE_REGION and ctl.region == len(d.slabs) - 1
    ctl.step([0.0, d.lower[1] - 1.0], 1e-5)
    assert ctl.status == OUTSIDE_REGION and ctl.region == d.origin_slab
    assert np.all(np.isfinite(ctl.u))


def test_overflow_is_flagged_and_the_state_kept(pendulum_design):
    ctl = Controller(pendulum_design, [0.0, 0.0])
    ctl.step([0.01, 0.0], 1e-5)
    u = ctl.u.copy()
    ctl.step([1e300, 1e300], 1e-5)
    assert ctl.status == OUTSIDE_REGION | NONFINITE
    assert ctl.region == len(pendulum_design.slabs) - 1
    np.testing.assert_array_equal(ctl.u, u)


def test_init_flags(pendulum_design):
    d = pendulum_design
    ctl = Controller(d, [math.nan, 0.0], [1.0])
    assert ctl.status == NONFINITE
    np.testing.assert_array_equal(ctl.u, [0.0])
    np.testing.assert_array_equal(ctl.xbar0, np.zeros(3))
    assert ctl.init([d.upper[0] + 1.0, 0.0]) == OUTSIDE_REGION
    assert ctl.init([0.0, 0.0], [1.0]) == OK
    assert reference.flag_names(OK) == "OK"


def test_ordered_linear_algebra_matches_numpy():
    rng = np.random.default_rng(11)
    for m in (1, 2, 3, 5):
        A = rng.normal(size=(m, m)) + 3 * np.eye(m)
        np.testing.assert_allclose(reference.inverse(A) @ A, np.eye(m), atol=1e-13)
        B = rng.normal(size=(m, 4))
        x = rng.normal(size=m)
        np.testing.assert_allclose(reference.matmul(A, B), A @ B, rtol=1e-14, atol=1e-14)
        np.testing.assert_allclose(reference.matvec(A, x), A @ x, rtol=1e-14, atol=1e-14)
    # left-to-right order, exactly: (1e16 + 1) - 1e16 loses the 1, as the C loop does
    assert reference.dot([1e16, 1.0, -1e16], [1.0, 1.0, 1.0]) == 0.0
    assert reference.norm([3.0, 4.0]) == 5.0
    assert reference.norm([1e200, 1e200]) == math.inf          # overflows like the C code
    with pytest.raises(np.linalg.LinAlgError, match="S_u is singular"):
        reference.inverse([[1.0, 2.0], [2.0, 4.0]])


# ----------------------------------------------------------------------------- issue 12

def _chua():
    from pathlib import Path

    from ismpc_gen import design as design_mod
    return design_mod.load(Path(__file__).resolve().parent.parent / "generated" / "chua"
                           / "design.json")


def test_certified_margin_is_the_quadratic_form_over_level():
    d = _chua()
    inv = d.invariant_set
    ctl = Controller(d, [0.1, 0.0, 0.2], [0.5])
    xb = np.array([0.1, 0.0, 0.2, 0.5])
    want = float(xb @ inv.P @ xb) / inv.level
    assert ctl.certified_margin([0.1, 0.0, 0.2]) == pytest.approx(want, rel=1e-13)
    assert ctl.certified_margin([0.0, 0.0, 0.0]) < 1.0
    # the axis intercept along x1 is on the set's boundary: beyond it the margin exceeds 1
    c = reference.constants(d)
    on_axis = Controller(d, [0.0, 0.0, 0.0])             # u = 0: xbar on the x1 axis
    assert on_axis.certified_margin([c.axis_intercepts[0], 0.0, 0.0]) == pytest.approx(
        1.0, rel=1e-9)
    far = [2.0 * c.axis_intercepts[0], 0.0, 0.0]
    assert ctl.certified_margin(far) > 1.0
    for bad in ([math.nan, 0.0, 0.0], [math.inf, 0.0, 0.0], [1e200, -1e200, 1e200]):
        m = ctl.certified_margin(bad)
        assert m == reference.MARGIN_INVALID and m > 1.0


def test_no_certified_set_gives_the_invalid_margin(pendulum_design):
    ctl = Controller(pendulum_design, [0.0, 0.0])
    assert not ctl.constants.has_certified_set
    assert ctl.certified_margin([0.0, 0.0]) == reference.MARGIN_INVALID


def test_outside_is_the_first_index_and_follows_the_flag(pendulum_design):
    c = reference.constants(pendulum_design)
    ctl = Controller(c, [0.0, 0.0])
    assert ctl.outside == -1
    x = [c.upper[0] + 1.0, c.upper[1] + 1.0]
    ctl.step(x)
    assert ctl.outside == 0 and ctl.status & OUTSIDE_REGION
    ctl.step([0.0, c.lower[1] - 1.0])
    assert ctl.outside == 1 and ctl.status & OUTSIDE_REGION
    ctl.step([math.nan, c.lower[1] - 1.0])
    assert ctl.outside == -1 and ctl.status == NONFINITE          # rejected call
    ctl.step([0.0, 0.0], dt=-1.0)
    assert ctl.outside == -1 and ctl.status == BAD_DT
    ctl.init([0.0, 0.0], [c.upper[2] + 1.0])
    assert ctl.outside == 2 and ctl.status == OUTSIDE_REGION


def test_rounding_scale_bounds_a_reordered_evaluation(fixture_design):
    """Every output of a step evaluated in reverse summation order stays within
    2 gamma_k * scale of the reference (the derived fast-math bound, checked in Python)."""
    c = reference.constants(fixture_design)
    gamma = 2 * reference.rounding_gamma(c.n, c.m, 2.0 ** -53)
    ctl = Controller(c, (c.lower[:c.n] + c.upper[:c.n]) / 4)
    rng = np.random.default_rng(1)
    for _ in range(50):
        x = c.lower[:c.n] + rng.random(c.n) * (c.upper[:c.n] - c.lower[:c.n])
        s_ref = ctl.surface(x)
        xb = np.concatenate([x, ctl.u])
        rev = np.array([sum(float(a) * float(b) for a, b in
                            reversed(list(zip(row, xb - ctl.xbar0)))) for row in c.S])
        s_rev = rev - ctl.integral
        ctl.step(x, 1e-4)
        assert np.all(np.abs(s_rev - s_ref) <= gamma * ctl.rounding.s_scale + 1e-300)
