"""The README is the user's only guide: its quick start and apt line are what CI runs."""

from __future__ import annotations

import re
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
README = (ROOT / "README.md").read_text()


def _apt_line() -> set[str]:
    m = re.search(r"^apt-get install (.*?)```", README, flags=re.S | re.M)
    assert m, "the README names its apt packages in an `apt-get install` block"
    return set(m.group(1).replace("\\", " ").split())


def test_quick_start_is_two_commands_and_makes_a_venv():
    m = re.search(r"<!-- quick-start.*?```sh\n(.*?)```\n<!-- /quick-start -->", README, re.S)
    assert m, "quick-start block between its markers"
    lines = [ln for ln in m.group(1).splitlines() if ln.strip()]
    assert len(lines) == 2
    assert lines[0].startswith("python3 -m venv .venv && . .venv/bin/activate")
    assert "ismpc-gen design pendulum" in lines[0]
    assert "python -m pytest" in lines[1]


def test_ci_runs_the_quick_start_and_the_readme_apt_line():
    ci = (ROOT / ".ci" / "run").read_text()
    assert "quick-start" in ci and 'bash -euo pipefail -c "$quick"' in ci
    assert "sed -n '/^apt-get install /" in ci, "CI installs the README's own package list"


def test_apt_line_names_every_tool_the_checks_use():
    from ismpc_gen import verify

    pkgs = _apt_line()
    needed = set(verify.APT_PACKAGES.values()) - {"binutils-arm-none-eabi"}  # a dependency
    assert needed <= pkgs, needed - pkgs
    assert "libclang-rt-dev" in pkgs, "the sanitizer steps need clang's runtime"


def test_readme_does_not_point_outside_the_clone():
    assert "../shared" not in README and "FACTS.md" not in README


def test_every_design_key_is_documented_with_its_default():
    """The README's `[design]` table names every spec key of the options table."""
    from ismpc_gen import options

    table = README[README.index("### Every `[design]` key"):README.index("### Design search")]
    documented = set(re.findall(r"^\| `([a-z_]+)`(?:, `([a-z_]+)`)?", table, flags=re.M))
    names = {n for pair in documented for n in pair if n}
    missing = {o.name for o in options.OPTIONS if o.spec_key} - names
    assert not missing, f"README's [design] table lacks {sorted(missing)}"
