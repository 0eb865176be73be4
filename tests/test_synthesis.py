"""Synthesis stage: Lemma 1, Theorem 2, Theorem 1, invariant set, Algorithm 2's loop.

Small Chua partitions with explicit eps keep this file fast; every property is re-derived here
from the model (eigenvalues, physical-coordinate LMIs, sampled Lyapunov derivatives).
"""

from __future__ import annotations

from functools import cache

import numpy as np
import pytest

from ismpc_gen import assemble, certify, design, errors, model, pipeline, spec, synthesis
from ismpc_gen import bounds as bounds_mod
from ismpc_gen.errors import InfeasibleError, InputError
from ismpc_gen.progress import SILENT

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
    return pipeline.synthesize(_bounds(slabs, eps, extra))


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
    tree = assemble.from_synthesis(syn).data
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
                                    t2.eps, form=t2.form, rows=t2.rows)
    assert all(certify.max_eig(b.matrix) < 0 for b in phys2
               if b.label in ("theorem2.origin", "theorem2.slab"))


def test_surface_and_switching_terms_follow_theorem_1():
    syn = _syn()
    palm = syn.bounds.palm
    n = palm.n
    np.testing.assert_allclose(syn.S, syn.theorem2.P[n:, :], rtol=1e-12)   # S = R2^T P
    rows = list(syn.theorem2.rows) if syn.theorem2.rows is not None else list(range(n))
    nS = np.linalg.norm(syn.S[:, :n][:, rows], 2)       # ||S_x E||, E the uncertain rows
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
    # the design record's view: max_abs are the axis intercepts, extent the true bound
    rec = assemble.from_synthesis(syn).invariant_set
    np.testing.assert_allclose(rec.axis_intercepts, inv.max_abs, rtol=1e-12)
    np.testing.assert_allclose(rec.extent, ext, rtol=1e-12)


@pytest.mark.slow
def test_two_runs_give_identical_design_json():
    b = _bounds(5, (0.01, 0.01, 0.01))
    one = design.dumps(assemble.from_synthesis(pipeline.synthesize(b)).data)
    two = design.dumps(assemble.from_synthesis(pipeline.synthesize(b)).data)
    assert one == two


@pytest.mark.slow
def test_infeasible_theorem2_raises_with_a_table():
    b = _bounds(3, (5.0, 5.0, 50.0))
    with pytest.raises(InfeasibleError, match=r"Theorem 2 \(eq. lmi2") as info:
        pipeline.synthesize(b, refine=0)
    err = info.value
    assert err.table and all(len(r) == 3 for r in err.table)
    assert {r[0] for r in err.table} <= {"theorem2.origin", "theorem2.slab"}
    assert max(r[2] for r in err.table) > 0
    assert "Consider smaller explicit eps" in str(err)  # explicit eps: refining cannot help
    assert err.attempts and "infeasible" in err.attempts[-1]


@pytest.mark.slow
def test_fixed_offsets_skip_the_search_and_are_used_verbatim():
    syn = _syn(5, (0.01, 0.01, 0.01), "offsets = [-1, -0.5, 0, 0.5, 1]\n")
    assert [float(d[0]) for d in syn.D] == [-1.0, -0.5, 0.0, 0.5, 1.0]
    assert all(c.ok for c in certify.check_tree(assemble.from_synthesis(syn).data))
    legacy = _syn(5, (0.01, 0.01, 0.01), "offsets = [-1, -0.5, 0, 0.5, 1]\nsearch = false\n")
    assert [float(d[0]) for d in legacy.D] == [-1.0, -0.5, 0.0, 0.5, 1.0]
    assert legacy.sdp_count == 2                     # no search: one Lemma 1, one Theorem 2


def test_unknown_sliding_form_is_an_input_error():
    b = _bounds(5, (0.01, 0.01, 0.01))
    object.__setattr__(b.palm.spec.design, "sliding_form", "magic")
    try:
        with pytest.raises(InputError, match="unknown sliding_form 'magic'"):
            pipeline.synthesize(b)
    finally:
        object.__delattr__(b.palm.spec.design, "sliding_form")


def test_refined_partition_splits_failing_slabs_and_keeps_the_origin():
    palm = _bounds(5, (0.01, 0.01, 0.01)).palm
    table = [("theorem2.slab", 1, 0.3), ("theorem2.origin", 2, -0.1)]
    bps, ops = synthesis.search.refined_partition(palm, table)
    assert len(ops) == len(bps) - 1 == 7            # slab 1 and its mirror 3 split in two
    assert np.all(np.diff(bps) > 0)
    np.testing.assert_allclose(bps, -np.asarray(bps)[::-1], atol=1e-12)
    centres = [op[0] for op in ops]
    assert sum(1 for a, b in zip(bps, bps[1:]) if a <= 0 <= b) == 1
    assert 0.0 in centres
    all_split = synthesis.search.refined_partition(palm, [("theorem2.origin", 2, 0.5)])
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


@pytest.mark.slow
def test_structured_uncertainty_exact_form_extension():
    b = _with(_bounds(5, (0.01, 0.01, 0.01)), sliding_form="exact", uncertain_rows="auto")
    syn = pipeline.synthesize(b)
    assert syn.theorem2.rows == (0,)               # x2dot and x3dot are linear in Chua
    assert syn.theorem2.form == "exact"
    np.testing.assert_array_equal(syn.S, [[0.0, 0.0, 0.0, 1.0]])
    assert syn.alpha == (0.0,) * 5 and syn.upsilon_coeff == (0.0,) * 5   # S_x = 0
    assert all(c.ok for c in syn.theorem2.checks)
    tree = assemble.from_synthesis(syn).data
    t2 = tree["certificate"]["theorem2"]
    assert t2["form"] == "exact" and t2["rows"] == [0]     # design.json stores both
    assert all(c.ok for c in certify.check_tree(tree))
    # the same certificate read as the paper's form (S = R2^T P) must not pass
    t2["form"] = "paper"
    assert not all(c.ok for c in certify.check_tree(tree))


@pytest.mark.slow
def test_per_slab_eps_are_certified_pairs_the_proof_re_derives():
    """Default search: slab j's pair is either on its certified line (t R_j, (1 - t) A_j), R_j
    and A_j its certified sups, so ||e_j|| <= min(R_j ||xbar||, A_j) <= eps_f ||xbar|| + eps_g,
    or the bounds stage's per-slab cutting-plane pair; either way certify proves it again from
    the dynamics, and a halved pair is refuted on exactly that slab."""
    b = _bounds(13, None)   # the shipped Chua partition, certified
    syn = pipeline.synthesize(b)
    kinds = set()
    for sb, (a, g) in zip(b.slabs, syn.theorem2.eps):
        if sb.index == b.palm.origin_slab:
            assert (a, g) == (sb.error_ratio.upper, 0.0)
            continue
        R, A = sb.error_ratio.upper, sb.error_abs.upper
        if (a, g) == (sb.eps_f, sb.eps_g):
            kinds.add("cutting-plane")
        else:
            assert a / R + g / A == pytest.approx(1.0, rel=1e-12)
            kinds.add(round(a / R, 12))
    assert len(kinds) == 1
    assert syn.eps_label.startswith(("t = ", "cutting-plane"))
    tree = assemble.from_synthesis(syn).data
    checks = certify.check_tree(tree)
    assert all(c.ok for c in checks), [c for c in checks if not c.ok]
    proof = certify.prove(tree)
    eps_rows = [c for c in proof if c.label == "proof.eps"]
    assert len(eps_rows) == 13 and all(c.ok for c in eps_rows)
    j = (b.palm.origin_slab + 1) % 13
    tree["certificate"]["theorem2"]["eps"][j] = [0.5 * v for v in
                                                 tree["certificate"]["theorem2"]["eps"][j]]
    bad = [c.slab for c in certify.prove(tree) if c.label == "proof.eps" and not c.ok]
    assert bad == [j]


@pytest.mark.slow
def test_shipped_chua_designs_in_certified_mode_through_the_search():
    """13 uniform slabs, certified eps, default options: the search designs it in the paper's
    form, with a speed limit on the nominal loop (every eigenvalue in that disc), the paper's
    initial state inside the certified set, and every attempt recorded."""
    b = _bounds(13, None)
    assert b.mode == "certified"
    syn = _syn(13, None)
    assert syn.theorem2.form == "paper" and syn.attempt_rows
    assert syn.attempt_rows[-1].result == "designed"
    assert [a.line() for a in syn.attempt_rows] == list(syn.attempts)
    assert all(c.ok for c in certify.check_tree(assemble.from_synthesis(syn).data))
    assert "speed <=" in syn.lemma1_label
    limit = float(syn.lemma1_label.split("speed <= ")[1].split(",")[0])
    assert syn.max_speed <= limit * (1 + 1e-6)     # every eigenvalue in the disc
    x0 = np.array([4.0, 0.0, 1.0, 0.0])              # the paper's initial state
    assert x0 @ syn.invariant_set.P @ x0 <= syn.invariant_set.level
    assert syn.eps_scale is not None and syn.eps_scale >= 1.0
    # the margin figure is real: Theorem 2 still holds at k times the eps, re-solved here
    ctx = synthesis.scaling.context(b.palm, "auto")
    h = ctx.h
    Kz = [h[None, :] * np.asarray(k) / h[ctx.n:, None] for k in syn.K]
    Dz = [np.asarray(d) / h[ctx.n:] for d in syn.D]
    o = synthesis.records.read_options(b.palm.spec.design)
    k = syn.eps_scale
    scaled = tuple((k * a, k * g) for a, g in syn.theorem2.eps)
    t, _ = synthesis.theorem2.phase1(ctx, b.palm, Kz, Dz, scaled, o, synthesis.sdp.Solver())
    assert t < 0
    # the first release's defaults (no search, global eps, every row uncertain, no coupling)
    # still fail: the search and the sound defaults are what design it
    first = _bounds(13, None, 'per_slab_eps = false\nuncertain_rows = "all"\n'
                              'eps_split = "tradeoff"\nrefine_limit = 0\n')
    with pytest.raises(InfeasibleError, match="Theorem 2"):
        pipeline.synthesize(_with(first, coupling="none", search=False))

# ----------------------------------------------------------------------------- design search

VDP = """
name = "vdp"
states = ["x1", "x2"]
inputs = ["u"]
[dynamics]
x1 = "x2"
x2 = "(1 - x1**2)*x2 - x1 + u"
[region]
x1 = [-2, 2]
x2 = [-3, 3]
u = [-10, 10]
[partition]
theta = { x1 = 1 }
slabs = 5
"""

#: f is nonlinear in x2 (the x2**2 term), but theta only splits x1: refinement cannot help.
OFF_THETA = """
name = "offtheta"
states = ["x1", "x2"]
inputs = ["u"]
[dynamics]
x1 = "x2"
x2 = "x1 + 2*x2**2*cos(x1) + u"
[region]
x1 = [-1, 1]
x2 = [-3, 3]
u = [-5, 5]
[partition]
theta = { x1 = 1 }
slabs = 3
[design]
refine_limit = 0
"""


@cache
def _spec_bounds(text: str):
    return bounds_mod.compute_bounds(model.build_palm(spec.parse_spec(text, origin="test")),
                                     workers=1)


@pytest.mark.slow
def test_search_designs_a_fresh_plant_with_defaults_and_repeats_exactly():
    b = _spec_bounds(VDP)
    assert b.mode == "certified"
    one = pipeline.synthesize(b)
    assert one.theorem2.form == "paper" and one.attempt_rows[-1].result == "designed"
    # every row says what was tried; phase-1 eigenvalues agree in sign with the result
    for a in one.attempt_rows:
        assert a.slabs == 5 and a.lemma1 and a.result
        if a.result == "Theorem 2 feasible":
            assert a.max_eig < 0
        if a.result == "Theorem 2 infeasible":
            assert a.max_eig >= 0
    tree = assemble.from_synthesis(one).data
    assert all(c.ok for c in certify.check_tree(tree))
    assert tree["provenance"]["attempts"] == [a.record() for a in one.attempt_rows]
    assert tree["provenance"]["search"]["eps_scale"] == one.eps_scale
    two = pipeline.synthesize(b)
    assert design.dumps(tree) == design.dumps(assemble.from_synthesis(two).data)


@pytest.mark.slow
def test_search_respects_options_the_spec_sets():
    o = synthesis.records.read_options(spec.parse_spec(VDP + "[design]\ndecay_rate = 0.25\n",
                                                       origin="test").design)
    variants = synthesis.lemma1.variants(o)
    assert variants and all(v.decay_rate == 0.25 for v in variants)
    assert all(v.form == "paper" for v in variants)          # never the exact form
    o = synthesis.records.read_options(spec.parse_spec(VDP + '[design]\neps_split = "paper"\n',
                                                       origin="test").design)
    b = _spec_bounds(VDP)
    cands = synthesis.search.eps_candidates(b, o)
    assert [c[0] for c in cands] == ["t = 0.5 (paper split)"]
    room = 1.0 + synthesis.search.EPS_ROOM        # above the line, so certify can re-prove it
    for s, (ef, eg) in zip(b.palm.slabs, cands[0][1]):
        if not s.contains_origin:
            sb = b.slabs[s.index]
            assert ef == 0.5 * sb.error_ratio.upper * room
            assert eg == 0.5 * sb.error_abs.upper * room


def test_a_slow_plant_is_also_tried_with_decays_in_its_own_time():
    """The Lemma 1 variants' decay rates are per time unit; a plant whose rate omega (the
    box-scaled origin linearisation's norm) is below SLOW_RATE also gets them in units of
    omega, after the fixed ones; a faster plant, or a decay the spec sets, does not."""
    from pathlib import Path

    from ismpc_gen.synthesis.scaling import context

    o = synthesis.records.read_options(spec.parse_spec(VDP, origin="test").design)
    fixed = synthesis.lemma1.variants(o)
    ship = spec.load_spec(str(Path(__file__).parent / "specs" / "ship_norrbin.toml"))
    w = synthesis.lemma1.plant_rate(context(model.build_palm(ship), o.rows_mode))
    assert 0.05 < w < synthesis.lemma1.SLOW_RATE             # T = 40 s: omega ~ 0.08 per s
    slow = synthesis.lemma1.variants(o, w)
    assert slow[:len(fixed)] == fixed                        # the fixed ones first, unchanged
    extra = [v.decay_rate for v in slow[len(fixed):]]
    assert extra == [float(f"{d * w:.2g}") for _, d in synthesis.lemma1.LEMMA1_VARIANTS if d > 0]
    assert synthesis.lemma1.variants(o, synthesis.lemma1.SLOW_RATE) == fixed
    vdp = synthesis.lemma1.plant_rate(context(model.build_palm(spec.parse_spec(
        VDP, origin="test")), o.rows_mode))
    assert synthesis.lemma1.variants(o, vdp) == fixed        # Van der Pol: omega ~ 3.6
    given = synthesis.records.read_options(spec.parse_spec(
        VDP + "[design]\ndecay_rate = 0.25\n", origin="test").design)
    assert all(v.decay_rate == 0.25 for v in synthesis.lemma1.variants(given, w))


@pytest.mark.slow
def test_infeasible_search_ranks_next_steps_from_what_it_measured():
    b = _spec_bounds(OFF_THETA)
    with pytest.raises(InfeasibleError, match="no certified ISMPC") as info:
        pipeline.synthesize(b)
    err = info.value
    assert "tolerates" in err.message and "% of its eps" in err.message
    assert 0.0 <= err.eps_margin < 1.0
    assert err.eps_margin_hi is not None and err.eps_margin < err.eps_margin_hi <= 1.0
    # the message states what the bisection measured: the feasible fraction and the one
    # found infeasible, or that the margin is below the search's resolution
    words = errors.tolerated(err.eps_margin, err.eps_margin_hi)
    assert words in err.message
    if err.eps_margin == 0.0:
        assert "below the search's resolution" in words
    else:
        assert f"infeasible at {100 * err.eps_margin_hi:.3g}%" in words
    assert err.hint.index("a smaller region along x2") < err.hint.index("sliding_form")
    assert "not ISMPC" in err.hint                            # exact form is labelled
    assert len(err.attempts) >= len(synthesis.LEMMA1_VARIANTS)


@pytest.mark.slow
def test_refinement_splits_where_theorem2_binds_and_the_error_is_largest():
    b = _spec_bounds(VDP)
    o = synthesis.records.read_options(b.palm.spec.design)
    eps = synthesis.search.eps_candidates(b, o)[0][1]
    best = synthesis.records.ClosestMiss(table=[("theorem2.slab", i, 0.1) for i in range(5)],
                                         eps=eps)
    new = synthesis.search.refine(b, best, SILENT, pipeline.repartition)
    L = len(new.palm.slabs)
    assert 5 < L < 5 * 2 + 1                 # not every slab: the largest errors only
    assert new.palm.breakpoints[0] == b.palm.breakpoints[0]
    assert np.allclose(new.palm.breakpoints, -np.asarray(new.palm.breakpoints)[::-1])


@pytest.mark.slow
def test_escalated_refinement_splits_every_slab():
    """When a targeted split did not raise the eps margin, the search splits every slab once
    (the origin slab into three, keeping one slab on the origin) before it gives up."""
    b = _spec_bounds(VDP)
    best = synthesis.records.ClosestMiss(table=[("theorem2.slab", 0, 0.1)], eps=None)
    new = synthesis.search.refine(b, best, SILENT, pipeline.repartition, split_all=True)
    assert len(new.palm.slabs) == 2 * (len(b.palm.slabs) - 1) + 3
    assert sum(s.contains_origin for s in new.palm.slabs) == 1
    old_bps = set(np.round(b.palm.breakpoints, 12))
    assert old_bps <= set(np.round(new.palm.breakpoints, 12))   # a refinement, not a new grid


def test_escalation_only_when_theta_splits_every_nonlinearity():
    why = "the last refinement did not raise the eps margin (0.344 -> 0.32)"
    assert synthesis.diagnostics.escalation(why, [], False) == (True, why)
    assert synthesis.diagnostics.escalation(why, [], True) == (False, why)      # once only
    esc, text = synthesis.diagnostics.escalation(why, ["x1", "x4"], False)
    assert not esc and text.startswith(why) and "nonlinear in x1, x4" in text
    assert synthesis.diagnostics.escalation("the eps are explicit", [], False) == \
        (False, "the eps are explicit")
    # the corpus plant it was measured on: quadtank's square roots in x1, x2, x4 are off theta
    from ismpc_gen.model import build_palm
    from ismpc_gen.spec import load_spec

    assert synthesis.diagnostics.off_theta(build_palm(load_spec("quadtank"))) == ["x1", "x2", "x4"]


def test_block_matrices_are_assembled_like_numpy_block():
    rng = np.random.default_rng(3)
    rows = [[rng.random((2, 3)), rng.random((2, 1))], [rng.random((4, 3)), rng.random((4, 1))]]
    assert np.array_equal(synthesis.sdp.bmat(rows), np.block(rows))
    with pytest.raises(ValueError, match=r"block of shape \(3, 1\) where \(4, 1\)"):
        synthesis.sdp.bmat([rows[0], [rows[1][0], rng.random((3, 1))]])


def test_phase1_program_is_compiled_once_and_solves_like_a_fresh_problem():
    """The design search scores Theorem 2's phase 1 with one parametrised problem per shape:
    its optimum equals that of the problem built afresh, and does not depend on what it
    solved before (the search must repeat exactly)."""
    import cvxpy as cp

    b = _spec_bounds(VDP)
    o = synthesis.records.read_options(b.palm.spec.design)
    v = synthesis.lemma1.variants(o)[0]
    ctx = synthesis.scaling.context(b.palm, v.rows_mode)
    solver = synthesis.sdp.Solver()
    ok, _, _, Hz, _, Dz = synthesis.lemma1.stage(ctx, b.palm, v, solver)
    assert ok
    Wz = synthesis.lemma1.solve(ctx, Dz, v, solver)[1]
    Kz = [H @ np.linalg.inv(Wz) for H in Hz]
    cz = [np.concatenate([ctx.Cz[i], Dz[i]]) for i in range(len(Kz))]
    eps = synthesis.search.eps_candidates(b, v)[0][1]
    half = tuple((0.5 * a, 0.5 * g) for a, g in eps)

    progs = synthesis.theorem2.phase1_programs()
    progs.clear()
    t1 = synthesis.theorem2.solve(ctx, Kz, cz, eps, v, solver, mode="phase1")[4]
    (prog,) = progs.values()
    t2 = synthesis.theorem2.solve(ctx, Kz, cz, half, v, solver, mode="phase1")[4]
    t3 = synthesis.theorem2.solve(ctx, Kz, cz, eps, v, solver, mode="phase1")[4]
    assert list(progs.values()) == [prog] and t3 == t1 and t2 < t1

    # the same problem without parameters
    N = ctx.N
    p, P, _ = synthesis.sdp.sym_var(N)
    t = cp.Variable()
    cons = [P >> 0, cp.trace(P) == N]
    maps = synthesis.theorem2.affine_blocks(ctx, Kz, cz, eps, v.form, 0.0,
                                            synthesis.theorem2.young_weight(v))
    for i, (F0, F) in enumerate(maps):
        e = cp.Variable(1 if i == ctx.origin else 3, nonneg=True)
        blk = synthesis.sdp.affine_block(F0, F, cp.hstack([p, e]))
        cons.append(synthesis.sdp.sym(blk) << t * np.eye(blk.shape[0]))
    cp.Problem(cp.Minimize(t), cons).solve(solver="CLARABEL")
    assert abs(float(t.value) - t1) <= 1e-6 * max(1.0, abs(t1))


def test_tolerated_words_what_the_bisection_measured():
    """The closest miss's words follow the bracket: a feasible fraction and where it failed,
    a margin below the bisection's resolution, or the full eps (no bracket)."""
    assert errors.tolerated(0.0977e-2, 0.39e-2) == \
        "tolerates 0.0977% of its eps (infeasible at 0.39%)"
    assert errors.tolerated(0.0, 0.000244) == \
        "tolerates less than 0.0244% of its eps (below the search's resolution)"
    assert errors.tolerated(1.0, 1.0) == "tolerates 100% of its eps"
    assert errors.tolerated(0.5, None) == "tolerates 50% of its eps"


def test_infeasible_names_rechecks_and_never_suggests_a_declined_refinement():
    """Rows that ended in the final solve's re-check are counted in the verdict (the eps did
    not end them), and a refinement the search declined is not suggested again."""
    from ismpc_gen.synthesis import diagnostics
    from ismpc_gen.synthesis.records import Attempt, ClosestMiss, read_options

    b = _spec_bounds(OFF_THETA)
    o = read_options(b.palm.spec.design)
    rows = [Attempt(7, "W_z >= I, decay 0", "t = 0.5", f"{diagnostics.RECHECK_FAILED} (x)"),
            Attempt(7, "-", "-", "refinement stopped: the last refinement did not raise it")]
    miss = ClosestMiss(max_eig=-1e-9, table=[("theorem2.slab", 1, -1e-9)], o=o,
                       eps=tuple((0.1, 0.1) for _ in b.palm.slabs), Kz=[0], Dz=[0],
                       lemma1_failed=False, k=1.0, k_hi=1.0)
    err = diagnostics.infeasible(b, o, miss, rows, None, 3)
    assert "1 of the 2 rows ended in the final solve's numerical re-check" in err.message
    assert "tolerates 100% of its eps" in err.message
    assert "the eps are not what stops it: 1 row found Theorem 2 feasible" in err.hint
    assert "--refine" not in err.hint and "a smaller region" not in err.hint   # k = 1


@pytest.mark.slow
def test_refinement_trial_reproduces_the_search_and_predicts_a_futile_split():
    """The trial of a refinement (one Lemma 1 variant, its best eps point, the margin's
    bisection) measures on the searched partition exactly the eps margin the full search's
    closest miss has; on the refined partition of a plant whose error comes from x2, which
    theta = x1 does not split, that margin does not rise, and the refinement is reported
    futile before its full search."""
    from ismpc_gen.synthesis import search as srch
    from ismpc_gen.synthesis.records import ClosestMiss, read_options
    from ismpc_gen.synthesis.sdp import Solver

    b = _spec_bounds(OFF_THETA)
    o = read_options(b.palm.spec.design)
    solver, best = Solver(), ClosestMiss()
    assert not srch.search_partition(b, o, solver, SILENT, [], best, None)
    miss = synthesis.diagnostics.closest(b, best, solver)
    assert 0.0 < miss.k < 1.0
    assert srch.trial_margin(b, miss.o, solver) == miss.k       # the same solves, the same k
    refined = srch.refine(b, miss, SILENT, pipeline.repartition)
    k_refined = srch.trial_margin(refined, miss.o, solver)
    why = srch._refinement_predicted_futile(b, refined, miss, solver, SILENT)
    assert k_refined is None or k_refined <= miss.k
    assert why.startswith(f"on {len(refined.palm.slabs)} slabs the closest miss's Lemma 1")
    assert "x2, which theta does not split" in why
    # a partition whose direction splits every nonlinear variable is never judged so
    split = _spec_bounds(OFF_THETA.replace("2*x2**2*cos(x1)", "2*sin(x1)"))
    assert synthesis.diagnostics.off_theta(split.palm) == []
    assert srch._refinement_predicted_futile(split, split, miss, solver, SILENT) == ""
