"""python-control interop: the committed designs as StateSpace systems, checked against the
design's own arrays and against what its Lemma 1 certificate promises."""

from __future__ import annotations

import sys
from pathlib import Path

import numpy as np
import pytest

from ismpc_gen import design as design_mod
from ismpc_gen import interop
from ismpc_gen.executor import MissingExtraError

ROOT = Path(__file__).resolve().parents[1]
NAMES = ["chua", "pendulum"]



def _has_control() -> bool:
    try:
        import control  # noqa: F401
    except ImportError:
        return False
    return True


needs_control = pytest.mark.skipif(
    not _has_control(),
    reason='python-control is not installed (pip install "ismpc-gen[control]")')


def _design(name: str):
    return design_mod.load(ROOT / "generated" / name / "design.json")


def _acl(s) -> np.ndarray:
    """The closed loop built here from the design fields, independently of the module:
    ``udot = K_i xbar + D_i`` stacked under ``x' = A_i x + B_i u + C_i``."""
    n, m = s.A.shape[0], s.B.shape[1]
    N = n + m
    M = np.zeros((N, N))
    M[:n, :n] = s.A
    M[:n, n:] = s.B
    M[n:, :] = s.K
    return M


def _match(a, b) -> float:
    """Largest distance between two multisets of eigenvalues, paired optimally."""
    from scipy.optimize import linear_sum_assignment

    a, b = np.asarray(a, complex), np.asarray(b, complex)
    assert a.shape == b.shape
    cost = np.abs(a[:, None] - b[None, :])
    r, c = linear_sum_assignment(cost)
    return float(cost[r, c].max())


@needs_control
@pytest.mark.parametrize("name", NAMES)
def test_palm_systems_are_the_designs_arrays(name):
    d = _design(name)
    systems = interop.palm_systems(ROOT / "generated" / name)       # a directory works too
    assert len(systems) == len(d.slabs)
    for s, g in zip(d.slabs, systems):
        assert g.isctime() and g.name == f"{d.name}_palm_{s.index}"
        np.testing.assert_array_equal(g.A, s.A)
        np.testing.assert_array_equal(g.B[:, :d.m], s.B)
        np.testing.assert_array_equal(g.B[:, d.m], s.C)              # the affine column
        np.testing.assert_array_equal(g.C, np.eye(d.n))
        np.testing.assert_array_equal(g.D, np.zeros((d.n, d.m + 1)))
        assert g.input_labels == [*d.inputs, interop.AFFINE_INPUT]
        assert g.state_labels == list(d.states) == g.output_labels


@needs_control
@pytest.mark.parametrize("name", NAMES)
def test_closed_loop_systems_are_the_nominal_loop(name):
    d = _design(name)
    systems = interop.closed_loop_systems(d)
    assert len(systems) == len(d.slabs)
    for s, g in zip(d.slabs, systems):
        M = _acl(s)
        np.testing.assert_array_equal(g.A, M)
        np.testing.assert_array_equal(g.B[:, 0], np.concatenate([s.C, s.D]))
        np.testing.assert_array_equal(g.C, np.eye(d.N))
        np.testing.assert_array_equal(g.D, np.zeros((d.N, 1)))
        assert g.state_labels == [*d.states, *d.inputs] and g.input_labels == ["one"]
        ev = np.linalg.eigvals(M)
        assert _match(g.poles(), ev) <= 1e-9 * max(1.0, np.abs(ev).max())
    # the same numbers as the reference step's integrand S [Abar_i; K_i] + dM_i,
    # S [C_i; D_i] + dc_i (the one-sample drift of s the step also integrates)
    from ismpc_gen.reference import constants

    c = constants(d)
    law = constants(d, step=False)           # the continuous law: no one-sample corrections
    for i, s in enumerate(d.slabs):
        Acl, cv = interop.closed_loop_matrices(s)
        np.testing.assert_allclose(np.asarray(d.S) @ Acl, law.M[i], rtol=1e-12, atol=1e-12)
        dM = np.zeros_like(c.M[i]) if s.dM is None else s.dM
        dc = np.zeros_like(c.c[i]) if s.dc is None else s.dc
        np.testing.assert_allclose(np.asarray(d.S) @ Acl + dM, c.M[i], rtol=1e-12, atol=1e-12)
        np.testing.assert_allclose(np.asarray(d.S) @ cv + dc, c.c[i], rtol=1e-12, atol=1e-12)


@needs_control
@pytest.mark.parametrize("name", NAMES)
def test_what_lemma1_certifies_holds(name):
    """Lemma 1 (``certificate.lemma1``, decay rate ``a``, ``V = xbar^T W^-1 xbar``): the origin
    slab's nominal loop is Hurwitz with every pole left of ``-a`` (``Acl W + W Acl^T + 2 a W <
    0``); on every other slab ``Vdot + 2 a V < 0`` along the affine loop, on that slab only
    (the S-procedure on ``|Q xbar + f| <= 1``: that alone does not make Acl_i Hurwitz, so it
    is checked on points of the slab instead)."""
    d = _design(name)
    l1 = d.data["certificate"]["lemma1"]
    a = float(l1["decay_rate"])
    assert a > 0
    W = np.array(l1["W"], float)
    assert np.linalg.eigvalsh(W)[0] > 0
    Wi = np.linalg.inv(W)
    rng = np.random.default_rng(0)
    pts = d.lower + rng.random((40000, d.N)) * (d.upper - d.lower)
    for s, g in zip(d.slabs, interop.closed_loop_systems(d)):
        Acl, c = g.A, g.B[:, 0]
        if s.contains_origin:
            np.testing.assert_array_equal(c, 0.0)                      # Cbar_0 = 0
            assert np.all(g.poles().real < -a), g.poles()
            lyap = Acl @ W + W @ Acl.T + 2 * a * W
            assert np.linalg.eigvalsh((lyap + lyap.T) / 2)[-1] < 0
            inside = pts
        else:
            inside = pts[np.abs(pts @ np.asarray(s.Q).ravel() + s.f) <= 1]
            assert len(inside) > 100
        V = np.einsum("ki,ij,kj->k", inside, Wi, inside)
        Vdot = 2 * np.einsum("ki,ij,kj->k", inside, Wi, inside @ Acl.T + c)
        assert np.all(Vdot + 2 * a * V < 0), (s.index, np.max((Vdot + 2 * a * V) / V))


@needs_control
def test_bad_slab_index_names_the_range():
    d = _design("pendulum")
    with pytest.raises(IndexError, match=r"slabs 0 \.\. 16, not 17"):
        interop.closed_loop_system(d, 17)


def test_numpy_matrices_need_no_control():
    d = _design("chua")
    Acl, c = interop.closed_loop_matrices(d.slabs[0])
    np.testing.assert_array_equal(Acl, _acl(d.slabs[0]))
    assert c.shape == (d.N,)


def test_missing_control_names_the_extra(monkeypatch):
    monkeypatch.setitem(sys.modules, "control", None)                  # import fails
    with pytest.raises(MissingExtraError, match=r'pip install "ismpc-gen\[control\]"'):
        interop.palm_system(_design("pendulum"), 0)
