"""certify: the numpy-only re-check of Lemma 1, Theorem 2 and the invariant set."""

from __future__ import annotations

import copy
import json
from functools import cache

import numpy as np
import pytest

from ismpc_gen import assemble, certify, model, pipeline, spec
from ismpc_gen import bounds as bounds_mod


@cache
def _tree() -> str:
    text = spec.example_path("chua").read_text(encoding="utf-8").replace("slabs = 13",
                                                                          "slabs = 5")
    text = text.replace('bounds = "certified"',
                        "bounds = { eps_f0 = 0.01, eps_f = 0.01, eps_g = 0.01 }")
    b = bounds_mod.compute_bounds(model.build_palm(spec.parse_spec(text, origin="test")))
    return json.dumps(assemble.from_synthesis(pipeline.synthesize(b)).data)


def tree() -> dict:
    return json.loads(_tree())


def _failing(checks):
    return {(c.label, c.slab) for c in checks if not c.ok}


def test_stored_certificate_passes():
    checks = certify.check_tree(tree())
    assert checks and not _failing(checks)
    assert any(c.label == "invariant.box" for c in checks)


@pytest.mark.parametrize("path, value, expect", [
    (("lemma1", "lambda", 1), 0.0, ("lemma1.slab", 1)),
    (("theorem2", "eta", 3, 1), 0.0, ("theorem2.slab", 3)),
    (("theorem2", "eta0",), -1.0, ("theorem2.eta", 2)),
    (("lemma1", "W", 0, 0), -1.0, ("lemma1.W", None)),
])
def test_corrupting_one_number_fails_naming_the_lmi(path, value, expect):
    t = tree()
    node = t["certificate"]
    for key in path[:-1]:
        node = node[key]
    node[path[-1]] = value
    assert expect in _failing(certify.check_tree(t))


def test_corrupting_the_lyapunov_matrix_fails_theorem2_and_the_set():
    t = tree()
    t["certificate"]["theorem2"]["P"][0][0] *= -1.0
    bad = {label for label, _ in _failing(certify.check_tree(t))}
    assert "theorem2.P" in bad and "invariant.lyapunov" in bad


def test_gains_must_match_lemma1():
    t = tree()
    t["gains"]["K"][2][0][0] *= 1.5
    assert ("lemma1.gain", 2) in _failing(certify.check_tree(t))


def test_a_surface_other_than_r2t_p_fails_the_paper_form():
    t = tree()
    t["gains"]["S"][0][0] += 1.0
    assert ("theorem2.surface", None) in _failing(certify.check_tree(t))


def test_missing_key_is_reported_not_raised():
    t = tree()
    del t["certificate"]["theorem2"]
    (row,) = certify.check_tree(t)
    assert row.label == "certificate.missing:certificate.theorem2" and not row.ok


def test_check_is_invariant_under_the_choice_of_scaling():
    """Congruence: the sign of every block does not depend on the scaling (inertia)."""
    t = tree()
    n = len(t["system"]["states"])
    slabs = [dict(s, K=t["gains"]["K"][i], D=t["gains"]["D"][i])
             for i, s in enumerate(t["slabs"])]
    l1 = t["certificate"]["lemma1"]
    t2 = t["certificate"]["theorem2"]
    for h in (np.asarray(t["certificate"]["scaling"]), np.ones(n + 1), np.array([2, 3, 7, 11.])):
        blocks = certify.lemma1_blocks(h, n, slabs, l1["W"], l1["H"], l1["lambda"],
                                       l1.get("decay_rate", 0.0))
        blocks += certify.theorem2_blocks(h, n, slabs, t2["P"], t["gains"]["S"], t2["eta0"],
                                          t2["eta"], t2["eps"], rows=t2.get("rows"))
        for b in blocks:
            if b.label in ("lemma1.origin", "lemma1.slab", "theorem2.origin", "theorem2.slab"):
                assert certify.max_eig(b.matrix) < 0, (b.label, b.slab, h)


def test_lemma1_slab_block_is_the_s_procedure():
    """The dual form (multiplier lam) and the primal one (tau = 1/lam) have the same sign."""
    rng = np.random.default_rng(1)
    for _ in range(50):
        N = 3
        M = rng.normal(size=(N, N))
        Om = -(M @ M.T) - 0.1 * np.eye(N)
        c = rng.normal(size=N)
        a = rng.normal(size=N)
        f = 1.5 + rng.uniform()
        lam = rng.uniform(0.1, 3)
        dual = np.block([[Om - lam * np.outer(c, c), (a - lam * f * c)[:, None]],
                         [(a - lam * f * c)[None, :], np.array([[lam * (1 - f * f)]])]])
        tau = 1 / lam
        primal = np.block([[Om - tau * np.outer(a, a), (c - tau * f * a)[:, None]],
                           [(c - tau * f * a)[None, :], np.array([[-tau * (f * f - 1)]])]])
        assert (certify.max_eig(dual) < 0) == (certify.max_eig(primal) < 0)


def test_exact_form_accepts_what_the_paper_form_accepts():
    """With S = R2^T P the exact form drops the Young terms, so it is never more demanding."""
    t = tree()
    n = len(t["system"]["states"])
    slabs = [dict(s, K=t["gains"]["K"][i], D=t["gains"]["D"][i])
             for i, s in enumerate(t["slabs"])]
    t2 = t["certificate"]["theorem2"]
    h = np.asarray(t["certificate"]["scaling"])
    exact = certify.theorem2_blocks(h, n, slabs, t2["P"], t["gains"]["S"], t2["eta0"],
                                    t2["eta"], t2["eps"], form="exact", rows=t2.get("rows"))
    assert all(certify.max_eig(b.matrix) < 0 for b in exact
               if b.label in ("theorem2.origin", "theorem2.slab"))


def test_unknown_form_is_rejected():
    t = tree()
    t["certificate"]["theorem2"]["form"] = "wishful"
    row, *record = certify.check_tree(t)
    assert row.label == "certificate.malformed:ValueError" and not row.ok
    # the record checks that could be read still come after it (they pass here)
    assert record and all(c.ok for c in record)
    assert not {c.label for c in record} & {"lemma1.W", "lemma1.origin", "lemma1.slab",
                                            "theorem2.P", "theorem2.origin", "theorem2.slab"}


def test_certify_does_not_import_later_stages():
    import ast
    from pathlib import Path

    files = sorted(Path(certify.__file__).parent.glob("*.py"))     # the package's modules
    mods = set()
    for path in files:
        tree = ast.parse(path.read_text(encoding="utf-8"))
        mods |= {n.module for n in ast.walk(tree) if isinstance(n, ast.ImportFrom)}
        mods |= {a.name for n in ast.walk(tree) if isinstance(n, ast.Import) for a in n.names}
    assert not mods & {"cvxpy", "casadi", "synthesis", "bounds", ".synthesis", ".bounds"}
    mods -= {p.stem for p in files}                 # its own modules (relative imports)
    # prove: the independent interval prover (sympy + flint, no solver, no CasADi); design: the
    # record's tree accessor (it imports no stage at module level, tests/test_architecture.py);
    # options: the option table (modes); checks: the row type (a leaf); cells: a partition's
    # cells re-derived from the record (pure numpy, a leaf)
    assert copy.copy(mods) <= {"__future__", "collections.abc", "dataclasses", "math", "numpy",
                               "prove", "design", "options", "checks", "cells"}


# ----------------------------------------------------------------------------- record checks
# Hand edits of the committed designs that leave every LMI block intact but change what the
# certificate claims (or what the controller runs): each must fail with a row naming it.

GENERATED = __import__("pathlib").Path(__file__).parent.parent / "generated"


@cache
def _committed_text(name: str) -> str:
    return (GENERATED / name / "design.json").read_text(encoding="utf-8")


def committed(name: str) -> dict:
    return json.loads(_committed_text(name))


def _set_eps(t, i, f=None, g=None):
    """Edit slab i's eps consistently in theorem2.eps and slabs[i].eps."""
    e = t["certificate"]["theorem2"]["eps"][i]
    if f is not None:
        e[0] = t["slabs"][i]["eps"]["f"] = f
    if g is not None:
        e[1] = t["slabs"][i]["eps"]["g"] = g


def _par3(t, i, lo, hi):
    """Move slab i to [lo, hi] and give it the Q, f of eq. par3."""
    s = t["slabs"][i]
    th = np.asarray(t["partition"]["theta"], float)
    s["lower"], s["upper"] = lo, hi
    s["Q"] = [list(2.0 * th / (hi - lo))]
    s["f"] = -(hi + lo) / (hi - lo)


def _edit_margin(v):
    def fn(t):
        t["certificate"]["margin"] = v
    return fn


def _edit_decay(t):
    t["certificate"]["lemma1"]["decay_rate"] = -0.5


def _edit_eps_below_global(t):            # chua slab 0: eps_f below bounds.eps_f (both copies)
    t["provenance"]["options"]["per_slab_eps"] = False     # claim the global pair is used
    _set_eps(t, 0, f=0.5 * t["bounds"]["eps_f"]["value"])


def _edit_eps_copy_disagrees(t):          # theorem2.eps differs from slabs[3].eps
    t["certificate"]["theorem2"]["eps"][3][1] *= 1.01


def _edit_eps_f0_below_certified(t):      # chua origin: eps_f0 lowered in bounds too
    v = 0.9 * t["bounds"]["eps_f0"]["value"]
    t["bounds"]["eps_f0"]["value"] = v
    _set_eps(t, 6, f=v)


def _edit_eps_g_below_certified(t):       # chua: the pair lowered in bounds.*.value as well
    t["provenance"]["options"]["per_slab_eps"] = False     # claim the global pair is used
    v = 0.5 * t["bounds"]["eps_g"]["value"]
    t["bounds"]["eps_g"]["value"] = v
    for i, s in enumerate(t["slabs"]):
        if not s["contains_origin"]:
            _set_eps(t, i, g=v)


def _edit_per_slab_below_attained(t):     # claim per_slab_eps, then shrink slab 0's pair
    t["provenance"]["options"]["per_slab_eps"] = True
    _set_eps(t, 0, f=0.1, g=0.0)


def _edit_attained_above(t):              # chua: a larger attained sup than the eps cover
    t["slabs"][0]["error_abs"]["lower"] = 1e3


def _edit_mode(t):
    t["bounds"]["mode"] = "explicit"


def _edit_rows(v):
    def fn(t):
        t["certificate"]["theorem2"]["rows"] = v
    return fn


def _edit_origin_c(t):
    t["slabs"][6]["C"][0] = 0.5


def _edit_origin_d(t):
    t["gains"]["D"][6] = [1.0]


def _edit_breakpoint(t):                  # the controller would switch at another place
    t["partition"]["breakpoints"][2] *= 0.9


def _edit_theta(t):
    t["partition"]["theta"] = [0.0, 1.0, 0.0]


def _edit_f(t):
    t["slabs"][0]["f"] *= 1.1


def _edit_q(t):
    t["slabs"][1]["Q"][0][0] *= 0.5


def _edit_origin_flag(t):
    t["slabs"][2]["contains_origin"] = False
    t["slabs"][3]["contains_origin"] = True


def _edit_cover(t):                       # chua: the partition stops short of the box
    bps = t["partition"]["breakpoints"]
    bps[0], bps[-1] = -4.5, 4.5
    _par3(t, 0, -4.5, bps[1])
    _par3(t, len(t["slabs"]) - 1, bps[-2], 4.5)


def _edit_gains(key, i, v):
    def fn(t):
        if i is None:
            t["gains"][key] = v
        else:
            t["gains"][key][i] = v * t["gains"][key][i] if key != "upsilon_coeff" else v
    return fn


def _edit_stored_gain_and_h(t):           # K and H edited together: Lemma 1 of the new K
    K = np.asarray(t["gains"]["K"][0], float) * -1.0
    t["gains"]["K"][0] = K.tolist()
    t["certificate"]["lemma1"]["H"][0] = (K @ np.asarray(t["certificate"]["lemma1"]["W"])
                                          ).tolist()


RECORD_CASES = {
    # id: (committed design, edit, the failing row expected)
    "margin_zero": ("pendulum_paper", _edit_margin(0.0), ("certificate.margin", None)),
    "margin_negative": ("chua", _edit_margin(-1.0), ("certificate.margin", None)),
    "decay_negative": ("pendulum_paper", _edit_decay, ("lemma1.decay_rate", None)),
    "eps_below_global": ("chua", _edit_eps_below_global, ("theorem2.eps", 0)),
    "eps_copy_disagrees": ("chua", _edit_eps_copy_disagrees, ("theorem2.eps", 3)),
    "eps_f0_below_certified": ("chua", _edit_eps_f0_below_certified, ("theorem2.eps", 6)),
    "eps_g_below_certified": ("chua", _edit_eps_g_below_certified, ("theorem2.eps", 0)),
    "per_slab_below_attained": ("chua", _edit_per_slab_below_attained,
                                ("bounds.attained", 0)),
    "attained_above_eps": ("chua", _edit_attained_above, ("bounds.attained", 0)),
    "mode_disagrees": ("chua", _edit_mode, ("bounds.record", None)),
    "rows_empty": ("pendulum_paper", _edit_rows([]), ("theorem2.rows", None)),
    "rows_drop_uncertain": ("pendulum_paper", _edit_rows([0]), ("theorem2.rows", None)),
    "rows_out_of_range": ("pendulum_paper", _edit_rows([1, 5]), ("theorem2.rows", None)),
    "origin_c": ("chua", _edit_origin_c, ("slab.origin_offset", 6)),
    "origin_d": ("chua", _edit_origin_d, ("slab.origin_offset", 6)),
    "breakpoint_moved": ("pendulum_paper", _edit_breakpoint, ("partition.slab", 1)),
    "theta_changed": ("pendulum_paper", _edit_theta, ("partition.slab", 0)),
    "f_not_par3": ("pendulum_paper", _edit_f, ("partition.par3", 0)),
    "q_not_par3": ("pendulum_paper", _edit_q, ("partition.par3", 1)),
    "origin_flag_moved": ("pendulum_paper", _edit_origin_flag, ("partition.origin", 2)),
    "partition_short_of_box": ("chua", _edit_cover, ("partition.breakpoints", None)),
    "gamma_zero": ("pendulum_paper", _edit_gains("gamma", None, 0.0), ("theorem1.gamma", None)),
    "delta_negative": ("chua", _edit_gains("delta", None, -0.01), ("theorem1.delta", None)),
    "alpha_halved": ("pendulum_paper", _edit_gains("alpha", 0, 0.5), ("theorem1.alpha", 0)),
    "upsilon_zero": ("chua", _edit_gains("upsilon_coeff", 6, 0.0), ("theorem1.upsilon", 6)),
    "stored_gain_unstable": ("chua", _edit_stored_gain_and_h, ("lemma1.slab", 0)),
}


@pytest.mark.parametrize("name", ["pendulum", "pendulum_paper", "chua"])
def test_committed_designs_pass_every_record_check(name):
    checks = certify.check_tree(committed(name))
    assert not _failing(checks)
    labels = {c.label for c in checks}
    assert {"certificate.margin", "lemma1.decay_rate", "theorem2.eps", "theorem2.rows",
            "slab.origin_offset", "partition.breakpoints", "partition.slab", "partition.par3",
            "partition.origin", "bounds.record", "bounds.attained", "theorem1.gamma",
            "theorem1.delta", "theorem1.alpha", "theorem1.upsilon"} <= labels


@pytest.mark.parametrize("case", sorted(RECORD_CASES))
def test_hand_edit_of_a_committed_design_fails_naming_it(case):
    name, edit, expect = RECORD_CASES[case]
    t = committed(name)
    assert expect not in _failing(certify.check_tree(t))
    edit(t)
    checks = certify.check_tree(t)
    assert expect in _failing(checks), [(c.label, c.slab, c.detail) for c in checks if not c.ok]
    row = next(c for c in checks if (c.label, c.slab) == expect)
    assert not row.ok and (row.detail or row.label.startswith("lemma1"))


def test_pendulum_paper_eps_warn_but_pass():
    """The shipped pendulum_paper uses the paper's printed eps (explicit): far below the
    attained sups (~6.6 on the origin slab), so every slab warns that the plant is not
    covered."""
    t = committed("pendulum_paper")
    assert t["bounds"]["mode"] == "explicit"
    rows = [c for c in certify.check_tree(t) if c.label == "bounds.attained"]
    assert len(rows) == len(t["slabs"]) and all(c.ok for c in rows)
    assert all(c.warning and "does not cover the plant" in c.warning for c in rows)
    origin = next(c for c in rows if t["slabs"][c.slab]["contains_origin"])
    lower = t["slabs"][origin.slab]["error_ratio"]["lower"]
    assert lower > 6 and origin.max_eig == pytest.approx((lower - 0.02) / lower)
    # the same numbers claimed as certified are a failure, not a warning
    for k in ("eps_f0", "eps_f", "eps_g"):
        t["bounds"][k]["method"] = "certified"
    t["bounds"]["mode"] = t["provenance"]["options"]["bounds"] = "certified"
    bad = _failing(certify.check_tree(t))
    assert {("bounds.attained", i) for i in range(len(t["slabs"]))} <= bad
    assert ("theorem2.eps", origin.slab) in bad         # below the certified upper bound


def test_chua_certified_eps_are_tight_and_not_warned():
    rows = [c for c in certify.check_tree(committed("chua")) if c.label == "bounds.attained"]
    assert rows and all(c.ok and c.warning is None and c.max_eig < 0 for c in rows)


def test_lemma1_is_checked_on_the_stored_gains():
    """The Lemma 1 rows are the blocks of H := K W with the stored K, not the stored H."""
    t = committed("chua")
    n = len(t["system"]["states"])
    W = np.asarray(t["certificate"]["lemma1"]["W"], float)
    slabs = [dict(s, K=t["gains"]["K"][i], D=t["gains"]["D"][i])
             for i, s in enumerate(t["slabs"])]
    t["certificate"]["lemma1"]["H"] = [[[1e9] * (n + 1)] for _ in slabs]   # ignored by blocks
    got = {(c.label, c.slab): c.max_eig for c in certify.check_tree(t)
           if c.label in ("lemma1.origin", "lemma1.slab")}
    blocks = certify.lemma1_blocks(np.asarray(t["certificate"]["scaling"]), n, slabs, W,
                                   [np.asarray(s["K"]) @ W for s in slabs],
                                   t["certificate"]["lemma1"]["lambda"],
                                   t["certificate"]["lemma1"].get("decay_rate", 0.0))
    want = {(b.label, b.slab): certify.max_eig(b.matrix) for b in blocks
            if b.label in ("lemma1.origin", "lemma1.slab")}
    assert got == want and all(v < 0 for v in got.values())
    assert all(("lemma1.gain", i) in _failing(certify.check_tree(t)) for i in range(len(slabs)))


def test_norm_bounds_of_a_slab_enclose_sampled_points():
    rng = np.random.default_rng(3)
    lower, upper = np.array([-5.0, -2.0, -3.0]), np.array([5.0, 2.0, 1.0])
    for theta in (np.array([1.0, 0.0, 0.0]), np.array([0.0, -2.0, 0.0]),
                  np.array([1.0, 1.0, 0.5])):
        for lo, hi in ((1.0, 2.5), (-3.0, -0.5), (-1.0, 1.0)):
            rmin, rmax = certify.slab_radii(theta, lo, hi, lower, upper)
            x = rng.uniform(lower, upper, size=(20000, 3))
            s = x @ theta
            x = x[(s >= lo) & (s <= hi)]
            r = np.linalg.norm(x, axis=1)
            assert x.size and rmin <= r.min() and r.max() <= rmax


def test_brackets_alone_cover_the_papers_split_and_nothing_below_it():
    """min(R r, A) <= (R r + A) / 2: the paper's half/half split of the certified sups is
    proved by the brackets; 0.9 of it fails at the kink r = A / R."""
    s = committed("chua")["slabs"][0]
    R, A = s["error_ratio"]["upper"], s["error_abs"]["upper"]
    rmin, rmax = certify.slab_radii(np.array([1.0, 0, 0, 0]), s["lower"], s["upper"],
                                np.full(4, -5.0), np.array([5.0, 5.0, 5.0, 50.0]))
    assert rmin == pytest.approx(-s["upper"]) and rmin <= A / R <= rmax
    assert certify.brackets_cover(s, R / 2, A / 2, rmin, rmax)
    assert certify.brackets_cover(s, 0.0, A, rmin, rmax)
    assert certify.brackets_cover(s, R, 0.0, rmin, rmax)
    assert not certify.brackets_cover(s, 0.45 * R, 0.45 * A, rmin, rmax)
