"""PALM (eq. pls, par1-par4): matrices against the paper and against the model itself."""

from __future__ import annotations

import numpy as np
import pytest

# The paper's printed Abar rows 2 and C (section "Inverted Pendulum"), in its slab order
# P0 (origin), P1 = [pi/3, 5pi/12], P2 = [5pi/12, pi/2], P3 = -P1, P4 = -P2.
PAPER_A_ROW2 = {0: 19.6000, 1: 4.7040, 2: 1.5955}
PAPER_C2 = {0: 0.0, 1: 8.6533, 2: 12.3638}
PAPER_B = {0: -0.6667, 1: -0.2667, 2: -0.1585}   # printed; does not follow from the model


def paper_index(slab) -> tuple[int, int]:
    """(paper slab family 0/1/2, sign) of one of our slabs (ordered by ascending x1)."""
    x = slab.operating_point[0]
    fam = 0 if x == 0 else (1 if abs(abs(x) - np.pi / 3) < 1e-12 else 2)
    return fam, int(np.sign(x)) or 1


def test_pendulum_A_C_match_paper(pendulum):
    assert pendulum.origin_slab == 2
    for s in pendulum.slabs:
        fam, sign = paper_index(s)
        assert s.A[0] == pytest.approx([0, 1], abs=1e-12)
        assert s.A[1] == pytest.approx([PAPER_A_ROW2[fam], 0], abs=1e-4)
        assert s.C[0] == 0
        assert s.C[1] == pytest.approx(sign * PAPER_C2[fam] if fam else 0.0, abs=1e-4)


def test_pendulum_B_follows_the_model_not_the_paper(pendulum):
    def g_of(x1):
        return -(1 / 6) * np.cos(x1) / (4 * 0.5 / 3 - (1 / 6) * 2 * 0.5 * np.cos(x1) ** 2)

    for s in pendulum.slabs:
        fam, _ = paper_index(s)
        assert s.B[1, 0] == pytest.approx(g_of(s.operating_point[0]), rel=1e-12)
        assert abs(s.B[1, 0] - PAPER_B[fam]) > 0.1   # the paper's B_i are off by ~2x


@pytest.mark.parametrize("example", ["pendulum", "chua"])
def test_jacobians_match_finite_differences(example, request):
    palm = request.getfixturevalue(example)
    for s in palm.slabs:
        xb = s.operating_point
        J = np.empty((palm.n, palm.N))
        for k in range(palm.N):
            h = 1e-6 * max(1.0, abs(xb[k]))
            e = np.zeros(palm.N)
            e[k] = h
            J[:, k] = (palm.f_numeric(xb + e) - palm.f_numeric(xb - e)) / (2 * h)
        assert np.allclose(J, s.Abar, rtol=1e-6, atol=1e-6)
        # the affine model is exact at the operating point: e_i(xbar*) = 0
        assert np.allclose(palm.error(s, xb), 0, atol=1e-9)
        if s.contains_origin:
            assert np.all(s.C == 0)


@pytest.mark.parametrize("example", ["pendulum", "chua"])
def test_slab_as_degenerate_ellipsoid(example, request):
    """eq. par4: points of the slab satisfy ||Q xbar + f|| <= 1, points outside do not."""
    palm = request.getfixturevalue(example)
    rng = np.random.default_rng(0)
    pts = rng.uniform(palm.lower, palm.upper, size=(2000, palm.N))
    sig = pts @ palm.theta
    for s in palm.slabs:
        inside = (sig >= s.lower) & (sig <= s.upper)
        val = np.abs(pts @ s.Q.ravel() + s.f)
        assert np.all(val[inside] <= 1 + 1e-12)
        assert np.all(val[~inside] > 1 - 1e-12)
        # the quadratic form of par4 is <= 0 exactly on the slab
        M = np.block([[s.Q.T @ s.Q, s.Q.T * s.f], [s.f * s.Q, np.array([[s.f ** 2 - 1]])]])
        z = np.hstack([pts, np.ones((len(pts), 1))])
        q = np.einsum("ij,jk,ik->i", z, M, z)
        assert np.all((q <= 1e-9) == (val <= 1 + 1e-12))


def test_chua_chord_error_closed_form(chua):
    """FACTS.md: on a slab [p, q] the cubic's error along x1 is c(x1-p)(x1-q)(x1+p+q)/C1 for
    the chord; our PALM is a tangent at the centre, whose error is -c (x1-x*)^2 (x1+2x*)/C1."""
    c, C1 = 0.041, 1 / 10.4
    for s in chua.slabs:
        xs = s.operating_point[0]
        for x1 in np.linspace(s.lower, s.upper, 7):
            xb = np.array([x1, 0.3, -0.2, 1.0])
            e = chua.error(s, xb)
            assert e[1:] == pytest.approx([0, 0], abs=1e-12)
            assert e[0] == pytest.approx(-c * (x1 - xs) ** 2 * (x1 + 2 * xs) / C1, abs=1e-9)


def test_slab_of_clamps(pendulum):
    assert pendulum.slab_of(0.0) == 2
    assert pendulum.slab_of(-10.0) == 0
    assert pendulum.slab_of(10.0) == 4
    assert pendulum.slab_of(np.pi / 3 + 1e-9) == 3
