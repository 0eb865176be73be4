"""The wheel ships the top-level templates and the built-in examples (installed in a clean venv)."""

from __future__ import annotations

import os
import subprocess
import sys
import venv
import zipfile
from pathlib import Path

import pytest

ROOT = Path(__file__).parent.parent


@pytest.fixture(scope="module")
def wheel(tmp_path_factory):
    out = tmp_path_factory.mktemp("dist")
    r = subprocess.run([sys.executable, "-m", "pip", "wheel", "--no-deps", "--no-build-isolation",
                        "-q", "-w", str(out), str(ROOT)], capture_output=True, text=True)
    if r.returncode != 0:  # no hatchling in this environment: build in isolation
        r = subprocess.run([sys.executable, "-m", "pip", "wheel", "--no-deps", "-q", "-w",
                            str(out), str(ROOT)], capture_output=True, text=True)
    assert r.returncode == 0, r.stderr
    (whl,) = out.glob("ismpc_gen-*.whl")
    return whl


def test_wheel_contents(wheel):
    names = zipfile.ZipFile(wheel).namelist()
    assert "ismpc_gen/examples/pendulum.toml" in names
    assert "ismpc_gen/examples/chua.toml" in names
    tmpl = [n for n in names if n.startswith("ismpc_gen/templates/")]
    src = [p for p in (ROOT / "templates").rglob("*") if p.is_file()]
    assert len(tmpl) == len(src) > 0, "every template file is shipped"


def test_installed_wheel_runs_from_anywhere(wheel, tmp_path):
    env_dir = tmp_path / "venv"
    venv.EnvBuilder(system_site_packages=True, with_pip=True).create(env_dir)
    py = env_dir / "bin" / "python"
    r = subprocess.run([str(py), "-m", "pip", "install", "-q", "--no-deps", str(wheel)],
                       capture_output=True, text=True)
    assert r.returncode == 0, r.stderr
    env = {k: v for k, v in os.environ.items() if k != "PYTHONPATH"}
    exe = env_dir / "bin" / "ismpc-gen"
    r = subprocess.run([str(exe), "examples"], capture_output=True, text=True, cwd=tmp_path,
                       env=env)
    assert r.returncode == 0, r.stderr
    assert str(env_dir) in r.stdout, "examples resolve inside the installed package"
    # the installed package renders a committed design byte-for-byte (templates are shipped)
    designs = sorted((ROOT / "generated").glob("*/design.json"))
    assert designs, "generated/ holds committed designs"
    d = designs[0].parent
    out = tmp_path / "render"
    r = subprocess.run([str(exe), "render", str(d / "design.json"), "-o", str(out), "-q"],
                       capture_output=True, text=True, cwd=tmp_path, env=env)
    assert r.returncode == 0, r.stderr
    for p in sorted(out.rglob("*")):
        if p.is_file():
            assert p.read_bytes() == (d / p.relative_to(out)).read_bytes(), p
