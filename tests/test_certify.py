"""certify: the numpy-only re-check of Lemma 1, Theorem 2 and the invariant set."""

from __future__ import annotations

import copy
import json
from functools import cache

import numpy as np
import pytest

from ismpc_gen import bounds as bounds_mod
from ismpc_gen import certify, design, model, spec, synthesis


@cache
def _tree() -> str:
    text = spec.example_path("chua").read_text(encoding="utf-8").replace("slabs = 13",
                                                                          "slabs = 5")
    text = text.replace('bounds = "certified"',
                        "bounds = { eps_f0 = 0.01, eps_f = 0.01, eps_g = 0.01 }")
    b = bounds_mod.compute_bounds(model.build_palm(spec.parse_spec(text, origin="test")))
    return json.dumps(design.from_synthesis(synthesis.synthesize(b)).data)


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
        blocks = certify.lemma1_blocks(h, n, slabs, l1["W"], l1["H"], l1["lambda"])
        blocks += certify.theorem2_blocks(h, n, slabs, t2["P"], t["gains"]["S"], t2["eta0"],
                                          t2["eta"], t2["eps"])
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
                                    t2["eta"], t2["eps"], form="exact")
    assert all(certify.max_eig(b.matrix) < 0 for b in exact
               if b.label in ("theorem2.origin", "theorem2.slab"))


def test_unknown_form_is_rejected():
    t = tree()
    t["certificate"]["theorem2"]["form"] = "wishful"
    (row,) = certify.check_tree(t)
    assert row.label == "certificate.malformed:ValueError"


def test_certify_does_not_import_later_stages():
    import ast
    import inspect

    src = inspect.getsource(certify)
    mods = {n.module for n in ast.walk(ast.parse(src)) if isinstance(n, ast.ImportFrom)}
    mods |= {a.name for n in ast.walk(ast.parse(src)) if isinstance(n, ast.Import)
             for a in n.names}
    assert not mods & {"cvxpy", "synthesis", "design", ".synthesis", ".design"}
    assert copy.copy(mods) <= {"__future__", "collections.abc", "dataclasses", "numpy"}
