"""prove: the interval proof of the PALM error bounds from ``system.dynamics`` alone.

Every expectation is derived from the committed design.json at test time (the designs may be
regenerated), or from a closed form.
"""

from __future__ import annotations

import copy
import json
import math
import re
from pathlib import Path

import numpy as np
import pytest
import sympy as sp

from ismpc_gen import certify, prove

ROOT = Path(__file__).resolve().parents[1]


def _load(name: str) -> dict:
    return json.loads((ROOT / "generated" / name / "design.json").read_text(encoding="utf-8"))


def _failing(rows) -> set:
    return {(r.label, r.slab) for r in rows if not r.ok}


def _eps_rows(rows) -> dict:
    return {r.slab: r for r in rows if r.label == "proof.eps"}


def _set_eps(d: dict, i: int, pair) -> None:
    """Slab i's eps pair in both places the record keeps it."""
    d["certificate"]["theorem2"]["eps"][i] = [float(pair[0]), float(pair[1])]
    d["slabs"][i]["eps"] = {"f": float(pair[0]), "g": float(pair[1])}


# ----------------------------------------------------------------------------- committed designs

def test_committed_chua_design_proves():
    d = _load("chua")
    rows = certify.prove(d)
    L = len(d["slabs"])
    labels = [(r.label, r.slab) for r in rows]
    assert ("proof.partition", None) in labels
    assert {s for lab, s in labels if lab == "proof.palm"} == set(range(L))
    assert set(_eps_rows(rows)) == set(range(L))
    assert not _failing(rows), [r.detail for r in rows if not r.ok]
    for r in _eps_rows(rows).values():
        assert r.max_eig <= 0.0 and "proved" in r.detail and "boxes" in r.detail


def test_committed_pendulum_explicit_eps_fail_with_the_attained_ratio():
    d = _load("pendulum_paper")                 # the paper's printed eps, explicit
    assert d["bounds"]["mode"] == "explicit"
    rows = prove.prove_design(d)
    assert all(r.ok for r in rows if r.label in ("proof.palm", "proof.partition"))
    eps = _eps_rows(rows)
    o = next(i for i, s in enumerate(d["slabs"]) if s["contains_origin"])
    lower = (d["slabs"][o].get("error_ratio") or {}).get("lower")
    a0 = d["certificate"]["theorem2"]["eps"][o][0]
    assert lower is not None and lower > a0, "the printed eps_f0 is below the attained sup"
    # eps_f0 is below sup ||e_0||/||xbar|| (the bounds stage attained it): the proof fails
    # and names how far below, at least 90 % of the stored attained ratio
    row = eps[o]
    assert not row.ok
    m = re.search(r"reaches ([0-9.e+]+)x", row.detail)
    assert m, row.detail
    assert float(m.group(1)) >= 0.9 * lower / a0
    assert row.max_eig >= 0.9 * lower / a0 - 1.0


# ----------------------------------------------------------------------------- tampering

def _interior(d: dict, delta: float) -> list[int]:
    """Interior breakpoints k that can move by +delta, neither neighbour the origin slab."""
    bps = d["partition"]["breakpoints"]
    out = []
    for k in range(1, len(bps) - 1):
        if bps[k] + delta >= bps[k + 1]:
            continue
        if d["slabs"][k - 1]["contains_origin"] or d["slabs"][k]["contains_origin"]:
            continue
        if bps[k - 1] < 0.0 < bps[k] + delta or bps[k] + delta < 0.0 < bps[k + 1]:
            continue
        out.append(k)
    return out


def _move_breakpoint(d0: dict, k: int, delta: float) -> dict:
    """Breakpoint k moved by delta; the two slabs' lower/upper/Q/f updated (eq. par3), their
    operating points moved to the new centres and A/B/C re-derived there (so that
    ``proof.palm`` passes); every eps kept."""
    d = copy.deepcopy(d0)
    bps = d["partition"]["breakpoints"]
    bps[k] += delta
    theta = np.asarray(d["partition"]["theta"], float)
    (j,) = np.flatnonzero(theta)[:1]
    for i in (k - 1, k):
        s = d["slabs"][i]
        lo, hi = bps[i], bps[i + 1]
        s["lower"], s["upper"] = lo, hi
        s["Q"] = [list(2.0 * theta / (hi - lo))]
        s["f"] = -(hi + lo) / (hi - lo)
        op = [0.0] * theta.size
        op[int(j)] = 0.5 * (lo + hi) / theta[j]
        s["operating_point"] = op
    rp = prove.palm_from_record(d)
    for i in (k - 1, k):
        der = rp.derived[i]
        d["slabs"][i].update(A=der["A"].tolist(), B=der["B"].tolist(), C=der["C"].tolist())
    return d


def test_moved_breakpoint_fails_the_eps_proof_on_the_widened_slab():
    d0 = _load("chua")
    cands = _interior(d0, 0.7)
    assert cands
    caught_by_lmis = []
    for k in cands:
        d = _move_breakpoint(d0, k, 0.7)
        rows = prove.prove_design(d)
        # the record is consistent: the partition and the PALM re-derive...
        assert all(r.ok for r in rows if r.label != "proof.eps"), k
        # ...but the widened slab's eps do not bound the error there
        assert _failing(rows) == {("proof.eps", k - 1)}, k
        assert _eps_rows(rows)[k - 1].max_eig > 0
        if all(r.ok for r in certify.check_tree(d)):
            # why the proof is needed: every LMI and record check passes this record
            break
        caught_by_lmis.append(k)      # the LMIs caught this one; the proof did too (above)


def test_relabelled_explicit_and_halved_eps_fail_the_proof():
    d = _load("chua")
    d["bounds"]["mode"] = "explicit"
    for key in ("eps_f0", "eps_f", "eps_g"):
        d["bounds"][key]["method"] = "explicit"
        d["bounds"][key]["value"] = 0.5 * d["bounds"][key]["value"]
    d["provenance"]["options"]["eps"] = [d["bounds"][k]["value"]
                                         for k in ("eps_f0", "eps_f", "eps_g")]
    d["provenance"]["options"]["bounds"] = "explicit"
    for i, pair in enumerate(list(d["certificate"]["theorem2"]["eps"])):
        _set_eps(d, i, [0.5 * pair[0], 0.5 * pair[1]])
    # halving only relaxes what Theorem 1 needs (alpha >= eps_g ||S_x E||): gains unchanged
    rows = prove.prove_design(d)
    bad = _failing(rows)
    assert bad and all(label == "proof.eps" for label, _ in bad)
    o = next(i for i, s in enumerate(d["slabs"]) if s["contains_origin"])
    # eps_f0 is the certified upper end of a bracket of relative width < 1: half of it is
    # below the sup, and the proof says by how much
    assert ("proof.eps", o) in bad
    assert "explicit eps" in _eps_rows(rows)[o].detail
    assert re.search(r"reaches [0-9.]+x", _eps_rows(rows)[o].detail)


@pytest.mark.parametrize("which", ["outer", "origin"])
def test_one_halved_slab_pair_fails_exactly_that_slab(which):
    d = _load("chua")
    L = len(d["slabs"])
    i = 0 if which == "outer" else next(j for j in range(L) if d["slabs"][j]["contains_origin"])
    a, b = d["certificate"]["theorem2"]["eps"][i]
    _set_eps(d, i, [0.5 * a, 0.5 * b])
    assert _failing(prove.prove_design(d)) == {("proof.eps", i)}


@pytest.mark.parametrize("where, old, new", [
    ("parameter", "0.041", "0.05"),
    ("dynamics", "c*x1**3", "1.1*c*x1**3"),
])
def test_changed_dynamics_fail_the_palm(where, old, new):
    d = _load("chua")
    if where == "parameter":
        p = next(p for p in d["system"]["parameters"] if str(p["expr"]) == old)
        p["expr"] = new
    else:
        text = d["system"]["dynamics"]["x1"]
        assert old in text
        d["system"]["dynamics"]["x1"] = text.replace(old, new)
    rows = prove.prove_design(d)
    palm_bad = {s for label, s in _failing(rows) if label == "proof.palm"}
    # the cubic's coefficient enters A_i = df/dx at every operating point off x1 = 0
    off = {i for i, s in enumerate(d["slabs"]) if s["operating_point"][0] != 0.0}
    assert off and palm_bad == off


def test_malformed_record_is_one_failing_row_not_a_crash():
    d = _load("chua")
    d["system"]["dynamics"]["x1"] = "__import__('os')"
    (row,) = prove.prove_design(d)
    assert row.label == "proof.palm" and not row.ok and "re-derived" in row.detail


# ----------------------------------------------------------------------------- closed forms

def _chord_case(c=2.0, p=0.5, q=1.5):
    """f = c x^3 + u on x in [-2, 2], u in [-1, 1]; the slab p <= x <= q with the chord of
    c x^3 as its affine model: e = c (x - p)(x - q)(x + p + q), sup |e| at x = sqrt((p^2 + pq
    + q^2)/3)."""
    x, u = sp.symbols("x u", real=True)
    slope = c * (p * p + p * q + q * q)
    icpt = -c * p * q * (p + q)
    xs = math.sqrt((p * p + p * q + q * q) / 3.0)
    assert p < xs < q
    sup = abs(c * (xs - p) * (xs - q) * (xs + p + q))
    args = ([c * x**3 + u], (x, u), [[slope, 1.0]], [icpt], [-2.0, -1.0], [2.0, 1.0],
            [1.0, 0.0], (p, q))
    return args, sup


@pytest.mark.parametrize("rel", [1e-3, 1e-6])
def test_chord_error_sup_is_proved_just_above_and_refuted_just_below(rel):
    args, sup = _chord_case()
    above = prove.prove_bound(*args, 0.0, sup * (1 + rel))
    below = prove.prove_bound(*args, 0.0, sup * (1 - rel))
    assert above.proved, above
    assert not below.proved and below.attained > 1.0
    assert below.status == "disproved"


def test_chord_bound_with_a_ratio_term():
    """||e|| <= a ||xbar|| + b with a > 0: the worst point is where |e| - a|x| peaks (u = 0)."""
    args, _ = _chord_case()
    a = 0.3
    xs = np.linspace(0.5, 1.5, 200001)
    e = 2.0 * (xs - 0.5) * (xs - 1.5) * (xs + 2.0)
    need = float(np.max(np.abs(e) - a * xs))        # sup over the slab (grid, exact to 1e-9)
    assert prove.prove_bound(*args, a, need + 1e-4).proved
    assert not prove.prove_bound(*args, a, need - 1e-4).proved


@pytest.mark.parametrize("kind", ["cubic", "sine"])
def test_origin_ratio_sup_is_proved_just_above_and_refuted_just_below(kind):
    """Origin slab [-r, r]: ||e_0|| <= a ||(x, u)||, 0/0 at the origin (mean-value form).
    cubic: e_0 = c x^3, sup ratio c r^2; sine: e_0 = sin x - x, sup ratio 1 - sin(r)/r."""
    x, u = sp.symbols("x u", real=True)
    r, c = 0.8, 2.0
    if kind == "cubic":
        f, A, sup = c * x**3 + u, [[0.0, 1.0]], c * r * r
    else:
        f, A, sup = sp.sin(x) + u, [[1.0, 1.0]], 1.0 - math.sin(r) / r
    args = ([f], (x, u), A, [0.0], [-1.0, -1.0], [1.0, 1.0], [1.0, 0.0], (-r, r))
    above = prove.prove_bound(*args, sup * (1 + 1e-5), 0.0, origin=True)
    below = prove.prove_bound(*args, sup * (1 - 1e-5), 0.0, origin=True)
    assert above.proved and above.mean_value_boxes > 0, above
    assert not below.proved and below.attained > 1.0


def test_undecided_within_the_budget_is_a_failure_naming_the_box():
    args, sup = _chord_case()
    res = prove.prove_bound(*args, 0.0, sup * (1 + 1e-9), budget=5)
    assert res.status == "undecided" and not res.proved
    assert res.point is not None and "budget" in res.reason


def test_uncertain_rows_must_carry_no_error():
    """With ``theorem2.rows`` a list, a row left out must vanish identically: leaving out
    chua's row 0 (the cubic, nonlinear on every slab) fails every slab."""
    d = _load("chua")
    d["certificate"]["theorem2"]["rows"] = [1, 2]
    bad = {s for label, s in _failing(prove.prove_design(d)) if label == "proof.eps"}
    assert bad == set(range(len(d["slabs"])))


def test_parallel_map_gives_the_same_rows():
    executor = pytest.importorskip("ismpc_gen.executor")
    d = _load("chua")
    serial = prove.prove_design(d)
    with executor.SerialExecutor() as ex:
        assert prove.prove_design(d, executor=ex) == serial


def test_prove_depends_on_no_solver_and_no_later_stage():
    import ast
    import subprocess
    import sys

    mods = set()
    for path in (ROOT / "ismpc_gen" / "prove").glob("*.py"):      # the package's modules
        tree = ast.parse(path.read_text(encoding="utf-8"))
        mods |= {n.module for n in ast.walk(tree) if isinstance(n, ast.ImportFrom)}
        mods |= {a.name for n in ast.walk(tree) if isinstance(n, ast.Import) for a in n.names}
    assert not mods & {"bounds", "synthesis", "model", "design", "casadi", "cvxpy", "piqp"}
    code = ("import json, sys\n"
            "from ismpc_gen import prove\n"
            f"prove.prove_design(json.load(open({str(ROOT / 'generated/chua/design.json')!r})))\n"
            "bad = [m for m in sys.modules if m.split('.')[0] in ('casadi', 'cvxpy', 'piqp',"
            " 'clarabel', 'scs') or m in ('ismpc_gen.bounds', 'ismpc_gen.synthesis',"
            " 'ismpc_gen.model', 'ismpc_gen.region')]\n"
            "print(bad)\n")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                         check=True)
    # (certify walks the tree with ismpc_gen.design.lookup, so the record module is loaded; it
    # imports no stage at module level: tests/test_architecture.py)
    assert out.stdout.strip() == "[]"


def test_oblique_slab_is_contracted_and_proved():
    """theta = (1, 1): f = c (x + u)^3 with the chord along s = x + u on p <= s <= q; the
    error depends on s alone, so its sup is the 1-D chord error's."""
    x, u = sp.symbols("x u", real=True)
    c, p, q = 2.0, 0.5, 1.5
    slope = c * (p * p + p * q + q * q)
    icpt = -c * p * q * (p + q)
    xs = math.sqrt((p * p + p * q + q * q) / 3.0)
    sup = abs(c * (xs - p) * (xs - q) * (xs + p + q))
    args = ([c * (x + u) ** 3], (x, u), [[slope, slope]], [icpt], [-2.0, -1.0], [2.0, 1.0],
            [1.0, 1.0], (p, q))
    assert prove.prove_bound(*args, 0.0, sup * (1 + 1e-3)).proved
    assert not prove.prove_bound(*args, 0.0, sup * (1 - 1e-3)).proved


def test_a_rounding_residual_in_an_exact_row_is_absorbed_by_the_margin():
    """An affine row stored in floats (1/5 as 0.2) leaves a residual of ~1e-17: it counts as
    rounding only when it is affine and that small, and only if the LMI margin absorbs it."""
    import json as _json
    from pathlib import Path

    import sympy as _sp

    from ismpc_gen import prove as pv

    x1, x2 = _sp.symbols("x1 x2", real=True)
    tiny = _sp.Rational(1, 5) - _sp.Rational(0.2)
    got = pv._affine_residual(tiny * x1 - tiny * x2, (x1, x2), [0.2, -0.2], 0.0)
    assert got is not None and 1e-17 < got[0] < 1e-16 and got[1] == 0.0
    assert pv._affine_residual(_sp.Rational(1, 1000) * x1, (x1, x2), [0.2, -0.2], 0.0) is None
    assert pv._affine_residual(tiny * x1 ** 2, (x1, x2), [0.2, -0.2], 0.0) is None
    data = _json.loads((Path(__file__).parent.parent / "generated" / "chua" / "design.json")
                       .read_text())
    rp = pv.palm_from_record(data)
    assert pv._rounding_covered(data, rp, got[0], 0.0) is None
    assert "margin" in pv._rounding_covered(data, rp, 1.0, 0.0)


# ----------------------------------------------------------------------------- level form

def _bilinear_case(p=0.05, q=0.25, k=100.0):
    """Boost's error (bilinear, e = k u (x2, -x1)) on the slab p <= u <= q of x in [-1.5, 3] x
    [-2, 2]: ||e|| / ||xbar|| = k u rho / sqrt(rho^2 + u^2) (rho = ||x||) grows with u and
    rho, so its sup is at u = q and the corner rho = R = ||(3, 2)|| (closed form); and
    ||e|| - a ||xbar|| (a < k q) peaks there too."""
    x1, x2, u = sp.symbols("x1 x2 u", real=True)
    R = math.hypot(3.0, 2.0)
    args = ([k * u * x2, -k * u * x1], (x1, x2, u), [[0.0] * 3, [0.0] * 3], [0.0, 0.0],
            [-1.5, -2.0, -1.0], [3.0, 2.0, 1.0], [0.0, 0.0, 1.0], (p, q))
    ratio = k * q * R / math.hypot(R, q)                 # sup ||e|| / ||xbar||
    a = 1.0
    offset = k * q * R - a * math.hypot(R, q)            # sup ||e|| - a ||xbar||
    return args, ratio, a, offset


def test_level_form_and_monotonicity_close_a_bilinear_sup(monkeypatch):
    args, ratio, a, offset = _bilinear_case()
    new = prove.prove_bound(*args, ratio * 1.001, 0.0, budget=2000, max_boxes=200_000)
    assert new.proved and new.level_boxes > 0, new
    pair = prove.prove_bound(*args, a, offset * 1.001, budget=2000, max_boxes=200_000)
    assert pair.proved, pair
    for claim in ((ratio * 0.999, 0.0), (a, offset * 0.999)):
        below = prove.prove_bound(*args, *claim, budget=2000, max_boxes=200_000)
        assert not below.proved and below.attained > 1.0, below
    # without the level form (the prover before it) the ratio needs far more boxes
    monkeypatch.setattr(prove, "LEVEL_FORM", False)
    old = prove.prove_bound(*args, ratio * 1.001, 0.0, budget=2000, max_boxes=40 * new.boxes)
    assert not old.proved and old.stop == "cap", old
    old_pair = prove.prove_bound(*args, a, offset * 1.001, budget=2000, max_boxes=200_000)
    assert old_pair.proved and old_pair.boxes > 2 * pair.boxes
    for claim in ((ratio * 0.999, 0.0), (a, offset * 0.999)):
        assert not prove.prove_bound(*args, *claim, budget=2000, max_boxes=20_000).proved


def _random_plant(seed: int):
    """A small random plant (polynomial, with sin/cos terms for one seed in three), a random
    affine model, box and slab (axis-aligned for odd seeds, oblique for even ones), and a
    pair (a, b) >= 0 that the sampled error exceeds by 0.1 %: a false claim."""
    rng = np.random.default_rng(seed)
    n = int(rng.integers(1, 3))
    xs = sp.symbols(" ".join(f"x{i}" for i in range(1, n + 1)) + " u", real=True)
    N = n + 1
    terms = [1, *xs] + [xs[i] * xs[j] for i in range(N) for j in range(i, N)] + [xs[0] ** 3]
    if seed % 3 == 0:
        terms += [sp.sin(xs[0]), sp.cos(xs[-1]) * xs[0]]
    f = []
    for _ in range(n):
        pick = rng.choice(len(terms), size=4, replace=False)
        f.append(sum(float(np.round(rng.normal(), 3)) * terms[int(i)] for i in pick))
    lo, hi = -rng.uniform(0.5, 2.0, N), rng.uniform(0.5, 2.0, N)
    if seed % 2:
        theta = np.zeros(N)
        theta[int(rng.integers(N))] = 1.0
    else:
        theta = np.round(rng.normal(size=N), 2)
    span = sorted([theta @ np.where(theta > 0, lo, hi), theta @ np.where(theta > 0, hi, lo)])
    sig = np.sort(rng.uniform(*span, 2))
    Abar = np.round(rng.normal(size=(n, N)), 3)
    C = np.round(rng.normal(size=n), 3)
    fn = sp.lambdify(xs, [fk - sum(Abar[k, j] * xs[j] for j in range(N)) - C[k]
                          for k, fk in enumerate(f)], "numpy")
    Z = lo + (hi - lo) * rng.random((60_000, N))
    Z = Z[(Z @ theta >= sig[0]) & (Z @ theta <= sig[1])]
    E = np.stack([np.broadcast_to(np.asarray(v, float), (len(Z),)) for v in fn(*Z.T)], axis=1)
    ne, nx = np.linalg.norm(E, axis=1), np.linalg.norm(Z, axis=1)
    a = 0.999 * float(np.max(ne / nx))
    b = 0.0
    if seed % 4 != 1:
        a = float(rng.uniform(0, 1)) * float(np.median(ne / nx))
        b = 0.999 * float(np.max(ne - a * nx))
        if b < 0:
            a, b = 0.999 * float(np.max(ne / nx)), 0.0
    return (f, xs, Abar, C, lo, hi, theta, (float(sig[0]), float(sig[1]))), a, b, fn


@pytest.mark.parametrize("seed", range(16))
def test_a_false_claim_on_a_random_plant_is_never_proved(seed):
    args, a, b, _ = _random_plant(seed)
    res = prove.prove_bound(*args, a, b, budget=1500, max_boxes=1500)
    assert not res.proved, res


def test_the_level_form_decides_only_boxes_where_the_claim_holds():
    """The level form with the monotonicity test, on its own: every box it decides (sub-boxes
    of random plants, some with a coordinate starting at exactly 0, as bisection makes them)
    holds the claim at 4000 sampled points and at its corners, over the whole box."""
    decided = 0
    for seed in range(12):
        (f, xs, Abar, C, lo, hi, theta, sig), a, b, fn = _random_plant(seed)
        fx = tuple(prove.exact(sp.sympify(e)) for e in f)
        jac = tuple(tuple(sp.diff(e, s) for s in xs) for e in fx)
        task = prove.SlabTask(fx, jac, tuple(xs), np.atleast_2d(Abar), np.atleast_1d(C),
                              lo, hi, theta, sig, a, b, False, 10)
        P = prove.Prover(task)
        N = len(xs)
        rng = np.random.default_rng(1000 + seed)
        corners = [[(m >> k) & 1 for k in range(N)] for m in range(2 ** N)]
        for _ in range(250):
            c = lo + (hi - lo) * rng.random(N)
            w = (hi - lo) * 10 ** rng.uniform(-3, -0.3, N)
            blo, bhi = np.maximum(lo, c - w), np.minimum(hi, c + w)
            if rng.random() < 0.3:
                j = int(rng.integers(N))
                if blo[j] < 0 < bhi[j]:
                    blo[j] = 0.0
            fm = P._forms(blo, bhi)
            if fm.bound <= 0 or P._level(fm) is None:
                continue
            decided += 1
            Z = np.vstack([blo + (bhi - blo) * rng.random((4000, N)),
                           np.where(np.array(corners, bool), bhi, blo)])
            E = np.stack([np.broadcast_to(np.asarray(v, float), (len(Z),))
                          for v in fn(*Z.T)], axis=1)
            excess = np.linalg.norm(E, axis=1) - (a * np.linalg.norm(Z, axis=1) + b)
            assert float(np.max(excess)) <= 1e-9 * (1 + a + b), (seed, blo, bhi)
    assert decided >= 20          # the test reaches the level form


def test_a_negative_eps_is_never_decided():
    """||e|| <= a ||xbar|| + b with a < 0 (or b < 0): the forms and the level form assume a
    right-hand side >= 0; e = 0 here, and 0 <= -||xbar|| + 0.5 fails at ||xbar|| = 1."""
    x, u = sp.symbols("x u", real=True)
    args = ([x + u], (x, u), [[1.0, 1.0]], [0.0], [-1.0, -1.0], [1.0, 1.0], [1.0, 0.0],
            (-1.0, 1.0))
    for a, b in ((-1.0, 0.5), (0.5, -1e-3), (math.nan, 1.0)):
        res = prove.prove_bound(*args, a, b)
        assert not res.proved and "not finite and >= 0" in res.reason
