"""The design.json half of the bad-input corpus: `render`, `check` and `certify` refuse a file
that is truncated, of another schema, edited by hand, or whose certificate no longer holds —
exit 2, one line naming what is wrong, nothing written."""

from __future__ import annotations

import copy
import json
import os
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).parent.parent
DESIGN = ROOT / "generated" / "pendulum" / "design.json"


def run(*args, cwd):
    env = dict(os.environ, PYTHONPATH=str(ROOT))
    return subprocess.run([sys.executable, "-m", "ismpc_gen.cli", *args], capture_output=True,
                          text=True, cwd=cwd, env=env, timeout=300)


def edited(path: str, fn):
    tree = json.loads(DESIGN.read_text())
    tree = copy.deepcopy(tree)
    node = tree
    for k in path.split("/")[:-1]:
        node = node[int(k)] if isinstance(node, list) else node[k]
    last = path.split("/")[-1]
    key = int(last) if isinstance(node, list) else last
    node[key] = fn(node[key])
    return json.dumps(tree, sort_keys=True, indent=1) + "\n"


CASES = {
    # name: (file text, expected message)
    "truncated": (DESIGN.read_text()[: len(DESIGN.read_text()) // 2],
                  r"design.json: design.json is not valid JSON"),
    "empty": ("", r"is not valid JSON"),
    "not_an_object": ("[1, 2, 3]\n", r"top level must be a JSON object"),
    "other_schema": (edited("schema", lambda v: "ismpc-gen/design/2"),
                     r"schema is 'ismpc-gen/design/2', this tool reads 'ismpc-gen/design/1'"),
    "missing_gains": (edited("gains", lambda v: {k: v[k] for k in v if k != "S"}),
                      r"missing key 'gains.S'"),
    "wrong_shape": (edited("gains/K/0", lambda v: [v[0][:2]]),
                    r"gains.K\[0\] has shape \(1, 2\), expected \(1, 3\)"),
    "string_number": (edited("gains/gamma", lambda v: "1.0"),
                      r"gains.gamma must be a finite number"),
    "reversed_region": (edited("region/lower", lambda v: [-x for x in v]),
                        r"region.lower must be below region.upper"),
    "hand_edited_gain": (edited("gains/K/2", lambda v: [[v[0][0] * 1.5] + v[0][1:]]),
                         r"certificate does not hold: lemma1"),
    "hand_edited_surface": (edited("gains/S", lambda v: [[-v[0][0]] + v[0][1:]]),
                            r"certificate does not hold: theorem2"),
    "broken_lyapunov": (edited("certificate/theorem2/P/0/0", lambda v: -abs(v)),
                        r"certificate does not hold: theorem2"),
    "broken_multiplier": (edited("certificate/lemma1/lambda/0", lambda v: -1.0),
                          r"certificate does not hold: lemma1"),
}


@pytest.mark.slow
@pytest.mark.parametrize("name", sorted(CASES))
@pytest.mark.parametrize("command", ["certify", "render", "check"])
def test_bad_design_json(name, command, tmp_path):
    text, expect = CASES[name]
    d = tmp_path / "pendulum"
    d.mkdir()
    (d / "design.json").write_text(text)
    args = {"certify": ["certify", str(d / "design.json")],
            "render": ["render", str(d / "design.json"), "-o", str(tmp_path / "out")],
            "check": ["check", str(d)]}[command]
    r = run(*args, cwd=tmp_path)
    assert r.returncode == 2, (r.stdout, r.stderr)
    assert "Traceback" not in r.stderr
    import re

    err_lines = [ln for ln in r.stderr.splitlines() if ln.startswith("ismpc-gen:")]
    assert len(err_lines) == 1, r.stderr
    assert re.search(expect, err_lines[0]), err_lines[0]
    assert not (tmp_path / "out").exists(), "nothing written"
    assert sorted(p.name for p in d.iterdir()) == ["design.json"]


@pytest.mark.slow
def test_committed_design_passes_all_three(tmp_path):
    for args in (["certify", str(DESIGN)], ["render", str(DESIGN), "-o", str(tmp_path / "o")],
                 ["check", str(DESIGN.parent)]):
        r = run(*args, cwd=tmp_path)
        assert r.returncode == 0, (args, r.stderr)
