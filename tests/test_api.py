"""The Python API, used the way a notebook does (a small, fast corpus plant: duffing)."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

import ismpc_gen
from ismpc_gen import reference
from ismpc_gen.errors import SpecError

ROOT = Path(__file__).parent.parent


@pytest.fixture(scope="module")
def cache_dir(tmp_path_factory):
    return tmp_path_factory.mktemp("bounds-cache")


@pytest.fixture(scope="module")
def duffing(cache_dir):
    """A notebook's first cell: a built-in spec, one option overridden (a fresh disk cache)."""
    with pytest.MonkeyPatch.context() as mp:
        mp.setenv("ISMPC_GEN_CACHE_DIR", str(cache_dir))
        spec = ismpc_gen.load_spec("duffing")
        return ismpc_gen.design(spec, delta=0.02, workers=1)


def test_import_is_light():
    code = ("import sys, ismpc_gen; ismpc_gen.__version__; "
            "print(' '.join(m for m in sys.modules if m.split('.')[0] in "
            "('numpy', 'sympy', 'cvxpy', 'casadi') or (m.startswith('ismpc_gen.') "
            "and m != 'ismpc_gen.numerics')))")
    # ismpc_gen.numerics (standard library only) is the one module loaded: it pins the numerics
    # before anything loads numpy
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, cwd=ROOT,
                       check=True)
    assert r.stdout.strip() == ""


def test_unknown_option_suggests_the_closest():
    spec = ismpc_gen.load_spec("duffing")
    with pytest.raises(SpecError, match=r"design.per_slab_esp: unknown option.*"
                                        r"Did you mean 'per_slab_eps'"):
        ismpc_gen.design(spec, per_slab_esp=True)
    with pytest.raises(SpecError, match="design.delta: must be positive"):
        ismpc_gen.design(spec, delta=-1.0)
    with pytest.raises(SpecError, match="Did you mean 'duffing'"):
        ismpc_gen.load_spec("dufing")


@pytest.mark.slow
def test_design_verdict_and_option(duffing):
    assert isinstance(duffing, ismpc_gen.api.Design)
    assert isinstance(duffing.record, ismpc_gen.design.Design)      # the record module
    assert duffing.record.delta == 0.02                             # the override was used
    assert duffing.record.provenance.options.get("delta") == 0.02
    assert duffing.verdict.value == "certified for the plant"
    assert duffing.verdict.certified_for_plant and duffing.verdict.reason
    assert any("computed" in n for n in duffing.notes)


@pytest.mark.slow
def test_certified_set_against_P_and_level(duffing):
    cs = duffing.certified_set
    inv = duffing.record.invariant_set
    np.testing.assert_array_equal(cs.P, np.asarray(inv.P))
    assert cs.level == inv.level and cs.variables == ("x", "v", "u")
    for k, name in enumerate(cs.variables):
        e = np.zeros(3)
        e[k] = 1.0
        b = cs.boundary_point(e)
        assert cs.V(b) == pytest.approx(cs.level, rel=1e-12)          # on the boundary
        # the half-width along an axis is where the axis meets the boundary
        assert cs.half_widths[name] == pytest.approx(b[k], rel=1e-12)
        assert cs.half_widths[name] == pytest.approx(np.sqrt(cs.level / cs.P[k, k]), rel=1e-12)
    assert cs.contains([0.0, 0.0]) and not cs.contains(2 * cs.boundary_point([1, 0, 0])[:2])


@pytest.mark.slow
def test_simulate_from_inside_stays_in_the_box(duffing):
    cs = duffing.certified_set
    x0 = 0.9 * cs.boundary_point([1.0, 0.5, 0.0])[:2]
    assert cs.contains(x0)
    res = duffing.simulate(x0, t_end=5.0)
    assert res.stayed and res.left_region is None
    lo, hi = duffing.record.lower, duffing.record.upper
    assert np.all(res.x >= lo[:2]) and np.all(res.x <= hi[:2])
    assert np.all(res.u >= lo[2:]) and np.all(res.u <= hi[2:])
    text = repr(res)
    assert "stayed in X x U" in text and len(text.splitlines()) <= 4 and "array(" not in text


@pytest.mark.slow
def test_render_and_the_generated_controller_matches_the_reference(duffing, tmp_path):
    out = duffing.render(tmp_path / "duffing")
    assert (out / "design.json").read_bytes() == duffing.record.to_json()
    assert (out / "c" / "duffing_ismpc.c").is_file()
    x0 = [0.3, -0.2]
    gen = duffing.controller(x0)
    assert type(gen).__module__.startswith("_ismpc_generated_")     # loaded from the file
    ref = reference.Controller(duffing.record, x0)
    rng = np.random.default_rng(1)
    x = np.array(x0)
    for _ in range(200):
        u_gen = gen.step(list(x))
        u_ref = ref.step(x)
        assert list(u_gen) == list(u_ref)                           # equal outputs
        assert gen.region == ref.region and gen.status == ref.status
        x = x + 0.01 * rng.normal(size=2)


@pytest.mark.slow
def test_save_and_load_round_trip(duffing, tmp_path):
    path = duffing.save(tmp_path / "d")
    again = ismpc_gen.load_design(path)
    assert again.record.sha256 == duffing.record.sha256
    assert ismpc_gen.load_design(tmp_path / "d").verdict == duffing.verdict


@pytest.mark.slow
def test_reprs_are_short(duffing):
    for obj in (duffing, duffing.certified_set, duffing.verdict, duffing.record):
        text = repr(obj)
        assert len(text.splitlines()) <= 4 and "array(" not in text, text
    assert "duffing" in repr(duffing) and "|x| <=" in repr(duffing)


@pytest.mark.slow
def test_second_design_does_no_branch_and_bound(duffing, cache_dir, monkeypatch):
    """Same spec, same options, the disk cache of the first: every sup and pair is a hit, so
    no task runs (counted at the task entry points), and the design is the same bytes."""
    from ismpc_gen.bounds import stage

    calls = []

    def counted(fn):
        def wrapper(task):
            calls.append(type(task).__name__)
            return fn(task)
        return wrapper

    monkeypatch.setenv("ISMPC_GEN_CACHE_DIR", str(cache_dir))
    monkeypatch.setattr(stage, "run_sup", counted(stage.run_sup))
    monkeypatch.setattr(stage, "run_pair", counted(stage.run_pair))
    again = ismpc_gen.design("duffing", delta=0.02, workers=1)
    assert calls == []
    assert again.synthesis.bounds.computed == 0
    assert again.synthesis.bounds.reused == again.synthesis.bounds.tasks > 0
    assert again.record.sha256 == duffing.record.sha256


@pytest.mark.slow
def test_design_from_a_bounds_file(duffing, tmp_path, monkeypatch):
    """``bounds_file``: the bounds stage does not run at all, and the design is the same."""
    from ismpc_gen import bounds

    path = tmp_path / "bounds.json"
    path.write_text(json.dumps(bounds.bounds_file_dict(duffing.synthesis.bounds)))

    def refuse(*a, **k):
        raise AssertionError("compute_bounds called")

    monkeypatch.setattr(bounds, "compute_bounds", refuse)
    again = ismpc_gen.design("duffing", delta=0.02, bounds_file=path)
    assert again.record.sha256 == duffing.record.sha256
    with pytest.raises(ismpc_gen.errors.InputError, match="design.eps_split"):
        ismpc_gen.design("duffing", eps_split="paper", bounds_file=path)


@pytest.mark.slow
def test_an_unguarded_script_designs(tmp_path):
    """A plain script without ``if __name__ == "__main__":`` (what a user pastes from the README)
    must not be re-run by the bounds pool's workers: the API goes serial for scripts."""
    script = tmp_path / "snippet.py"
    script.write_text('import ismpc_gen\nd = ismpc_gen.design("duffing")\nprint(d.verdict.value)\n')
    res = subprocess.run([sys.executable, str(script)], capture_output=True, text=True,
                         timeout=600, cwd=tmp_path)
    assert res.returncode == 0, res.stderr[-2000:]
    assert res.stdout.strip().splitlines()[-1] == "certified for the plant"
