"""Theorem 2 with a Young weight mu (certify.theorem2_blocks, the design search's mu scan).

The proof of Theorem 2 bounds two cross terms by Young's inequality; the printed LMI (eq. lmi2) is
mu = 1, and any mu > 0 proves the same Vdot < 0. These tests hold a design at mu != 1 to the true
plant: the stored weight is the one re-checked, and the sliding motion of the plant itself
decreases V at the certified rate.
"""

from __future__ import annotations

import copy
import json
import math
from functools import cache

import numpy as np
import pytest
from test_implemented import assert_decay_on_the_true_sliding_motion

from ismpc_gen import assemble, certify, design, model, pipeline, spec, synthesis
from ismpc_gen import bounds as bounds_mod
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
    return json.dumps(assemble.from_synthesis(pipeline.synthesize(b)).data)


@pytest.fixture(scope="module")
def weighted() -> dict:
    return json.loads(_tree(8.0))


@pytest.mark.slow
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


@pytest.mark.slow
def test_a_record_without_the_field_is_the_printed_lmi():
    t = json.loads(_tree(None))
    assert t["certificate"]["theorem2"]["young_weight"] == 1.0     # mu = 1 designed it
    del t["certificate"]["theorem2"]["young_weight"]
    assert certify.young_weight(t["certificate"]["theorem2"]) == 1.0
    assert all(c.ok for c in certify.check_tree(t))


@pytest.mark.slow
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
    syn = pipeline.synthesize(b)
    assert syn.theorem2.form == "paper" and syn.theorem2.young != 1.0
    rows = syn.attempt_rows
    assert rows[-1].result == "designed" and f"; mu = {syn.theorem2.young:g}" in rows[-1].eps
    # every row at the printed weight failed, on the spec's partition and on any refinement
    assert all(r.result != "Theorem 2 feasible" for r in rows if "; mu = " not in r.eps)
    assert rows[0].slabs == len(b.palm.slabs) and "; mu = " not in rows[0].eps
    tree = assemble.from_synthesis(syn).data
    assert tree["certificate"]["theorem2"]["young_weight"] == syn.theorem2.young
    assert all(c.ok for c in certify.check_tree(tree))


@pytest.mark.slow
def test_report_and_view_name_the_weight(weighted):
    from ismpc_gen import report

    d = design.from_dict(weighted)
    assert d.certificate.young_weight == 8.0
    text = "\n".join(report.gains_section(d))
    assert "Young weight mu = 8" in text and "S = R2^T P" in text
    plain = json.loads(_tree(None))
    plain_d = design.from_dict(plain)
    assert plain_d.certificate.young_weight == 1.0
    assert "Young weight" not in "\n".join(report.gains_section(plain_d))


@pytest.mark.slow
def test_a_failed_search_scanned_the_weight_and_a_fixed_weight_is_a_next_step():
    from test_synthesis import OFF_THETA, _spec_bounds

    with pytest.raises(InfeasibleError) as info:
        pipeline.synthesize(_spec_bounds(OFF_THETA))
    assert any("; mu = " in a for a in info.value.attempts)    # the scan ran, and is listed
    assert "unset design.young_weight" not in info.value.hint
    with pytest.raises(InfeasibleError) as info:
        pipeline.synthesize(_spec_bounds(OFF_THETA + "young_weight = 1\n"))
    assert not any("; mu = " in a for a in info.value.attempts)
    assert "unset design.young_weight (fixed at 1)" in info.value.hint


@pytest.mark.slow
def test_the_closest_miss_is_the_larger_eps_margin_of_either_weight():
    """A failed partition keeps two closest misses, at mu = 1 and among the weighted rows; the
    one refinement targets and the error reports is the one with the larger eps margin k, and
    that k holds: Theorem 2's phase 1 is feasible at k times its eps, at its own weight."""
    from test_synthesis import OFF_THETA, _spec_bounds

    from ismpc_gen.progress import SILENT

    b = _spec_bounds(OFF_THETA)
    o = synthesis.records.read_options(b.palm.spec.design)
    solver = synthesis.sdp.Solver()
    best = synthesis.records.ClosestMiss()
    found = synthesis.search.search_partition(b, o, solver, SILENT, [], best, None)
    assert not found and best.weighted is not None and best.weighted.Kz is not None
    miss = synthesis.diagnostics.closest(b, best, solver)
    young = synthesis.theorem2.young_weight
    assert young(best.o) == 1.0 and young(best.weighted.o) != 1.0
    assert miss.k == max(best.k, best.weighted.k)
    assert miss is best or miss.k > best.k                   # a tie keeps the printed weight
    ctx = synthesis.scaling.context(b.palm, miss.o.rows_mode)
    if miss.k > 0:
        scaled = tuple((miss.k * a, miss.k * g) for a, g in miss.eps)
        tp, _ = synthesis.theorem2.phase1(ctx, b.palm, miss.Kz, miss.Dz, scaled, miss.o, solver)
        assert tp < 0
    # and the choice is made by k, not by phase 1's eigenvalue (whose scale depends on mu)
    lo, hi = sorted((best, best.weighted), key=lambda m: m.k)
    for m, k in ((lo, 0.0), (hi, 0.5)):
        m.k = k
    assert synthesis.diagnostics.closest(b, best, solver) is hi


def _landscape_search(monkeypatch, eig):
    """Run the weight scan on a synthetic phase 1: ``eig(mu, t)`` for eps point t. Returns
    (options, max eig, eps name, scored rows as (eps name, mu), the weighted closest miss)."""
    o = synthesis.records.read_options(spec.parse_spec(_vdp_text(None), origin="test").design)
    assert o.young is None and o.search
    cands = [(f"t = {t:g}", ((t, 0.0),)) for t in synthesis.EPS_POINTS]

    def phase1(ctx, palm, Kz, Dz, eps, v, solver):
        return eig(synthesis.theorem2.young_weight(v), eps[0][0]), [("theorem2.slab", 0, 0.0)]

    monkeypatch.setattr(synthesis.theorem2, "phase1", phase1)
    scored = [(eig(1.0, e[0][0]), n, e) for n, e in cands]
    rows = []
    best = synthesis.records.ClosestMiss()
    v, tp, name, _ = synthesis.search.young_search(None, None, [np.eye(1)], [np.zeros(1)], o,
                                                   cands, scored, None,
                                                   lambda n, *a, **k: rows.append(n), best)
    return v, tp, name, rows, best


def test_the_weight_scan_follows_a_better_eps_point_to_its_own_weight(monkeypatch):
    """The paper's pendulum box in miniature: at mu = 1 the point t = 0.97 looks best and no
    weight makes it feasible (its eigenvalue only falls towards a floor as mu grows, which
    sends the scan to large weights); at the best weight t = 0.03 becomes the best point, and
    it is feasible only near mu = 64. The scan must get there, and stop at the first
    feasible row."""
    def eig(mu, t):
        if t == 0.03:
            return 0.1 if mu == 1.0 else -0.001 + 1e-3 * (math.log2(mu) - 6.0) ** 2
        if mu == 1.0:
            return 0.09 if t == 0.97 else 0.095
        return 0.07 + 0.01 / mu

    v, tp, name, rows, best = _landscape_search(monkeypatch, eig)
    assert (v.young, name) == (64.0, "t = 0.03") and tp < 0
    assert rows[-1] == synthesis.search.weighted("t = 0.03", 64.0)      # stopped there
    assert best.weighted is None and best.max_eig == tp
    assert synthesis.theorem2.young_weight(best.o) == 64.0
    # the first pass scanned the grid at the mu = 1 best point, t = 0.97
    first = [r for r in rows if r.startswith("t = 0.97; ")]
    assert len(first) >= len(synthesis.YOUNG_GRID)


def test_the_weight_scan_stops_at_the_first_feasible_weight(monkeypatch):
    v, tp, name, rows, _ = _landscape_search(
        monkeypatch, lambda mu, t: -0.01 if mu == 16.0 else 0.05)
    assert v.young == 16.0 and tp < 0 and name == "t = 0.5"
    weighted = synthesis.search.weighted
    assert rows == [weighted("t = 0.5", 4.0), weighted("t = 0.5", 16.0)]


def test_a_weight_that_never_helps_returns_the_printed_one(monkeypatch):
    v, tp, name, rows, _ = _landscape_search(
        monkeypatch, lambda mu, t: 0.05 if mu == 1.0 else 0.05 + abs(math.log(mu)))
    assert v.young is None and tp == 0.05
    assert len(rows) == len(synthesis.YOUNG_GRID) + 4        # the grid, the two best's neighbours
