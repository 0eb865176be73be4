"""One truth: ``certify`` re-derives every derived number of a design record, ties the region to
the spec text the record carries, and exits 2 or 4 (never 70) on a damaged record.

The record's leaves are classified by :func:`ismpc_gen.derived.classify`; these tests hold the
classification to the committed designs (every leaf has a kind), edit every derived leaf of a
committed design and require a refusal naming the field, and damage records at random (drop,
retype, scale, truncate) through the CLI.
"""

from __future__ import annotations

import copy
import json
import random
import re
from pathlib import Path

import pytest

from ismpc_gen import cli, derived

ROOT = Path(__file__).parent.parent
COMMITTED = sorted((ROOT / "generated").glob("*/design.json"))


def _tree(name: str) -> dict:
    return json.loads((ROOT / "generated" / name / "design.json").read_text())


def _set(tree, path: str, value) -> None:
    parts = re.findall(r"[^.\[\]]+|\[\d+\]", path)
    node = tree
    for p in parts[:-1]:
        node = node[int(p[1:-1])] if p.startswith("[") else node[p]
    last = parts[-1]
    if last.startswith("["):
        node[int(last[1:-1])] = value
    else:
        node[last] = value


def _edited(v):
    """A value that differs from ``v`` in a way that matters (never a last-ulp change)."""
    if isinstance(v, bool):
        return not v
    if isinstance(v, (int, float)):
        return v * 2 if v else 1e-3
    if isinstance(v, str):
        return v + " (edited)"
    return 1.0


@pytest.mark.parametrize("path", COMMITTED, ids=lambda p: p.parent.name)
def test_every_leaf_of_a_committed_design_has_a_kind(path):
    tree = json.loads(path.read_text())
    unknown = [p for p, _ in derived.leaves(tree) if derived.classify(p) is None]
    assert not unknown
    kinds = {derived.classify(p) for p, _ in derived.leaves(tree)}
    assert kinds == {"primary", "derived", "history"}


@pytest.mark.parametrize("path", COMMITTED, ids=lambda p: p.parent.name)
def test_a_committed_design_rederives_exactly_its_derived_part(path):
    rows = derived.check_record(json.loads(path.read_text()))
    assert [r for r in rows if not r.ok] == []
    assert any(r.label == "record.derived" and r.ok for r in rows)


def test_every_edit_of_a_derived_leaf_is_refused_naming_it():
    tree = _tree("chua")
    fresh = derived.derive(tree)
    edited = 0
    for path, v in derived.leaves(tree):
        if derived.classify(path) != "derived":
            continue
        bad = copy.deepcopy(tree)
        _set(bad, path, _edited(v))
        # derive() reads primary data only: the edit does not move what it rebuilds
        rows = [r for r in derived.compare(bad, fresh) if not r.ok]
        assert rows, path
        assert path in rows[0].detail, (path, rows[0].detail)
        edited += 1
    assert edited > 400          # chua's derived part: slabs, gains, certificate, verdict


@pytest.mark.slow
def test_derive_depends_on_the_primary_data_only():
    tree = _tree("pendulum")
    bad = copy.deepcopy(tree)
    _set(bad, "certificate.implemented.continuous.level", 50.0)
    _set(bad, "certificate.invariant_set.extent[0]", 9.0)
    _set(bad, "provenance.solver", "edited")
    assert derived.derive(bad) == derived.derive(tree)


#: The issue's five edits of chua's record: each alone gave exit 0 and a false printed number.
FIVE = [("certificate.implemented.continuous.level", 50.0),
        ("certificate.implemented.sampled.axis_intercepts", 2.0),
        ("certificate.implemented.sampled.extent", 0.5),
        ("certificate.implemented.constants.decay", 50.0),
        ("certificate.implemented.constants.sampled_decay", 50.0),
        ("certificate.invariant_set.axis_intercepts", 2.0),
        ("certificate.invariant_set.extent", 2.0)]


@pytest.mark.parametrize("field,factor", FIVE, ids=[f for f, _ in FIVE])
def test_certify_and_render_refuse_a_scaled_derived_field(tmp_path, capsys, field, factor):
    tree = _tree("chua")
    node = tree
    keys = field.split(".")
    for k in keys[:-1]:
        node = node[k]
    v = node[keys[-1]]
    node[keys[-1]] = [x * factor for x in v] if isinstance(v, list) else v * factor
    (tmp_path / "design.json").write_text(json.dumps(tree))
    assert cli.main(["certify", str(tmp_path), "--fast"]) == 2
    err = capsys.readouterr().err
    assert "record.derived" in err and field in err
    assert cli.main(["render", str(tmp_path / "design.json"), "-o", str(tmp_path / "out")]) == 2
    assert not (tmp_path / "out").exists()


# ----------------------------------------------------------------------------- region

def _scaled_box(tree: dict, s: float) -> dict:
    t = copy.deepcopy(tree)
    t["region"]["lower"] = [s * v for v in t["region"]["lower"]]
    t["region"]["upper"] = [s * v for v in t["region"]["upper"]]
    return t


@pytest.mark.slow
def test_the_region_claim_follows_from_the_spec_text_not_from_provenance():
    tree = _tree("chua")
    assert derived.scaled_region(tree) is None            # the spec's own box
    small = _scaled_box(tree, 0.25)
    s, how = derived.scaled_region(small)
    assert s == pytest.approx(0.25) and how == "the region fallback"
    # no provenance field can say otherwise
    small["provenance"]["region_search"] = None
    assert derived.scaled_region(small)[0] == pytest.approx(0.25)
    rows = {r.label: r for r in derived.spec_rows(small)}
    assert rows["record.region"].ok and "scaled by 0.25" in rows["record.region"].detail
    # and the verdict's reason must say so: the stored one (the spec's box) is refused
    again = derived.derive(small)["certificate.verdict"]["reason"]
    assert "the spec's box scaled by 0.25" in again
    assert "scaled" not in tree["certificate"]["verdict"]["reason"]
    consistent = derived.fill(copy.deepcopy(small))      # every derived field re-derived
    assert all(r.ok for r in derived.compare(consistent))
    consistent["certificate"]["verdict"]["reason"] = tree["certificate"]["verdict"]["reason"]
    bad = [r for r in derived.compare(consistent) if not r.ok]
    assert len(bad) == 1 and "certificate.verdict.reason" in bad[0].detail


def test_a_box_that_is_not_the_spec_box_scaled_is_refused():
    tree = _tree("chua")
    grown = _scaled_box(tree, 2.0)
    assert not {r.label: r for r in derived.spec_rows(grown)}["record.region"].ok
    skew = copy.deepcopy(tree)
    skew["region"]["upper"][0] *= 0.5
    assert not {r.label: r for r in derived.spec_rows(skew)}["record.region"].ok


def test_the_model_must_be_the_spec_texts():
    tree = _tree("chua")
    tree["system"]["dynamics"]["x3"] = "2*x2/L"
    rows = {r.label: r for r in derived.spec_rows(tree)}
    assert not rows["record.spec"].ok and "system.dynamics" in rows["record.spec"].detail
    del tree["system"]["spec"]
    assert not {r.label: r for r in derived.spec_rows(tree)}["record.spec"].ok


# ----------------------------------------------------------------------------- damage

def _mutations(tree: dict, rng: random.Random, count: int):
    """``count`` damaged copies of ``tree``: (what, tree or text)."""
    paths = [p for p, _ in derived.leaves(tree) if derived.classify(p) != "history"]
    text = json.dumps(tree, indent=1)
    for _ in range(count):
        op = rng.choice(("drop", "retype", "scale", "truncate-list", "truncate-file", "null"))
        if op == "truncate-file":
            yield op, text[:rng.randrange(1, len(text) - 1)]
            continue
        path = rng.choice(paths)
        parts = re.findall(r"[^.\[\]]+|\[\d+\]", path)
        # the node to damage: the leaf or one of its ancestors
        cut = rng.randrange(1, len(parts) + 1)
        sub = "".join(p if p.startswith("[") else f".{p}" for p in parts[:cut]).lstrip(".")
        t = copy.deepcopy(tree)
        parent_parts, last = parts[:cut - 1], parts[cut - 1]
        parent = t
        for p in parent_parts:
            parent = parent[int(p[1:-1])] if p.startswith("[") else parent[p]
        key = int(last[1:-1]) if last.startswith("[") else last
        value = parent[key]
        if op == "drop":
            del parent[key]
        elif op == "null":
            parent[key] = None
        elif op == "retype":
            parent[key] = rng.choice(("text", [1.0], {"x": 1}, True, 7))
        elif op == "scale":
            parent[key] = rng.choice((2.0, 0.5, -1.0, 1e300, float("nan"))) * value \
                if isinstance(value, (int, float)) and not isinstance(value, bool) \
                else rng.choice((2.0, -1.0))
        else:
            parent[key] = value[:-1] if isinstance(value, list) and value else []
        yield f"{op} {sub}", t


def _damage(tmp_path, capsys, count: int, seed: int):
    rng = random.Random(seed)
    refused = 0
    total = 0
    for path in COMMITTED:
        tree = json.loads(path.read_text())
        for i, (what, bad) in enumerate(_mutations(tree, rng, count)):
            d = tmp_path / f"{path.parent.name}-{i}"
            d.mkdir()
            (d / "design.json").write_text(bad if isinstance(bad, str) else json.dumps(bad))
            rc = cli.main(["certify", str(d), "--fast"])
            err = capsys.readouterr().err
            assert rc != 70, (what, err)
            assert rc in (0, 2, 4), (what, rc, err)
            if rc == 2:
                lines = [ln for ln in err.splitlines() if ln.startswith("ismpc-gen:")]
                assert len(lines) >= 1, (what, err)
                assert all("\n" not in ln for ln in lines)
                refused += 1
            total += 1
    return refused, total


def test_damaged_records_exit_2_or_4_never_70(tmp_path, capsys):
    refused, total = _damage(tmp_path, capsys, count=15, seed=1)
    assert refused >= 0.8 * total


@pytest.mark.slow
def test_three_hundred_damaged_records_exit_2_or_4_never_70(tmp_path, capsys):
    refused, total = _damage(tmp_path, capsys, count=110, seed=2)
    assert total >= 300
    assert refused >= 0.8 * total


# ----------------------------------------------------------------------------- the audit's holes

def _write(tmp_path, tree, name="d") -> Path:
    d = tmp_path / name
    d.mkdir()
    (d / "design.json").write_text(tree if isinstance(tree, str) else json.dumps(tree))
    return d


@pytest.mark.parametrize("edit", ["units", "verdict", "sample_time"])
def test_a_consistent_edit_of_a_spec_tied_field_is_refused(tmp_path, capsys, edit):
    """Units carried into the generated comments, the verdict's value and the sample time are
    tied to the spec text (and its overrides) or to the checks, even when every derived field
    is re-derived to match (derived.fill): certify and render refuse."""
    tree = _tree("pendulum_paper")
    if edit == "units":
        tree["system"]["units"]["x1"] = "rad */\n#define real_t int /* "
    elif edit == "verdict":
        tree["certificate"]["verdict"]["value"] = "certified for the plant"
    else:
        tree["gains"]["sample_time"] = 1e-5
    derived.fill(tree)
    d = _write(tmp_path, tree)
    assert cli.main(["certify", str(d), "--fast"]) == 2
    label = {"units": "record.spec", "verdict": "record.verdict",
             "sample_time": "record.spec"}[edit]
    assert label in capsys.readouterr().err
    assert cli.main(["render", str(d / "design.json"), "-o", str(tmp_path / "out")]) == 2
    assert not (tmp_path / "out").exists()


@pytest.mark.parametrize("text", ["NaN", "Infinity", "[" * 100000 + "]" * 100000])
def test_non_numbers_and_deep_nesting_are_refused_not_crashed(tmp_path, capsys, text):
    raw = (ROOT / "generated" / "chua" / "design.json").read_text()
    bad = raw.replace('"margin": 1e-06', f'"margin": {text}', 1) if len(text) < 10 else \
        raw.rstrip().rstrip("}") + f', "zzz": {text}' + "}"
    d = _write(tmp_path, bad)
    assert cli.main(["certify", str(d), "--fast"]) == 2
    assert "internal error" not in capsys.readouterr().err


@pytest.mark.slow
def test_report_of_a_scaled_box_without_its_history(tmp_path):
    tree = _scaled_box(_tree("chua"), 0.5)
    derived.fill(tree)
    tree["provenance"]["region_search"] = None
    d = _write(tmp_path, tree)
    assert cli.main(["report", str(d), "-q"]) == 0
    assert "scaled by 0.5" in (d / "report.md").read_text()
