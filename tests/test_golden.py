"""Golden files: every committed ``generated/<name>/`` re-renders byte for byte from its
``design.json``. ``pytest --update-golden`` rewrites them (then review ``git diff``)."""

from __future__ import annotations

from pathlib import Path

import pytest

from ismpc_gen import design as design_mod
from ismpc_gen import render
from ismpc_gen.output import write_tree

ROOT = Path(__file__).resolve().parent.parent
GENERATED = ROOT / "generated"
COMMITTED = sorted(p.parent for p in GENERATED.glob("*/design.json"))


def _rewrite(directory: Path) -> None:
    """Re-render in place (atomically); stale files in c/, python/, vectors/ are removed,
    report.md, plots/ and the rest are kept."""
    d = design_mod.load(directory / "design.json")
    files = render.render(d, precision=render.rendered_precision(directory, d.name))
    write_tree(directory, files, managed=sorted({rel.split("/", 1)[0] for rel in files
                                                 if "/" in rel}))


@pytest.mark.skipif(not COMMITTED, reason="no generated/*/design.json committed yet")
@pytest.mark.parametrize("directory", COMMITTED, ids=[p.name for p in COMMITTED])
def test_golden(directory: Path, update_golden: bool):
    if update_golden:
        _rewrite(directory)
    chunks = render.check(directory)
    assert not chunks, (
        f"generated/{directory.name} is out of date with its design.json; run "
        f"`pytest --update-golden` (or `ismpc-gen check`) and review the diff:\n"
        + "\n".join(chunks)[:20000])


def test_golden_mechanism_detects_a_stale_tree(pendulum_design, tmp_path):
    """The comparison used above fails on a one-byte change and --update-golden repairs it."""
    root = tmp_path / "pendulum"
    root.mkdir()
    (root / "design.json").write_bytes(pendulum_design.to_json())
    _rewrite(root)
    assert render.check(root) == []
    py = root / "python" / "pendulum_ismpc.py"
    py.write_bytes(py.read_bytes().replace(b"NSLABS = 5", b"NSLABS = 4"))
    (root / "c" / "old_name_ismpc.c").write_text("/* stale */\n")
    (root / "plots").mkdir()
    (root / "plots" / "x.png").write_bytes(b"png")
    assert len(render.check(root)) == 2
    _rewrite(root)
    assert (root / "plots" / "x.png").read_bytes() == b"png"
    assert render.check(root) == [] and not (root / "c" / "old_name_ismpc.c").exists()


@pytest.mark.skipif(not COMMITTED, reason="no generated/*/design.json committed yet")
@pytest.mark.parametrize("directory", COMMITTED, ids=[p.name for p in COMMITTED])
def test_committed_record_carries_no_figure_of_the_solver_path(directory: Path):
    """How many SDPs the search solved is a figure of its route, not of the design (skipping
    two P_d candidates gave pendulum_paper's design byte for byte with a different count, and
    failed CI's `check --redesign`): run figures go to timings.md, so the committed record and
    everything hashed from it change only when the design does."""
    import json

    tree = json.loads((directory / "design.json").read_text(encoding="utf-8"))
    prov = tree["provenance"]
    run_figures = {"sdp_count", "seconds", "wall_time", "host", "date"}
    assert not run_figures & set(prov), sorted(run_figures & set(prov))
    for row in prov.get("attempts") or ():
        assert not run_figures & set(row), row
