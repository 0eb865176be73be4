"""Atomic output: a failing or interrupted write leaves the existing directory unchanged."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import textwrap
import time
from pathlib import Path

import pytest

from ismpc_gen.errors import InputError
from ismpc_gen.output import write_tree


def snapshot(d: Path) -> dict[str, bytes]:
    return {str(p.relative_to(d)): p.read_bytes() for p in sorted(d.rglob("*")) if p.is_file()}


@pytest.fixture
def existing(tmp_path):
    d = tmp_path / "gen" / "pendulum"
    write_tree(d, {"design.json": b"{}\n", "c/a.c": b"old\n", "c/stale.c": b"x\n",
                   "notes.txt": b"mine\n"})
    return d


def test_write_replaces_managed_and_keeps_foreign_files(existing):
    write_tree(existing, {"design.json": b"{1}\n", "c/a.c": b"new\n"})
    snap = snapshot(existing)
    assert snap == {"design.json": b"{1}\n", "c/a.c": b"new\n", "notes.txt": b"mine\n"}
    assert [p.name for p in existing.parent.iterdir()] == ["pendulum"], "no temp dirs left"


def test_failure_leaves_directory_unchanged(existing, monkeypatch):
    before = snapshot(existing)
    real = Path.write_bytes
    count = {"n": 0}

    def failing(self, data):
        count["n"] += 1
        if count["n"] == 2:
            raise OSError(28, "No space left on device")
        return real(self, data)

    monkeypatch.setattr(Path, "write_bytes", failing)
    with pytest.raises(OSError):
        write_tree(existing, {"design.json": b"{2}\n", "c/a.c": b"newer\n", "c/b.c": b"b\n"})
    monkeypatch.undo()
    assert snapshot(existing) == before
    assert [p.name for p in existing.parent.iterdir()] == ["pendulum"]


def test_refuses_paths_outside(existing):
    with pytest.raises(InputError, match="outside the output directory"):
        write_tree(existing, {"../evil": b"x"})


def test_sigint_leaves_no_half_written_directory(existing):
    before = snapshot(existing)
    # the child restores Python's Ctrl-C handler: started from a background job (a CI runner
    # launched with `&`), it inherits SIGINT ignored and would never see the interrupt
    script = textwrap.dedent(f"""
        import signal
        import time
        from pathlib import Path
        from ismpc_gen.output import write_tree
        signal.signal(signal.SIGINT, signal.default_int_handler)
        real = Path.write_bytes
        def slow(self, data):
            print("writing", flush=True)
            time.sleep(0.5)
            return real(self, data)
        Path.write_bytes = slow
        write_tree(Path({str(existing)!r}), {{f"c/f{{i}}.c": b"new" for i in range(40)}})
    """)
    proc = subprocess.Popen([sys.executable, "-c", script], stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, cwd=Path(__file__).parent.parent)
    proc.stdout.readline()
    time.sleep(0.3)
    proc.send_signal(signal.SIGINT)
    proc.wait(timeout=30)
    assert proc.returncode != 0
    assert snapshot(existing) == before
    assert [p.name for p in existing.parent.iterdir()] == ["pendulum"]
    assert os.path.isdir(existing)


def test_a_partial_write_keeps_managed_directories_it_does_not_cover(existing):
    """`ismpc-gen report` writes report.md and plots/: the rendered c/ must survive."""
    write_tree(existing, {"report.md": b"r\n", "plots/a.png": b"png"})
    snap = snapshot(existing)
    assert snap["c/a.c"] == b"old\n" and snap["c/stale.c"] == b"x\n"
    write_tree(existing, {"plots/b.png": b"png2"})
    assert "plots/a.png" not in snapshot(existing), "stale plots of a covered dir go"
    assert "c/a.c" in snapshot(existing)
