"""The wheel ships the top-level templates and the built-in examples (installed in a clean venv)."""

from __future__ import annotations

import os
import site
import subprocess
import sys
import sysconfig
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
    from ismpc_gen.spec import CORPUS
    assert "ismpc_gen/examples/corpus/duffing.toml" in names
    assert "ismpc_gen/examples/corpus/README.md" in names
    assert {f"ismpc_gen/examples/corpus/{c}.toml" for c in CORPUS} <= set(names)
    # every module of the package, those of its subpackages too (cli/, spec/, simulate/...)
    pkg = ROOT / "ismpc_gen"
    src_modules = {f"ismpc_gen/{p.relative_to(pkg).as_posix()}" for p in pkg.rglob("*.py")
                   if "__pycache__" not in p.parts}
    assert src_modules <= set(names), sorted(src_modules - set(names))
    assert {f"ismpc_gen/{p}/__init__.py" for p in ("cli", "spec", "simulate")} <= set(names)
    assert "ismpc_gen/cli/__main__.py" in names
    tmpl = [n for n in names if n.startswith("ismpc_gen/templates/")]
    src = [p for p in (ROOT / "templates").rglob("*") if p.is_file()]
    assert len(tmpl) == len(src) > 0, "every template file is shipped"


def _dependency_dirs() -> list[str]:
    """The site directories the *running* interpreter imports the dependencies from.

    That is the running venv's site-packages inside a virtual environment, the system's
    otherwise (and both for a venv with system site packages). The test venv sees them
    through a ``.pth`` file, so the wheel is installed with ``--no-deps`` and nothing is
    downloaded, whichever kind of environment runs the tests.
    """
    dirs = [sysconfig.get_paths()["purelib"], sysconfig.get_paths()["platlib"]]
    dirs += [p for p in site.getsitepackages() if p not in dirs]
    return [d for d in dict.fromkeys(dirs) if Path(d).is_dir()]


def _site_packages(env_dir: Path) -> Path:
    (sp,) = env_dir.glob("lib/python*/site-packages")
    return sp


def test_dependency_dirs_hold_the_dependencies():
    """The directories the test venv borrows really hold what the wheel depends on."""
    dirs = [Path(d) for d in _dependency_dirs()]
    for mod in ("numpy", "sympy", "casadi", "cvxpy", "flint", "jinja2", "rich"):
        assert any((d / mod).is_dir() for d in dirs), f"{mod} not under {dirs}"


@pytest.mark.slow
def test_installed_wheel_runs_from_anywhere(wheel, tmp_path):
    env_dir = tmp_path / "venv"
    venv.EnvBuilder(system_site_packages=False, with_pip=True).create(env_dir)
    # plain path lines: the running environment's own .pth files (an editable install of
    # this checkout among them) are not processed, so only the installed wheel provides
    # ismpc_gen; the venv's site-packages comes first on sys.path anyway
    (_site_packages(env_dir) / "_deps_from_test_env.pth").write_text(
        "".join(f"{d}\n" for d in _dependency_dirs()))
    py = env_dir / "bin" / "python"
    r = subprocess.run([str(py), "-m", "pip", "install", "-q", "--no-deps", str(wheel)],
                       capture_output=True, text=True)
    assert r.returncode == 0, r.stderr
    env = {k: v for k, v in os.environ.items() if k != "PYTHONPATH"}
    exe = env_dir / "bin" / "ismpc-gen"
    r = subprocess.run([str(py), "-c", "import ismpc_gen, flint, cvxpy; print(ismpc_gen.__file__)"],
                       capture_output=True, text=True, cwd=tmp_path, env=env)
    assert r.returncode == 0, r.stderr
    assert str(env_dir) in r.stdout, "ismpc_gen is the installed wheel, not the checkout"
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
