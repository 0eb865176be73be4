"""The pipeline driver (``ismpc_gen/pipeline.py``): the one place that chains the stages, a
design interrupted in its bounds resumes from the disk cache to the same design.json, and the
refinement and the region fallback run through it."""

from __future__ import annotations

import ast
from pathlib import Path

import pytest

from ismpc_gen import design, pipeline, spec

PKG = Path(__file__).parent.parent / "ismpc_gen"


def _calls(path: Path) -> set[str]:
    """The names a module calls or imports (``from x import y`` gives ``y``); for a package,
    every module of it."""
    files = sorted(path.rglob("*.py")) if path.is_dir() else [path]
    trees = [ast.parse(f.read_text(encoding="utf-8")) for f in files]
    out: set[str] = set()
    for node in (n for tree in trees for n in ast.walk(tree)):
        if isinstance(node, ast.ImportFrom):
            out |= {a.name for a in node.names}
        elif isinstance(node, ast.Call):
            f = node.func
            out.add(f.attr if isinstance(f, ast.Attribute) else getattr(f, "id", ""))
    return out


def test_no_stage_reruns_the_earlier_stages():
    """Synthesis and the region search do not build a PALM or bound one themselves: the
    driver hands them ``repartition`` and ``design_box``. The CLI, the API and the corpus bench
    design through the driver, not by chaining bounds and synthesis."""
    staged = [p for p in (PKG / "synthesis").glob("*.py")] + [PKG / "region.py"]
    for p in staged:
        used = _calls(p)
        assert not used & {"build_palm", "compute_bounds", "with_partition"}, p.name
    for p in (PKG / "cli", PKG / "api.py", PKG / "bench" / "corpus.py"):
        assert not _calls(p) & {"synthesize", "search_region", "from_synthesis", "proved"}, \
            p.name
    assert {"run"} <= _calls(PKG / "cli") and {"run"} <= _calls(PKG / "api.py")


def test_synthesis_without_the_driver_does_not_refine():
    """Called on its own (no ``repartition``), synthesis keeps the bounds' partition: the
    refinement needs the earlier stages, which only the driver runs."""
    from test_synthesis import OFF_THETA

    from ismpc_gen import model, synthesis
    from ismpc_gen.bounds import compute_bounds
    from ismpc_gen.errors import InfeasibleError

    text = OFF_THETA.replace("refine_limit = 0", 'refine_limit = 2\nregion = "given"')
    b = compute_bounds(model.build_palm(spec.parse_spec(text, origin="test")), workers=1)
    with pytest.raises(InfeasibleError) as alone:
        synthesis.synthesize(b)
    assert not any(str(r.result).startswith("refinement") for r in alone.value.attempt_rows)
    assert {r.slabs for r in alone.value.attempt_rows} == {3}
    with pytest.raises(InfeasibleError) as driven:
        pipeline.synthesize(b)
    rows = driven.value.attempt_rows
    assert max(r.slabs for r in rows) > 3 or \
        any(str(r.result).startswith("refinement stopped") for r in rows)


@pytest.mark.slow
def test_a_design_interrupted_in_its_bounds_resumes_to_the_same_record(tmp_path, monkeypatch):
    """A design stopped after 3 of its sups (an exception, as from Ctrl-C or a timeout) kept
    them in the disk cache; the design run again computes only the others and writes the
    design.json of an uninterrupted run with an empty cache, byte for byte."""
    from ismpc_gen.bounds import cache as cache_mod
    from ismpc_gen.bounds import stage

    sp = spec.load_spec("duffing")
    monkeypatch.setenv("ISMPC_GEN_CACHE_DIR", str(tmp_path / "whole"))
    whole = pipeline.run(sp, workers=1)
    real = stage.run_sup
    calls: list[str] = []

    def stopping(task):
        if len(calls) == 3:
            raise KeyboardInterrupt
        calls.append(task.kind)
        return real(task)

    monkeypatch.setenv("ISMPC_GEN_CACHE_DIR", str(tmp_path / "cut"))
    monkeypatch.setattr(cache_mod, "_DISK_CACHES", {})
    monkeypatch.setattr(stage, "run_sup", stopping)
    with pytest.raises(KeyboardInterrupt):
        pipeline.run(sp, workers=1)
    assert len(list((tmp_path / "cut").glob("*.json"))) == 3
    monkeypatch.setattr(stage, "run_sup", real)
    again = pipeline.run(sp, workers=1)
    assert any("3 of" in n and "from the cache" in n for n in again.notes)
    assert design.dumps(again.design.data) == design.dumps(whole.design.data)
