"""The import graph of ``ismpc_gen``: which stage may import which.

Imports are read with :mod:`ast` from every module under ``ismpc_gen/`` (a module may be a file
``ismpc_gen/x.py`` or a package ``ismpc_gen/x/`` with submodules: both are the component
``x``), function-level (lazy) imports included. The pipeline is

    spec -> model -> bounds -> synthesis -> design -> simulate -> render -> verify

and no stage imports a later one. Every component is ranked (:data:`LAYERS`, ``backends``
included): an import, at module level or inside a function, goes to the same layer or a lower
one, and no components import each other in a cycle. ``backends`` (the code-generation
plug-ins: the registry read by spec, render, output, report, verify and the CLI, their C
toolchain and checks) sits just above the leaves: it imports no stage; ``verify`` runs its
checks and lends them what needs a stage (rendering, the fast-math bound). Beside the
pipeline: the independent checker
(``certify``, ``prove``, ``verdict``) imports no solver and neither the bounds nor the
synthesis stage, not even through module-level imports of the modules it uses; the code side
(``render``, ``verify``) reads the design record only; nothing imports ``cli``; cvxpy is the
synthesis stage's and CasADi the bounds stage's and the simulator's (and the benchmark harness's).
"""

from __future__ import annotations

import ast
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).parent.parent
PKG = ROOT / "ismpc_gen"

PIPELINE = ("spec", "model", "bounds", "synthesis", "design", "simulate", "render", "verify")
ALIASES: dict[str, str] = {}              # a component that ranks as another stage
CHECKER = ("certify", "prove", "verdict")
SOLVERS = {"cvxpy", "casadi"}
CODE_SIDE = ("render", "backends", "verify")
CODE_SIDE_FORBIDDEN = {"synthesis", "bounds", "model", "region", "cvxpy", "casadi"}
#: Where each external heavy dependency may be imported (component names).
ALLOWED_USERS = {"cvxpy": {"synthesis", "region"}, "casadi": {"bounds", "simulate", "bench"}}


def _component(module: str) -> str:
    """``ismpc_gen.bounds.core`` -> ``bounds``; ``cvxpy.atoms`` -> ``cvxpy``; a name of the
    package root (``ismpc_gen.__version__``) -> ``ismpc_gen``."""
    parts = module.split(".")
    if parts[0] == "ismpc_gen":
        if len(parts) == 1:
            return "ismpc_gen"
        top = PKG / parts[1]
        return parts[1] if top.is_dir() or top.with_suffix(".py").is_file() else "ismpc_gen"
    return parts[0]


def _module_name(path: Path) -> str:
    rel = path.relative_to(ROOT).with_suffix("")
    parts = list(rel.parts)
    if parts[-1] == "__init__":
        parts = parts[:-1]
    return ".".join(parts)


def _imports(path: Path) -> list[tuple[str, bool]]:
    """``(absolute module, at module level)`` for every import statement of a file."""
    tree = ast.parse(path.read_text(encoding="utf-8"))
    name = _module_name(path)
    package = name if path.name == "__init__.py" else name.rsplit(".", 1)[0]
    top = set()
    for stmt in tree.body:                       # module level: not inside a def or class
        stack = [stmt]
        while stack:
            node = stack.pop()
            if isinstance(node, (ast.FunctionDef, ast.AsyncFunctionDef, ast.ClassDef)):
                continue
            top.add(id(node))
            stack.extend(ast.iter_child_nodes(node))
    out = []
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            mods = [a.name for a in node.names]
        elif isinstance(node, ast.ImportFrom):
            if node.level:
                base = package.split(".")
                base = base[:len(base) - (node.level - 1)]
                stem = ".".join(base + ([node.module] if node.module else []))
                mods = [stem] if node.module else [f"{stem}.{a.name}" for a in node.names]
            else:
                mods = [node.module]
        else:
            continue
        out += [(m, id(node) in top) for m in mods]
    return out


def _graph() -> dict[str, list[tuple[str, str, bool]]]:
    """component -> [(imported component, importing file, module level)]."""
    graph: dict[str, list[tuple[str, str, bool]]] = {}
    for path in sorted(PKG.rglob("*.py")):
        comp = _component(_module_name(path))
        rel = str(path.relative_to(ROOT))
        for mod, level in _imports(path):
            graph.setdefault(comp, []).append((_component(mod), rel, level))
    return graph


GRAPH = _graph()


def _edges(comp: str, *, module_level_only: bool = False) -> set[str]:
    return {dep for dep, _, top in GRAPH.get(comp, []) if top or not module_level_only} - {comp}


def _where(comp: str, dep: str) -> list[str]:
    return sorted({f for d, f, _ in GRAPH.get(comp, []) if d == dep})


def _closure(comp: str) -> set[str]:
    """Every component reached from ``comp`` by module-level imports (what ``import`` loads)."""
    seen, todo = set(), [comp]
    while todo:
        c = todo.pop()
        for dep in _edges(c, module_level_only=True):
            if dep not in seen:
                seen.add(dep)
                todo.append(dep)
    return seen


def _rank(comp: str) -> int | None:
    comp = ALIASES.get(comp, comp)
    return PIPELINE.index(comp) if comp in PIPELINE else None


def test_the_graph_is_read():
    assert {"spec", "model", "bounds", "synthesis", "design", "certify", "render"} <= set(GRAPH)
    assert "design" in _edges("render") and "bounds" in _edges("synthesis")
    assert "backends" in _edges("spec") and "__version__" not in GRAPH


# ----------------------------------------------------------------------------- the ranking

#: Every component of ``ismpc_gen``, lowest layer first. A component imports (at module level
#: or inside a function) only components of its own layer or a lower one, and the graph has no
#: cycle (:func:`test_no_import_cycle`), so this is a ranking of every module.
LAYERS: tuple[tuple[str, ...], ...] = (
    # leaves: no stage, no solver
    ("errors", "options", "progress", "numerics", "checks", "expr", "walker", "executor",
     "plots", "cells"),
    # the code-generation plug-ins (registry, printers, the C toolchain and checks)
    ("backends",),
    ("spec", "equilibrium"),                    # equilibrium: the spec's units and shift
    ("model", "bounds"),
    # the design record and the independent checker; the record's derived part
    ("design", "spec_text", "certify", "prove", "verdict", "reference", "implemented",
     "derived", "interop"),
    # the design stage's assembly of a record, and the switching terms chosen on it: below
    # synthesis, whose search tunes gamma and delta on the record it will store
    ("assemble", "switching"),
    ("synthesis", "region"),
    # the pipeline driver: chains the stages above (the refinement and the fallback included)
    ("pipeline",),
    ("simulate", "batchsim", "montecarlo", "render", "report", "verify", "output"),
    # the drivers: the API, the benchmark harness, the CLI
    ("api", "bench", "cli"),
)
#: The package root is not ranked: Python loads it before any of its modules, and it is the
#: API's facade (lazy ``load_spec``/``load_design``, ``ismpc_gen.design(...)``'s call hook).
ROOT_COMPONENT = "ismpc_gen"
LAYER = {c: i for i, layer in enumerate(LAYERS) for c in layer}
INTERNAL = sorted(c for c in GRAPH if c != ROOT_COMPONENT) + sorted(
    {p.name if p.is_dir() else p.stem for p in PKG.iterdir()
     if (p.is_dir() and (p / "__init__.py").is_file()) or (p.suffix == ".py"
                                                          and p.name != "__init__.py")}
    - set(GRAPH))


def _internal_edges(comp: str) -> set[str]:
    """The components of ``ismpc_gen`` that ``comp`` imports, function-level imports counted."""
    return {d for d in _edges(comp) if d in LAYER or d == ROOT_COMPONENT}


def test_every_module_is_ranked():
    """Each top-level module and package of ``ismpc_gen`` (``backends`` too) is in exactly
    one layer, and the layers name nothing else."""
    ranked = [c for layer in LAYERS for c in layer]
    assert len(ranked) == len(set(ranked)), sorted(c for c in ranked if ranked.count(c) > 1)
    assert set(INTERNAL) == set(ranked), {"unranked": sorted(set(INTERNAL) - set(ranked)),
                                          "not a module": sorted(set(ranked) - set(INTERNAL))}
    assert "backends" in LAYER and "synthesis" in LAYER


def test_every_file_belongs_to_a_ranked_component():
    """Each ``.py`` file under ``ismpc_gen/`` (submodules of packages such as
    ``backends/c/misra.py`` included) ranks through its top-level component."""
    unranked = sorted(str(p.relative_to(PKG)) for p in PKG.rglob("*.py")
                      if p != PKG / "__init__.py"
                      and _component(_module_name(p)) not in LAYER)
    assert not unranked, unranked
    assert _component(_module_name(PKG / "backends" / "c" / "misra.py")) == "backends"


def test_no_module_imports_a_higher_layer():
    bad = {}
    for comp in INTERNAL:
        up = {d for d in _internal_edges(comp) - {ROOT_COMPONENT} if LAYER[d] > LAYER[comp]}
        if up:
            bad[comp] = {d: _where(comp, d) for d in sorted(up)}
    assert not bad, bad


def _cycles(graph: dict[str, set[str]]) -> list[list[str]]:
    """The strongly connected components of more than one node (Tarjan)."""
    index: dict[str, int] = {}
    low: dict[str, int] = {}
    stack: list[str] = []
    on: set[str] = set()
    out: list[list[str]] = []

    def visit(v: str) -> None:
        index[v] = low[v] = len(index)
        stack.append(v)
        on.add(v)
        for w in sorted(graph.get(v, ())):
            if w not in index:
                visit(w)
                low[v] = min(low[v], low[w])
            elif w in on:
                low[v] = min(low[v], index[w])
        if low[v] == index[v]:
            scc = []
            while True:
                w = stack.pop()
                on.discard(w)
                scc.append(w)
                if w == v:
                    break
            if len(scc) > 1:
                out.append(sorted(scc))

    for v in sorted(graph):
        if v not in index:
            visit(v)
    return out


def test_the_cycle_finder_finds_cycles():
    assert _cycles({"a": {"b"}, "b": {"c"}, "c": {"a"}, "d": {"a"}}) == [["a", "b", "c"]]
    assert _cycles({"a": {"b"}, "b": set()}) == []


def test_no_import_cycle():
    """No two components import each other, directly or through others, counting
    function-level imports (the package root aside: see :data:`ROOT_COMPONENT`)."""
    graph = {c: _internal_edges(c) - {ROOT_COMPONENT} for c in INTERNAL}
    found = _cycles(graph)
    assert not found, [{a: {b: _where(a, b) for b in sorted(graph[a]) if b in scc}
                        for a in scc} for scc in found]


def test_the_package_root_only_hooks_the_api():
    """The root imports ``numerics`` at module level (to pin BLAS first) and, at call time
    only, the API and the design module it exposes."""
    eager = _edges(ROOT_COMPONENT, module_level_only=True) & set(LAYER)
    assert eager <= {"numerics"}, eager
    assert _internal_edges(ROOT_COMPONENT) - {ROOT_COMPONENT} <= {"numerics", "api", "design"}


def test_backends_import_no_stage():
    """The plug-ins are a leaf of the pipeline: nothing above the leaves, lazily or not."""
    leaves = set(LAYERS[0])
    assert _internal_edges("backends") <= leaves, {
        d: _where("backends", d) for d in _internal_edges("backends") - leaves}


@pytest.mark.parametrize("comp", CHECKER)
def test_the_checker_imports_no_solver_and_no_earlier_stage(comp):
    bad = _edges(comp) & ({"synthesis", "bounds", "region"} | SOLVERS)
    assert not bad, {d: _where(comp, d) for d in bad}
    reached = _closure(comp) & ({"synthesis", "bounds", "region", "model"} | SOLVERS)
    assert not reached, f"importing {comp} loads {sorted(reached)}"


def test_importing_the_checker_loads_no_stage_at_run_time():
    code = ("import sys; import ismpc_gen.certify, ismpc_gen.verdict, ismpc_gen.prove; "
            "bad = [m for m in sys.modules if m.split('.')[0] in ('cvxpy', 'casadi') or "
            "m.startswith(('ismpc_gen.synthesis', 'ismpc_gen.bounds', 'ismpc_gen.model', "
            "'ismpc_gen.region'))]; print(' '.join(bad))")
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                       cwd=ROOT, env={"PYTHONPATH": str(ROOT), "PATH": ""}, timeout=120)
    assert r.returncode == 0, r.stderr
    assert r.stdout.strip() == ""


@pytest.mark.parametrize("comp", CODE_SIDE)
def test_the_code_side_reads_the_design_record_only(comp):
    bad = _edges(comp) & CODE_SIDE_FORBIDDEN
    assert not bad, {d: _where(comp, d) for d in bad}


def test_nothing_imports_the_cli():
    users = sorted(c for c in GRAPH if c != "cli" and "cli" in _edges(c))
    assert not users, {c: _where(c, "cli") for c in users}


#: Who may import the API facade, lazily (inside a function) only: the package root's lazy
#: exports and its call hook of the design module (``ismpc_gen.design(spec)``).
API_USERS = {"ismpc_gen"}


def test_nothing_imports_the_api_but_its_lazy_hooks():
    """``api``, like ``cli``, may import every stage; no stage imports it, and the two hooks
    that expose it (``ismpc_gen.load_spec``, ``ismpc_gen.design(...)``) do so at call time."""
    users = sorted(c for c in GRAPH if c != "api" and "api" in _edges(c))
    assert set(users) <= API_USERS, {c: _where(c, "api") for c in users}
    eager = sorted(c for c in GRAPH if c != "api" and "api" in _edges(c, module_level_only=True))
    assert not eager, {c: _where(c, "api") for c in eager}
    assert "cli" not in _edges("api")


def test_bounds_does_not_import_synthesis():
    assert not _edges("bounds") & {"synthesis", "region"}, _where("bounds", "synthesis")


def test_no_stage_imports_a_later_stage():
    bad = {}
    for comp in GRAPH:
        r = _rank(comp)
        if r is None:
            continue
        later = {d for d in _edges(comp) if _rank(d) is not None and _rank(d) > r}
        if later:
            bad[comp] = {d: _where(comp, d) for d in later}
    assert not bad, bad


@pytest.mark.parametrize("lib", sorted(ALLOWED_USERS))
def test_solver_libraries_stay_in_their_stages(lib):
    users = {c for c in GRAPH if lib in _edges(c)}
    assert users <= ALLOWED_USERS[lib], {c: _where(c, lib) for c in users - ALLOWED_USERS[lib]}


def test_design_record_imports_no_stage_at_module_level():
    """certify walks the tree with design.lookup: design must stay light to import."""
    assert not _edges("design", module_level_only=True) & ({"bounds", "synthesis", "verdict"}
                                                           | SOLVERS)


def test_the_design_record_imports_no_stage_but_the_spec_lazily():
    """The record module reads the spec text a record carries (lazily); assembling a record
    from a synthesis is :mod:`ismpc_gen.assemble`'s, above the checker it needs."""
    assert _internal_edges("design") <= set(LAYERS[0]) | {"spec", ROOT_COMPONENT}
    assert "spec" not in _edges("design", module_level_only=True)
    assert {"derived", "verdict", "prove", "bounds"} <= _edges("assemble")


def test_options_is_a_leaf():
    assert not {d for d in _edges("options") if d in GRAPH}


# ----------------------------------------------------------------------------- one option table

def test_design_options_are_the_option_table():
    import dataclasses

    from ismpc_gen import options, spec

    fields = dataclasses.fields(spec.DesignOptions)
    assert [f.name for f in fields] == [o.name for o in options.OPTIONS]
    assert all(f.default == options.default(f.name) for f in fields)
    assert all(o.origin in (options.PAPER, options.EXTENSION) and o.meaning
               for o in options.OPTIONS)
    assert options.BOUNDS_MODES == (options.CERTIFIED, options.SAMPLED, options.EXPLICIT)


@pytest.mark.parametrize("name", ["eps_split", "sliding_form", "uncertain_rows", "coupling",
                                  "region"])
def test_spec_accepts_exactly_the_table_choices(name):
    from ismpc_gen import options
    from ismpc_gen.errors import SpecError
    from ismpc_gen.spec import parse_spec

    base = (ROOT / "ismpc_gen" / "examples" / "pendulum.toml").read_text()
    base = base.split("[design]")[0]
    for value in options.choices(name):
        s = parse_spec(base + f'\n[design]\n{name} = "{value}"\n')
        assert getattr(s.design, name) == value
    with pytest.raises(SpecError, match=f"design.{name}"):
        parse_spec(base + f'\n[design]\n{name} = "bogus"\n')


def test_cli_bounds_modes_are_the_table():
    from ismpc_gen import cli, options

    p = cli.build_parser()
    sub = next(a for a in p._actions if a.dest == "command").choices["bounds"]
    mode = next(a for a in sub._actions if a.dest == "mode")
    assert tuple(mode.choices) == options.BOUNDS_MODES


# ----------------------------------------------------------------------------- typed record

def test_typed_design_record_views():
    import json

    from ismpc_gen import design

    d = design.load(ROOT / "generated" / "pendulum")
    assert d.bounds.mode == d.data["bounds"]["mode"]
    assert d.bounds.eps("eps_f").upper == d.data["bounds"]["eps_f"]["upper"]
    cert = d.certificate
    assert cert.verdict.value == d.data["certificate"]["verdict"]["value"]
    assert cert.form == "paper" and cert.margin == d.data["certificate"]["margin"]
    assert d.invariant_set is cert.invariant_set and d.invariant_set.level > 0
    assert d.invariant_set.P.shape == (d.N, d.N)
    # the set's two per-variable lists: where it meets each axis, and its extent (a bound)
    import numpy as np

    whole = json.loads((ROOT / "generated" / "pendulum" / "design.json").read_text())
    raw = whole["certificate"]["invariant_set"]
    P, level = np.asarray(raw["P"]), raw["level"]
    raw["axis_intercepts"] = [float(v) for v in np.sqrt(level / np.diag(P))]
    raw["extent"] = [float(v) for v in np.sqrt(level * np.diag(np.linalg.inv(P)))]
    view = design.from_dict(whole).invariant_set
    assert view.axis_intercepts == tuple(raw["axis_intercepts"])
    assert view.extent == tuple(raw["extent"])
    assert all(a <= e for a, e in zip(view.axis_intercepts, view.extent))
    assert {c.part for c in cert.checks} == {"lemma1", "theorem2", "invariant_set"}
    assert d.provenance.options["bounds"] == "certified" and d.provenance.attempts
    assert d.slabs[0].error_ratio.upper is not None and d.slabs[0].eps is not None
    # the views are lenient: a record without certificate or provenance still loads
    tree = json.loads((ROOT / "generated" / "pendulum" / "design.json").read_text())
    del tree["certificate"], tree["provenance"]
    tree["bounds"] = {"mode": "explicit"}
    bare = design.from_dict(tree)
    assert bare.certificate is None and bare.invariant_set is None
    assert bare.provenance.attempts == () and bare.bounds.eps_f is None


def test_one_tree_accessor():
    from ismpc_gen import design

    tree = {"a": {"b": None, "c": 1}}
    assert design.lookup(tree, "a.c") == 1
    assert design.lookup_or(tree, "a.b", 5) == 5 and design.lookup_or(tree, "x.y", 6) == 6
    with pytest.raises(KeyError, match="a.c.d"):
        design.lookup(tree, "a.c.d")


# ----------------------------------------------------------------------------- function size

MODULES = sorted(str(p.relative_to(PKG)) for p in PKG.rglob("*.py"))


@pytest.mark.parametrize("name", MODULES)
def test_no_function_longer_than_100_lines(name):
    """The size rule: no function in ismpc_gen/ is longer than 100 lines (docstring included)."""
    tree = ast.parse((PKG / name).read_text(encoding="utf-8"))
    long = {n.name: n.end_lineno - n.lineno + 1 for n in ast.walk(tree)
            if isinstance(n, (ast.FunctionDef, ast.AsyncFunctionDef))
            and n.end_lineno - n.lineno + 1 > 100}
    assert not long, long


@pytest.mark.parametrize("name", MODULES)
def test_no_module_longer_than_800_lines(name):
    """The size rule for modules (issue 25): a module longer than 800 lines becomes a package
    of modules named after what they hold (cli/, spec/, simulate/, implemented/, ...)."""
    lines = (PKG / name).read_text(encoding="utf-8").count("\n")
    assert lines <= 800, f"{name}: {lines} lines"


def test_the_size_rule_sees_every_module():
    assert len(MODULES) > 40 and "bounds/stage.py" in MODULES and "backends/c/host.py" in MODULES


def test_the_backend_registry_loads_no_stage():
    """Reading the registry (spec does, for its keyword lists) loads no stage: a fresh
    interpreter imports ``ismpc_gen.backends.registry`` and lists what came with it."""
    code = ("import sys, ismpc_gen.backends.registry as r; r.keywords(); r.target_names(); "
            "print(' '.join(sorted(m for m in sys.modules if m.startswith('ismpc_gen.'))))")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                         cwd=ROOT, check=True).stdout.split()
    stages = {m.split(".")[1] for m in out} - {"backends"}
    assert not stages & (set(PIPELINE) | set(CHECKER) | {"cli", "region", "montecarlo"}), out
