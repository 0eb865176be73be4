"""Reproducible numerics: the pinned BLAS kernels (``ismpc_gen.numerics``) and the pinned
package versions (``constraints.txt``) that the committed designs under ``generated/`` were made
with."""

from __future__ import annotations

import json
import os
import re
import subprocess
import sys
from pathlib import Path

import pytest

from ismpc_gen import numerics

ROOT = Path(__file__).resolve().parent.parent
DESIGNS = sorted((ROOT / "generated").glob("*/design.json"))


def _canonical(name: str) -> str:
    """PEP 503 name normalisation (``Jinja2`` = ``jinja2``, ``python_flint`` = ``python-flint``)."""
    return re.sub(r"[-_.]+", "-", name).lower()


def _constraints() -> dict[str, str]:
    pins = {}
    for raw in (ROOT / "constraints.txt").read_text(encoding="utf-8").splitlines():
        line = raw.split("#", 1)[0].strip()
        if not line:
            continue
        got = re.fullmatch(r"([A-Za-z0-9][A-Za-z0-9._-]*)\s*==\s*([^\s;]+)", line)
        assert got, f"constraints.txt: not of the form name==version: {raw!r}"
        name = _canonical(got[1])
        assert name not in pins, f"constraints.txt names {name} twice"
        pins[name] = got[2]
    return pins


def test_constraints_pin_numpy_and_scipy():
    """The two wheels that bundle OpenBLAS, whatever the designs' provenance lists."""
    pins = _constraints()
    assert {"numpy", "scipy"} <= set(pins)


@pytest.mark.parametrize("path", DESIGNS, ids=[p.parent.name for p in DESIGNS])
def test_committed_design_versions_are_the_pinned_ones(path):
    versions = json.loads(path.read_text(encoding="utf-8"))["provenance"]["versions"]
    assert versions, f"{path}: provenance.versions is empty"
    pins = _constraints()
    unpinned = sorted(k for k in versions if _canonical(k) not in pins)
    assert not unpinned, f"{path} was made with {unpinned}, which constraints.txt does not pin"
    differ = {k: (v, pins[_canonical(k)]) for k, v in versions.items()
              if v != pins[_canonical(k)]}
    assert not differ, (f"{path.parent.name}: made with (provenance, constraints.txt) "
                        f"{differ}: regenerate it or update constraints.txt")


def test_there_are_committed_designs():
    assert DESIGNS


# ----------------------------------------------------------------------------- the pin

def _python(code: str, **env) -> subprocess.CompletedProcess:
    full = {k: v for k, v in os.environ.items()
            if k not in ("OPENBLAS_CORETYPE", "OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS",
                         numerics.ENV_OPT_OUT)}
    full.update(env)
    return subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                          env=full, timeout=120, check=True)


def test_import_pins_before_numpy_and_prints_nothing():
    env, why = numerics.settings()
    code = ("import os, sys, ismpc_gen\n"
            "from ismpc_gen import numerics as n\n"
            "assert 'numpy' not in sys.modules\n"
            f"keys = {sorted(env)!r}\n"
            "sys.stderr.write(repr((n.pinned(), n.explanation(), "
            "{k: os.environ.get(k) for k in keys})))\n")
    res = _python(code)
    assert res.stdout == ""
    pinned, text, got = eval(res.stderr)  # noqa: S307 - our own repr
    assert got == env
    assert pinned is (why is None)
    assert (text == "") is pinned


def test_numpy_first_cannot_pin_and_says_why():
    res = _python("import numpy, ismpc_gen, sys\n"
                  "from ismpc_gen import numerics as n\n"
                  "sys.stderr.write(repr((n.pinned(), n.explanation())))\n")
    assert res.stdout == ""
    pinned, text = eval(res.stderr)  # noqa: S307
    assert not pinned
    assert "\n" not in text and "NumPy was imported before ismpc_gen" in text


def test_opt_out_touches_nothing():
    res = _python("import os, sys, ismpc_gen\n"
                  "from ismpc_gen import numerics as n\n"
                  "sys.stderr.write(repr((n.pinned(), os.environ.get('OPENBLAS_CORETYPE'))))\n",
                  **{numerics.ENV_OPT_OUT: "1"})
    assert eval(res.stderr) == (False, None)  # noqa: S307


def test_this_test_process_is_pinned():
    """conftest imports ismpc_gen before NumPy, so the tests run on the pinned numerics."""
    env, why = numerics.settings()
    if why is not None or os.environ.get(numerics.ENV_OPT_OUT, "") not in ("", "0"):
        pytest.skip(why or f"{numerics.ENV_OPT_OUT} is set")
    assert numerics.pinned(), numerics.explanation()
    assert all(os.environ.get(k) == v for k, v in env.items())
