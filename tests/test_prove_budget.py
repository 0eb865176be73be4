"""The interval prover's adaptive budget: a sup that the first budget leaves undecided is
proved in later rounds (x GROWTH boxes each), and a cap too small fails with a row that says
how many boxes were spent, how many are left, how close the eps are to the sup and what to do.
And `design` never claims what `certify` refutes, on two user-style specs.

Every expectation is derived at test time (from a closed form or from the design just made).
"""

from __future__ import annotations

import json
import re
from pathlib import Path

import pytest
from test_prove import _chord_case  # the closed-form chord case (f = 2 x^3 + u)

from ismpc_gen import certify, prove
from ismpc_gen.cli import main

ROOT = Path(__file__).resolve().parents[1]
SPECS = ROOT / "tests" / "specs"


def test_the_budget_grows_until_the_sup_is_proved():
    args, sup = _chord_case()
    eps = sup * (1 + 1e-6)
    full = prove.prove_bound(*args, 0.0, eps, budget=10**6)
    assert full.proved
    first = max(2, full.boxes // 8)           # a first round that cannot close it
    one = prove.prove_bound(*args, 0.0, eps, budget=first)
    assert one.status == "undecided" and one.undecided > 0
    grown = prove.prove_bound(*args, 0.0, eps, budget=first, max_boxes=100 * full.boxes)
    assert grown.proved, grown
    assert grown.boxes > first
    # the rounds continue the same search: sound, it proves the claim or fails
    below = prove.prove_bound(*args, 0.0, sup * (1 - 1e-6), budget=first,
                              max_boxes=100 * full.boxes)
    assert not below.proved


def test_a_cap_too_small_fails_with_the_boxes_left_and_the_remedy():
    args, sup = _chord_case()
    eps = sup * (1 + 1e-6)
    full = prove.prove_bound(*args, 0.0, eps, budget=10**6)
    cap = max(4, full.boxes // 4)
    res = prove.prove_bound(*args, 0.0, eps, budget=2, max_boxes=cap)
    assert res.status == "undecided" and res.stop == "cap"
    assert res.boxes >= cap and res.undecided > 0
    assert len(res.rounds) >= 2                        # it did escalate before the cap
    # the bracket of the sup over the bound: attained <= sup/eps <= upper
    assert res.attained <= sup / eps * (1 + 1e-9)
    assert res.upper >= sup / eps * (1 - 1e-9)
    n = prove.suggested_max_boxes(res)
    assert n > cap
    assert prove.prove_bound(*args, 0.0, eps, budget=2, max_boxes=n).proved


def _committed(name: str) -> dict:
    p = ROOT / "generated" / name / "design.json"
    if not p.exists():
        pytest.skip(f"{p} is not there")
    return json.loads(p.read_text(encoding="utf-8"))


def test_design_rows_name_boxes_undecided_and_max_boxes():
    d = _committed("chua")
    assert all(r.ok for r in prove.prove_design(d)), "the committed chua design proves"
    most = max(int(re.search(r"(\d+) boxes", r.detail).group(1))
               for r in prove.prove_design(d) if r.label == "proof.eps")
    assert most >= 4
    small = prove.prove_design(d, budget=2, max_boxes=most // 2)
    bad = [r for r in small if r.label == "proof.eps" and not r.ok]
    assert bad
    for r in bad:
        m = re.search(r"budget of (\d+) boxes spent.*?, (\d+) undecided", r.detail)
        assert m, r.detail
        assert int(m.group(2)) > 0
        n = re.search(r"ismpc-gen certify DIR --max-boxes (\d+)", r.detail)
        assert n and int(n.group(1)) > most // 2, r.detail
        assert "x the largest error found" in r.detail and "re-design" in r.detail
    # the same tree with a cap at the largest slab's boxes proves again, from a small start
    assert all(r.ok for r in prove.prove_design(d, budget=2, max_boxes=4 * most))


def test_design_proof_is_what_certify_runs():
    d = _committed("chua")
    assert prove.design_proof(d) == certify.prove(d)


def test_certify_rejects_a_nonpositive_max_boxes(capsys):
    if not (ROOT / "generated" / "chua" / "design.json").exists():
        pytest.skip("no committed chua design")
    code = main(["certify", str(ROOT / "generated" / "chua"), "--max-boxes", "0", "-q"])
    assert code == 2
    assert "--max-boxes" in capsys.readouterr().err


EXIT = {"certified for the plant": 0, "certified for the given eps only": 4,
        "not certified": 2}


@pytest.mark.slow
@pytest.mark.parametrize("spec", ["diag3", "lorenz_shifted"])
def test_design_and_certify_agree(spec, tmp_path):
    out = tmp_path / spec
    code = main(["design", str(SPECS / f"{spec}.toml"), "-o", str(out), "-q", "--no-report"])
    if code == 3:
        pytest.skip(f"{spec}: no feasible design (design exit 3), nothing to certify")
    assert code == 0
    data = json.loads((out / "design.json").read_text(encoding="utf-8"))
    claimed = data["certificate"]["verdict"]["value"]
    assert main(["certify", str(out), "-q"]) == EXIT[claimed]
