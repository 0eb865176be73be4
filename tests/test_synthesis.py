"""Synthesis stage: Lemma 1, Theorem 2, Theorem 1, invariant set, Algorithm 2's loop.

Small Chua partitions with explicit eps keep this file fast; every property is re-derived here
from the model (eigenvalues, physical-coordinate LMIs, sampled Lyapunov derivatives).
"""

from __future__ import annotations

from functools import cache

import numpy as np
import pytest

from ismpc_gen import bounds as bounds_mod
from ismpc_gen import certify, design, model, spec, synthesis
from ismpc_gen.errors import InfeasibleError, InputError

CHUA = spec.example_path("chua").read_text(encoding="utf-8")


def _chua_text(slabs: int, eps: tuple[float, float, float] | None, extra: str = "") -> str:
    text = CHUA.replace("slabs = 13", f"slabs = {slabs}")
    if eps is not None:
        text = text.replace('bounds = "certified"',
                            f"bounds = {{ eps_f0 = {eps[0]}, eps_f = {eps[1]}, "
                            f"eps_g = {eps[2]} }}")
    return text + extra


@cache
def _bounds(slabs: int, eps, extra: str = ""):
    s = spec.parse_spec(_chua_text(slabs, eps, extra), origin="test")
    return bounds_mod.compute_bounds(model.build_palm(s))


@cache
def _syn(slabs: int = 5, eps=(0.01, 0.01, 0.01), extra: str = ""):
    return synthesis.synthesize(_bounds(slabs, eps, extra))


def test_origin_slab_nominal_loop_is_hurwitz():
    syn = _syn()
    palm = syn.bounds.palm
    s = palm.slabs[palm.origin_slab]
    Acl = np.vstack([s.Abar, syn.K[s.index]])
    assert np.max(np.linalg.eigvals(Acl).real) < 0
    assert np.all(syn.D[s.index] == 0)


def test_every_stored_check_passes_and_is_recomputed_from_the_record():
    syn = _syn()
    checks = syn.lemma1.checks + syn.theorem2.checks + syn.invariant_set.checks
    assert checks and all(c.ok for c in checks)
    labels = {c.label for c in checks}
    assert {"lemma1.origin", "lemma1.slab", "theorem2.origin", "theorem2.slab",
            "invariant.box"} <= labels
    tree = design.from_synthesis(syn).data
    again = certify.check_tree(tree)
    assert all(c.ok for c in again), [c for c in again if not c.ok]
    strict = [c for c in again if c.label in ("lemma1.origin", "lemma1.slab",
                                              "theorem2.origin", "theorem2.slab")]
    assert all(c.max_eig <= -syn.margin for c in strict)


def test_gains_map_back_to_physical_coordinates():
    """K_i = H_i W^-1 in physical units; the physical Lemma 1 LMIs hold without any scaling."""
    syn = _syn()
    palm = syn.bounds.palm
    h = syn.scaling
    W = syn.lemma1.W
    n = palm.n
    for s in palm.slabs:
        K = syn.K[s.index]
        np.testing.assert_allclose(K @ W, syn.lemma1.H[s.index], rtol=1e-9, atol=1e-9)
        Kz = K / h[n:, None] * h[None, :]
        # scaled closed loop is the similarity transform of the physical one
        Acl = np.vstack([s.Abar, K])
        Aclz = np.diag(1 / h) @ Acl @ np.diag(h)
        np.testing.assert_allclose(Aclz[n:, :], Kz, rtol=1e-12)
        np.testing.assert_allclose(np.sort_complex(np.linalg.eigvals(Aclz)),
                                   np.sort_complex(np.linalg.eigvals(Acl)), rtol=1e-7)
    # physical coordinates (scaling = ones): same LMIs, still negative definite
    slabs = [{"A": s.A, "B": s.B, "C": s.C, "D": syn.D[s.index], "Q": s.Q, "f": s.f,
              "contains_origin": s.contains_origin, "K": syn.K[s.index]} for s in palm.slabs]
    phys = certify.lemma1_blocks(np.ones(palm.N), n, slabs, W, syn.lemma1.H, syn.lemma1.lam)
    assert all(certify.max_eig(b.matrix) < 0 for b in phys
               if b.label in ("lemma1.origin", "lemma1.slab"))
    t2 = syn.theorem2
    phys2 = certify.theorem2_blocks(np.ones(palm.N), n, slabs, t2.P, syn.S, t2.eta0, t2.eta,
                                    t2.eps)
    assert all(certify.max_eig(b.matrix) < 0 for b in phys2
               if b.label in ("theorem2.origin", "theorem2.slab"))


def test_surface_and_switching_terms_follow_theorem_1():
    syn = _syn()
    palm = syn.bounds.palm
    n = palm.n
    np.testing.assert_allclose(syn.S, syn.theorem2.P[n:, :], rtol=1e-12)   # S = R2^T P
    nS = np.linalg.norm(syn.S[:, :n], 2)
    b = syn.bounds
    for s in palm.slabs:
        if s.contains_origin:
            assert syn.alpha[s.index] == 0.0
            assert syn.upsilon_coeff[s.index] == pytest.approx(b.eps_f0.value * nS)
        else:
            assert syn.alpha[s.index] == pytest.approx(b.eps_g.value * nS)
            assert syn.upsilon_coeff[s.index] == pytest.approx(b.eps_f.value * nS)


def test_nominal_lyapunov_function_decreases_on_sampled_points():
    """V = xbar^T W^-1 xbar decreases along the nominal PWA loop (eq. nomi) in every slab."""
    syn = _syn()
    palm = syn.bounds.palm
    Winv = np.linalg.inv(syn.lemma1.W)
    rng = np.random.default_rng(0)
    for s in palm.slabs:
        lo, hi = palm.lower.copy(), palm.upper.copy()
        lo[0], hi[0] = s.lower, s.upper
        X = rng.uniform(lo, hi, size=(400, palm.N))
        Acl = np.vstack([s.Abar, syn.K[s.index]])
        c = np.concatenate([s.C, syn.D[s.index]])
        vdot = 2 * np.einsum("ki,ij,kj->k", X, Winv, X @ Acl.T + c)
        assert np.all(vdot < 0)


def test_invariant_set_lies_inside_the_box():
    syn = _syn()
    inv = syn.invariant_set
    palm = syn.bounds.palm
    P, level = inv.P, inv.level
    # the extreme point of the ellipsoid along each axis: sqrt(level * (P^-1)_kk)
    ext = np.sqrt(level * np.diag(np.linalg.inv(P)))
    assert np.all(ext <= np.minimum(-palm.lower, palm.upper) * (1 + 1e-9))
    for k, r in enumerate(inv.max_abs):
        e = np.zeros(palm.N)
        e[k] = r
        assert e @ P @ e == pytest.approx(level, rel=1e-9)
    assert inv.max_abs[0] > 0.1                      # a useful set of initial angles


def test_two_runs_give_identical_design_json():
    b = _bounds(5, (0.01, 0.01, 0.01))
    one = design.dumps(design.from_synthesis(synthesis.synthesize(b)).data)
    two = design.dumps(design.from_synthesis(synthesis.synthesize(b)).data)
    assert one == two


def test_infeasible_theorem2_raises_with_a_table():
    b = _bounds(3, (5.0, 5.0, 50.0))
    with pytest.raises(InfeasibleError, match=r"Theorem 2 \(eq. lmi2") as info:
        synthesis.synthesize(b, refine=0)
    err = info.value
    assert err.table and all(len(r) == 3 for r in err.table)
    assert {r[0] for r in err.table} <= {"theorem2.origin", "theorem2.slab"}
    assert max(r[2] for r in err.table) > 0
    assert "Consider smaller explicit eps" in str(err)  # explicit eps: refining cannot help
    assert err.attempts and "infeasible" in err.attempts[-1]


def test_fixed_offsets_skip_the_search_and_are_used_verbatim():
    syn = _syn(5, (0.01, 0.01, 0.01), "offsets = [-1, -0.5, 0, 0.5, 1]\n")
    assert [float(d[0]) for d in syn.D] == [-1.0, -0.5, 0.0, 0.5, 1.0]
    assert syn.sdp_count == 2                        # one Lemma 1, one Theorem 2
    assert all(c.ok for c in certify.check_tree(design.from_synthesis(syn).data))


def test_unknown_sliding_form_is_an_input_error():
    b = _bounds(5, (0.01, 0.01, 0.01))
    object.__setattr__(b.palm.spec.design, "sliding_form", "magic")
    try:
        with pytest.raises(InputError, match="unknown sliding_form 'magic'"):
            synthesis.synthesize(b)
    finally:
        object.__delattr__(b.palm.spec.design, "sliding_form")


def test_refined_partition_splits_failing_slabs_and_keeps_the_origin():
    palm = _bounds(5, (0.01, 0.01, 0.01)).palm
    table = [("theorem2.slab", 1, 0.3), ("theorem2.origin", 2, -0.1)]
    bps, ops = synthesis._refined_partition(palm, table)
    assert len(ops) == len(bps) - 1 == 7            # slab 1 and its mirror 3 split in two
    assert np.all(np.diff(bps) > 0)
    np.testing.assert_allclose(bps, -np.asarray(bps)[::-1], atol=1e-12)
    centres = [op[0] for op in ops]
    assert sum(1 for a, b in zip(bps, bps[1:]) if a <= 0 <= b) == 1
    assert 0.0 in centres
    all_split = synthesis._refined_partition(palm, [("theorem2.origin", 2, 0.5)])
    assert len(all_split[1]) == 7                   # the origin slab becomes three


def test_euler_step_bound_matches_the_eigenvalues():
    syn = _syn()
    fastest, dt = synthesis.euler_dt(syn.K, syn.bounds.palm)
    assert fastest == pytest.approx(syn.max_speed)
    for s in syn.bounds.palm.slabs:
        ev = np.linalg.eigvals(np.vstack([s.Abar, syn.K[s.index]]))
        assert np.all(np.abs(1 + 0.999 * dt * ev) < 1)
    assert 0 < dt < 2 / fastest * 1.0000001


def _with(b, **extra):
    """A copy of the bounds whose spec carries extra design options (not yet in DesignOptions)."""
    from dataclasses import replace

    d = replace(b.palm.spec.design)
    for k, v in extra.items():
        object.__setattr__(d, k, v)
    return replace(b, palm=replace(b.palm, spec=replace(b.palm.spec, design=d)))


def test_structured_uncertainty_exact_form_extension():
    b = _with(_bounds(5, (0.01, 0.01, 0.01)), sliding_form="exact", uncertain_rows="auto")
    syn = synthesis.synthesize(b)
    assert syn.theorem2.rows == (0,)               # x2dot and x3dot are linear in Chua
    assert syn.theorem2.form == "exact"
    np.testing.assert_array_equal(syn.S, [[0.0, 0.0, 0.0, 1.0]])
    assert syn.alpha == (0.0,) * 5 and syn.upsilon_coeff == (0.0,) * 5   # S_x = 0
    assert all(c.ok for c in syn.theorem2.checks)
    tree = design.from_synthesis(syn).data
    t2 = tree["certificate"]["theorem2"]
    assert t2["form"] == "exact" and t2["rows"] == [0]     # design.json stores both
    assert all(c.ok for c in certify.check_tree(tree))
    # the same certificate read as the paper's form (S = R2^T P) must not pass
    t2["form"] = "paper"
    assert not all(c.ok for c in certify.check_tree(tree))


def test_per_slab_eps_uses_each_slabs_own_pair():
    b = _bounds(13, None, "per_slab_eps = true\n")   # the shipped Chua partition, certified
    syn = synthesis.synthesize(b)
    for sb, e in zip(b.slabs, syn.theorem2.eps):
        assert e == (sb.eps_f, 0.0 if sb.index == b.palm.origin_slab else sb.eps_g)
    nS = np.linalg.norm(syn.S[:, :3], 2)
    assert syn.upsilon_coeff[0] == pytest.approx(b.slabs[0].eps_f * nS)
    # design.json records no per-slab certified upper bound: the re-check passes, says so
    checks = certify.check_tree(design.from_synthesis(syn).data)
    assert all(c.ok for c in checks), [c for c in checks if not c.ok]
    eps_rows = [c for c in checks if c.label == "theorem2.eps"]
    assert len(eps_rows) == 13
    assert all((c.warning is None) == (c.slab == b.palm.origin_slab) for c in eps_rows)


def test_shipped_chua_designs_in_certified_mode_through_the_coupling():
    """13 uniform slabs, certified eps: the first Lemma 1 gains fail Theorem 2; the explicit
    coupling (a speed limit on the nominal loop) makes it design, and says so."""
    b = _bounds(13, None)
    assert b.mode == "certified"
    syn = _syn(13, None)
    assert len(syn.attempts) == 2
    assert "Theorem 2 infeasible" in syn.attempts[0]
    assert "speed_limit" in syn.attempts[1] and syn.attempts[1].endswith("designed")
    assert all(c.ok for c in certify.check_tree(design.from_synthesis(syn).data))
    limit = float(syn.attempts[1].split("speed_limit ")[1].split(":")[0])
    assert syn.max_speed <= limit * (1 + 1e-6)     # every eigenvalue in the disc
    x0 = np.array([4.0, 0.0, 1.0, 0.0])              # the paper's initial state
    assert x0 @ syn.invariant_set.P @ x0 <= syn.invariant_set.level
    with pytest.raises(InfeasibleError, match="Theorem 2"):
        synthesis.synthesize(_with(b, coupling="none"))
