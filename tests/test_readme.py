"""The README is the front page and docs/ the reference: its quick start and apt line are what CI
runs, its links resolve, and the reference names what the code accepts."""

from __future__ import annotations

import re
from pathlib import Path

import pytest

try:
    import tomllib
except ModuleNotFoundError:  # Python 3.10
    import tomli as tomllib

ROOT = Path(__file__).resolve().parent.parent
README = (ROOT / "README.md").read_text(encoding="utf-8")
DOCS = sorted((ROOT / "docs").glob("*.md"))
#: Every page a reader reaches from the README (the README, docs/, the changelog, bench.md).
PAGES = [ROOT / "README.md", *DOCS, ROOT / "CHANGELOG.md", ROOT / "bench.md"]


def _text(path: Path) -> str:
    return path.read_text(encoding="utf-8")


def _apt_line() -> set[str]:
    m = re.search(r"^apt-get install (.*?)```", README, flags=re.S | re.M)
    assert m, "the README names its apt packages in an `apt-get install` block"
    return set(m.group(1).replace("\\", " ").split())


def _slug(heading: str) -> str:
    """GitHub's anchor of a Markdown heading."""
    s = heading.strip().lower().replace("`", "")
    s = re.sub(r"[^\w\- ]", "", s)
    return s.replace(" ", "-")


def _anchors(path: Path) -> set[str]:
    text = re.sub(r"```.*?```", "", _text(path), flags=re.S)
    return {_slug(h) for h in re.findall(r"^#{1,6} (.+)$", text, flags=re.M)}


def _links(path: Path) -> list[str]:
    text = re.sub(r"```.*?```", "", _text(path), flags=re.S)
    return re.findall(r"\]\(([^)\s]+)\)", text)


# ----------------------------------------------------------------------------- what CI runs

def test_quick_start_is_two_commands_and_makes_a_venv():
    m = re.search(r"<!-- quick-start.*?```sh\n(.*?)```\n<!-- /quick-start -->", README, re.S)
    assert m, "quick-start block between its markers"
    lines = [ln for ln in m.group(1).splitlines() if ln.strip()]
    assert len(lines) == 2
    assert lines[0].startswith("python3 -m venv .venv && . .venv/bin/activate")
    assert "ismpc-gen design pendulum" in lines[0]
    assert lines[1].endswith("&& python -m pytest"), "the test command is the plain quick run"


def test_ci_runs_the_quick_start_and_the_readme_apt_line():
    ci = (ROOT / ".ci" / "run").read_text()
    assert "quick-start" in ci and 'bash -euo pipefail -c "$quick"' in ci
    assert "sed -n '/^apt-get install /" in ci, "CI installs the README's own package list"


def test_ci_runs_the_slow_tests_after_the_quick_run():
    """The quick start's `python -m pytest` deselects the slow tests; CI runs them once after it,
    so every test runs in CI exactly once."""
    ci = (ROOT / ".ci" / "run").read_text()
    quick = ci.index('bash -euo pipefail -c "$quick"')
    runs = [m.start() for m in re.finditer(r"^\s*python -m pytest\b.*$", ci, flags=re.M)]
    lines = [ci[i:ci.index("\n", i)].strip() for i in runs]
    assert lines == ["python -m pytest -m slow"], lines
    assert runs[0] > quick


def test_readme_documents_the_test_selection(request):
    assert "python -m pytest -m slow" in README and "python -m pytest --slow" in README
    assert request.config.getoption("--slow") in (True, False), "conftest defines --slow"
    pyproject = tomllib.loads(_text(ROOT / "pyproject.toml"))
    markers = pyproject["tool"]["pytest"]["ini_options"]["markers"]
    assert any(m.startswith("slow:") for m in markers)


def test_apt_line_names_every_tool_the_checks_use():
    from ismpc_gen import verify

    pkgs = _apt_line()
    needed = set(verify.APT_PACKAGES.values()) - {"binutils-arm-none-eabi"}  # a dependency
    assert needed <= pkgs, needed - pkgs
    assert "libclang-rt-dev" in pkgs, "the sanitizer steps need clang's runtime"


# ----------------------------------------------------------------------------- the front page

def test_readme_is_a_front_page():
    n = len(README.splitlines())
    assert n <= 250, f"README.md has {n} lines; the reference belongs in docs/"


def test_readme_links_every_docs_page():
    linked = {link.split("#")[0] for link in _links(ROOT / "README.md")}
    missing = {f"docs/{p.name}" for p in DOCS} - linked
    assert not missing, f"README.md does not link {sorted(missing)}"
    assert {"CHANGELOG.md", "bench.md"} <= linked


@pytest.mark.parametrize("page", PAGES, ids=lambda p: str(p.relative_to(ROOT)))
def test_every_relative_link_resolves(page):
    """Every relative link (and its #anchor, for a Markdown target) points at a file of the clone,
    never outside it."""
    for link in _links(page):
        if re.match(r"[a-z]+:", link):
            continue
        target, _, anchor = link.partition("#")
        path = (page.parent / target).resolve() if target else page
        assert path.is_relative_to(ROOT), f"{page.name}: {link} points outside the clone"
        assert path.exists(), f"{page.name}: {link} does not exist"
        if anchor and path.suffix == ".md":
            assert anchor in _anchors(path), f"{page.name}: no heading #{anchor} in {target}"


@pytest.mark.parametrize("page", PAGES, ids=lambda p: str(p.relative_to(ROOT)))
def test_docs_do_not_point_outside_the_clone(page):
    text = _text(page)
    assert "shared/" not in text and "FACTS.md" not in text


def test_section_names_the_code_cites_are_headings():
    """Code comments cite "Design search", "Region search", "Region fallback" and "Reproducing
    the paper"; the README says where those headings are."""
    search = {h.split(" (")[0] for h in
              re.findall(r"^#+ (.+)$", _text(ROOT / "docs" / "design-search.md"), flags=re.M)}
    assert {"Design search", "Region search", "Region fallback"} <= search
    assert re.search(r"^# Reproducing the paper$", _text(ROOT / "docs" / "paper.md"), re.M)


def test_the_corpus_table_lives_once_in_bench_md():
    header = re.compile(r"^\| plant \| designed \|", flags=re.M)
    assert len(header.findall(_text(ROOT / "bench.md"))) == 1
    for page in PAGES:
        if page.name != "bench.md":
            assert not header.search(_text(page)), f"{page.name} copies the corpus table"


def test_sdist_ships_the_docs_the_readme_links():
    sdist = tomllib.loads(_text(ROOT / "pyproject.toml"))["tool"]["hatch"]["build"]["targets"][
        "sdist"]["include"]
    assert {"docs", "CHANGELOG.md", "README.md"} <= set(sdist)


# ----------------------------------------------------------------------------- spec examples

def _toml_blocks(page: Path) -> list[str]:
    return re.findall(r"^```toml\n(.*?)^```", _text(page), flags=re.S | re.M)


def test_every_spec_example_parses():
    from ismpc_gen import spec

    blocks = [(p.name, b) for p in PAGES for b in _toml_blocks(p)]
    assert {name for name, _ in blocks} >= {"README.md", "spec.md"}
    for name, block in blocks:
        spec.parse_spec(block, origin=name)


def test_readme_spec_is_the_builtin_pendulum():
    """The README's spec is the one the quick start designs, key for key."""
    from ismpc_gen import spec

    block, physical = _toml_blocks(ROOT / "README.md")
    ours, builtin = spec.parse_spec(block), spec.load_spec("pendulum")
    for field in ("name", "states", "inputs", "parameters", "dynamics_text", "lower", "upper",
                  "theta", "breakpoints", "operating_points", "design", "units"):
        assert getattr(ours, field) == getattr(builtin, field), field
    # the physical-coordinates example is the tested spec (tests/test_equilibrium.py)
    ours = spec.parse_spec(physical)
    theirs = spec.load_spec(str(ROOT / "tests" / "specs" / "tank_physical.toml"))
    for field in ("name", "states", "inputs", "parameters", "dynamics_text", "lower", "upper",
                  "theta", "breakpoints", "units"):
        assert getattr(ours, field) == getattr(theirs, field), field


def _documented_keys(table: str) -> set[str]:
    rows = re.findall(r"^\| ((?:`[a-z_0-9]+`(?:, )?)+) \|", table, flags=re.M)
    return {k for row in rows for k in re.findall(r"`([a-z_0-9]+)`", row)}


def _section(text: str, heading: str) -> str:
    start = text.index(heading)
    nxt = re.search(r"^#{1,3} ", text[start + len(heading):], flags=re.M)
    return text[start:start + len(heading) + (nxt.start() if nxt else len(text))]


def test_every_spec_key_is_documented():
    """docs/spec.md has a row for every key the spec validator accepts: the top-level keys,
    [partition]'s, and every [design] key with its default (ismpc_gen/spec/keys.py's key sets)."""
    from ismpc_gen import spec

    doc = _text(ROOT / "docs" / "spec.md")
    top = _documented_keys(_section(doc, "## Every top-level key"))
    assert set(spec.TOP_KEYS) <= top, sorted(set(spec.TOP_KEYS) - top)
    part = _documented_keys(_section(doc, "### `[partition]`"))
    assert set(spec.PARTITION_KEYS) <= part, sorted(set(spec.PARTITION_KEYS) - part)
    table = _section(doc, "## Every `[design]` key")
    design = _documented_keys(table)
    missing = set(spec.DESIGN_KEYS) - design
    assert not missing, f"docs/spec.md's [design] table lacks {sorted(missing)}"
    unknown = design - set(spec.DESIGN_KEYS)
    assert not unknown, f"docs/spec.md documents [design] keys the spec refuses: {unknown}"
    for row in re.findall(r"^\| `.*$", table, flags=re.M):
        assert len(row.split(" | ")) >= 4, f"a [design] row without default and meaning: {row}"
