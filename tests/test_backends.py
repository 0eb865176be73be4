"""The backend registry: everything that lists backends derives from it (issue 14)."""

from __future__ import annotations

import ast
import shutil
from dataclasses import dataclass
from pathlib import Path

import pytest

from ismpc_gen import output, render, report, spec, verify
from ismpc_gen.backends import registry
from ismpc_gen.backends.base import Backend, Check, OutputFile, symbol_prefix
from ismpc_gen.backends.c.printer import CPrinter
from ismpc_gen.backends.python.printer import PythonPrinter
from ismpc_gen.errors import SpecError

ROOT = Path(__file__).resolve().parent.parent
OWNED = ["ismpc_gen/render.py", "ismpc_gen/output.py", "ismpc_gen/verify.py",
         "ismpc_gen/bench/codegen.py", "ismpc_gen/bench/render.py",
         *sorted(str(p.relative_to(ROOT)) for p in (ROOT / "ismpc_gen" / "backends").rglob("*.py"))]


@dataclass(frozen=True)
class DummyBackend(Backend):
    """A tiny backend: one text file listing the constants, in its own folder."""

    name: str = "dummy"
    label: str = "Dummy"
    template_folder: str = "dummy"
    files: tuple[OutputFile, ...] = (OutputFile("consts.txt.j2", "dummy/{prefix}.dmy",
                                                states_precision=False),)
    code_suffixes: tuple[str, ...] = (".dmy",)
    keywords: frozenset[str] = frozenset({"dummykw"})

    def printer(self, precision):
        return PythonPrinter()


@pytest.fixture
def with_dummy(tmp_path, monkeypatch):
    """Register :class:`DummyBackend` (one registry line) with its templates/dummy/ folder."""
    templates = tmp_path / "templates"
    shutil.copytree(render.TEMPLATE_DIR, templates)
    (templates / "dummy").mkdir()
    (templates / "dummy" / "consts.txt.j2").write_text(
        "{% for line in preamble %}# {{ line }}\n{% endfor %}"
        "{{ prefix }} delta={{ delta }}\n", encoding="ascii")
    monkeypatch.setattr(render, "TEMPLATE_DIR", templates)
    monkeypatch.setattr(registry, "BACKENDS", (*registry.BACKENDS, DummyBackend()))


def test_a_registered_backend_is_picked_up_everywhere(with_dummy, pendulum_design, tmp_path):
    files = render.render(pendulum_design)
    rel = f"dummy/{symbol_prefix('pendulum')}.dmy"
    assert rel in files and b"pendulum_ismpc delta=" in files[rel]
    assert "dummy" in output.MANAGED_DIRS
    assert ".dmy" in report.CODE_SUFFIXES
    root = tmp_path / "out"
    output.write_tree(root, files)
    assert any(p == rel for p, _, _ in report.code_files(root))
    # a stale file in the backend's folder is removed on re-render, and check sees it
    (root / "dummy" / "stale.dmy").write_text("x", encoding="ascii")
    assert any("stale.dmy" in chunk for chunk in render.check(root))
    output.write_tree(root, files)
    assert not (root / "dummy" / "stale.dmy").exists()
    assert render.check(root) == []
    with pytest.raises(SpecError, match="C or Python or Dummy keyword"):
        spec._Validator.check_name(None, "dummykw", "states")   # the method reads no state


def test_registry_lists_every_backend_once():
    names = [b.name for b in registry.backends()]
    assert names == ["c", "python"] and len(set(names)) == len(names)
    assert output.MANAGED_DIRS == ("c", "vectors", "python", "plots")
    assert tuple(report.CODE_SUFFIXES) == (".c", ".h", ".py")
    assert tuple(verify.TARGETS) == ("host", "cortex-m4")
    assert registry.languages() == "C or Python"


def test_every_check_is_an_object_with_known_tools():
    for target in registry.targets():
        checks = target.checks()
        assert checks and all(isinstance(c, Check) for c in checks)
        for c in checks:
            assert set(c.tools) <= set(verify.APT_PACKAGES), (target.name, c.name)
    assert len(registry.target("host").checks()) == 20
    assert len(registry.target("cortex-m4").checks()) == 7


@pytest.mark.parametrize("value", [0.0, -0.0, 1.0, 0.1, -2.5e-300, 1e300, 3.0, 12345678.0,
                                   2.0 ** -1074, 1.7976931348623157e308])
def test_python_printer_prints_like_the_c_double_printer(value):
    assert PythonPrinter().lit(value) == CPrinter("double").lit(value)


def _functions(path: str):
    tree = ast.parse((ROOT / path).read_text(encoding="utf-8"))
    return [n for n in ast.walk(tree) if isinstance(n, (ast.FunctionDef, ast.AsyncFunctionDef))]


@pytest.mark.parametrize("path", OWNED)
def test_no_function_is_longer_than_100_lines(path):
    long = [(f.name, f.end_lineno - f.lineno + 1) for f in _functions(path)
            if f.end_lineno - f.lineno + 1 > 100]
    assert not long


@pytest.mark.parametrize("path", ["ismpc_gen/render.py", "ismpc_gen/verify.py",
                                  *[p for p in OWNED if "/backends/" in p]])
def test_render_verify_and_backends_read_only_the_design_record(path):
    tree = ast.parse((ROOT / path).read_text(encoding="utf-8"))
    mods = {n.module or "" for n in ast.walk(tree) if isinstance(n, ast.ImportFrom)}
    mods |= {a.name for n in ast.walk(tree) if isinstance(n, ast.Import) for a in n.names}
    for n in ast.walk(tree):
        if isinstance(n, ast.ImportFrom):
            mods |= {a.name for a in n.names}
    banned = {"synthesis", "bounds", "cvxpy", "casadi", "cli", "certify", "design_mod_synth"}
    assert not {m.rsplit(".", 1)[-1] for m in mods} & banned
