"""Theorem 2 with a Young weight mu (certify.theorem2_blocks, the design search's mu scan).

The proof of Theorem 2 bounds two cross terms by Young's inequality; the printed LMI (eq. lmi2) is
mu = 1, and any mu > 0 proves the same Vdot < 0. These tests hold a design at mu != 1 to the true
plant: the stored weight is the one re-checked, and the sliding motion of the plant itself
decreases V at the certified rate.
"""

from __future__ import annotations

import copy
import json
from functools import cache

import numpy as np
import pytest
from test_implemented import assert_decay_on_the_true_sliding_motion

from ismpc_gen import bounds as bounds_mod
from ismpc_gen import certify, design, model, spec, synthesis
from ismpc_gen.errors import InfeasibleError


@cache
def _vdp_text(weight: float | None) -> str:
    text = spec.example_path("vanderpol").read_text(encoding="utf-8")
    if weight is not None:
        text = text.replace('bounds = "certified"',
                            f'bounds = "certified"\nyoung_weight = {weight}')
    return text


@cache
def _tree(weight: float | None) -> str:
    s = spec.parse_spec(_vdp_text(weight), origin="test")
    b = bounds_mod.compute_bounds(model.build_palm(s), workers=1)
    return json.dumps(design.from_synthesis(synthesis.synthesize(b)).data)


@pytest.fixture(scope="module")
def weighted() -> dict:
    return json.loads(_tree(8.0))


def test_the_given_weight_is_recorded_and_rechecked(weighted):
    t2 = weighted["certificate"]["theorem2"]
    assert t2["young_weight"] == 8.0
    assert all(c.ok for c in certify.check_tree(weighted))
    # the record is re-checked at its own weight: far from it the same P and eta fail
    for bad in (1e-4, 1e4):
        t = copy.deepcopy(weighted)
        t["certificate"]["theorem2"]["young_weight"] = bad
        failing = {c.label for c in certify.check_tree(t) if not c.ok}
        assert failing & {"theorem2.slab", "theorem2.origin"}, bad
    t = copy.deepcopy(weighted)
    t["certificate"]["theorem2"]["young_weight"] = -1.0
    assert any(c.label.startswith("certificate.malformed") for c in certify.check_tree(t))


def test_a_record_without_the_field_is_the_printed_lmi():
    t = json.loads(_tree(None))
    assert t["certificate"]["theorem2"]["young_weight"] == 1.0     # mu = 1 designed it
    del t["certificate"]["theorem2"]["young_weight"]
    assert certify.young_weight(t["certificate"]["theorem2"]) == 1.0
    assert all(c.ok for c in certify.check_tree(t))


def test_the_weighted_certificate_holds_on_the_true_sliding_motion(weighted):
    """Vdot of the plant's sliding motion (S = R2^T P, the true error) <= -mu_i V, mu_i the
    decay the weighted Theorem 2 blocks certify, at points of every slab in the box."""
    assert_decay_on_the_true_sliding_motion(weighted, seed=3)


def test_young_bound_is_the_cross_term_inequality():
    """The quadratic form of a weighted block bounds the exact cross term for every mu: with
    a = M R2 (R2^T P R2)^-1 R2^T P x and b = M R1 w (M^2 = P), -2 a^T b <= mu a^T a + b^T b / mu."""
    rng = np.random.default_rng(5)
    n, m = 3, 1
    N = n + m
    R1, R2 = np.eye(N)[:, :n], np.eye(N)[:, n:]
    for _ in range(200):
        G = rng.normal(size=(N, N))
        P = G @ G.T + 0.1 * np.eye(N)
        Q = R2.T @ P @ R2
        x, w = rng.normal(size=N), rng.normal(size=n)
        mu = float(np.exp(rng.uniform(-4, 4)))
        exact = -2.0 * x @ P @ R2 @ np.linalg.solve(Q, R2.T @ P @ R1 @ w)
        bound = mu * x @ P @ R2 @ np.linalg.solve(Q, R2.T @ P @ x) + w @ R1.T @ P @ R1 @ w / mu
        assert exact <= bound + 1e-9 * (1.0 + abs(bound))


@pytest.mark.slow
def test_search_takes_a_weight_only_when_the_printed_one_fails():
    """pendulum_actuator: Theorem 2 at mu = 1 fails on every eps point of its spec box; the
    search's mu scan designs it there, in the paper's form, and says so in every row."""
    text = spec.example_path("pendulum_actuator").read_text(encoding="utf-8")
    text = text.replace('bounds = "certified"', 'bounds = "certified"\nregion = "given"')
    b = bounds_mod.compute_bounds(model.build_palm(spec.parse_spec(text, origin="test")))
    syn = synthesis.synthesize(b)
    assert syn.theorem2.form == "paper" and syn.theorem2.young != 1.0
    rows = syn.attempt_rows
    assert rows[-1].result == "designed" and f"; mu = {syn.theorem2.young:g}" in rows[-1].eps
    # every row at the printed weight failed, on the spec's partition and on any refinement
    assert all(r.result != "Theorem 2 feasible" for r in rows if "; mu = " not in r.eps)
    assert rows[0].slabs == len(b.palm.slabs) and "; mu = " not in rows[0].eps
    tree = design.from_synthesis(syn).data
    assert tree["certificate"]["theorem2"]["young_weight"] == syn.theorem2.young
    assert all(c.ok for c in certify.check_tree(tree))


def test_report_and_view_name_the_weight(weighted):
    from ismpc_gen import report

    d = design.from_dict(weighted)
    assert d.certificate.young_weight == 8.0
    text = "\n".join(report._gains_section(d))
    assert "Young weight mu = 8" in text and "S = R2^T P" in text
    plain = json.loads(_tree(None))
    plain_d = design.from_dict(plain)
    assert plain_d.certificate.young_weight == 1.0
    assert "Young weight" not in "\n".join(report._gains_section(plain_d))


def test_a_failed_search_scanned_the_weight_and_a_fixed_weight_is_a_next_step():
    from test_synthesis import OFF_THETA, _spec_bounds

    with pytest.raises(InfeasibleError) as info:
        synthesis.synthesize(_spec_bounds(OFF_THETA))
    assert any("; mu = " in a for a in info.value.attempts)    # the scan ran, and is listed
    assert "unset design.young_weight" not in info.value.hint
    with pytest.raises(InfeasibleError) as info:
        synthesis.synthesize(_spec_bounds(OFF_THETA + "young_weight = 1\n"))
    assert not any("; mu = " in a for a in info.value.attempts)
    assert "unset design.young_weight (fixed at 1)" in info.value.hint
