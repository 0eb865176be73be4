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
        spec.Validator.check_name(None, "dummykw", "states")   # the method reads no state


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


def test_the_registry_is_the_one_source_of_the_precisions(with_dummy):
    """``--precision`` (render, design) and ``render.PRECISIONS`` are the backends' precisions;
    a backend declaring one more is picked up by both."""
    from ismpc_gen import cli

    assert registry.precisions() == ("double", "single") == tuple(render.PRECISIONS)

    def choices():
        sub = next(a for a in cli.build_parser()._actions if a.dest == "command").choices
        return {name: next(a for a in sub[name]._actions if a.dest == "precision")
                for name in ("render", "design")}

    for action in choices().values():
        assert tuple(action.choices) == registry.precisions() and action.default == "double"
    extra = DummyBackend(name="half", precisions=("double", "half"))
    registry.BACKENDS = (*registry.BACKENDS, extra)        # undone by the fixture
    assert tuple(render.PRECISIONS) == ("double", "single", "half")
    assert all("half" in a.choices for a in choices().values())


def test_the_c_backend_states_the_rendered_precision(tmp_path, pendulum_design):
    for precision in registry.precisions():
        root = tmp_path / precision
        output.write_tree(root, render.render(pendulum_design, precision=precision))
        assert render.rendered_precision(root, "pendulum") == precision
    assert render.rendered_precision(tmp_path / "nothing", "pendulum") == "double"


def test_the_misra_table_and_its_reader_agree(pendulum_design):
    """The header prints :func:`misra.deviation_table`; :func:`misra.misra_deviations` reads
    the same rules and counts back; verify re-exports the reader and the parser."""
    from ismpc_gen.backends.c import misra

    files = render.render(pendulum_design)
    header = files[f"c/{symbol_prefix('pendulum')}.h"].decode("ascii")
    declared = misra.misra_deviations(header)
    assert list(declared) == list(misra.MISRA_DEVIATIONS)
    assert all(count > 0 for count in declared.values())
    for name in ("misra_deviations", "misra_findings", "misra_verdict", "MISRA_CPPCHECK"):
        assert getattr(verify, name) is getattr(misra, name)


def test_verify_is_a_runner_that_knows_no_language():
    """The runner's own code (every function and class of verify.py but the re-exported
    ``fastmath_rounding``) uses no name it imports from a backend's package: file names,
    renderings, flags and figures are the target's (``Target.rendering``, ``summary``)."""
    tree = ast.parse((ROOT / "ismpc_gen" / "verify.py").read_text(encoding="utf-8"))
    from_c = {a.asname or a.name for n in tree.body if isinstance(n, ast.ImportFrom)
              and (n.module or "").startswith("backends.c") for a in n.names}
    assert {"Rendering", "header_precision", "STRICT_C"} <= from_c
    used = {}
    for node in tree.body:
        if isinstance(node, (ast.FunctionDef, ast.ClassDef)) and node.name != "fastmath_rounding":
            names = {n.id for n in ast.walk(node) if isinstance(n, ast.Name)}
            if names & from_c:
                used[node.name] = sorted(names & from_c)
    assert used == {"VerifyReport": ["StackUse"]}, used       # the figures' record type only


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
