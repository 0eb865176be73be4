"""The command line: exit codes, one-line errors naming the field, never a traceback."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).parent.parent
BAD = sorted((ROOT / "tests" / "bad_specs").glob("*.toml"))


def run(*args, cwd=None, timeout=600):
    env = dict(os.environ, PYTHONPATH=str(ROOT))
    return subprocess.run([sys.executable, "-m", "ismpc_gen.cli", *args], capture_output=True,
                          text=True, cwd=cwd or ROOT, env=env, timeout=timeout)


@pytest.mark.slow
@pytest.mark.parametrize("path", BAD[::7], ids=[p.stem for p in BAD[::7]])
@pytest.mark.parametrize("command", ["bounds", "design"])
def test_bad_spec_exit_2_one_line(path, command, tmp_path):
    r = run(command, str(path), "-q", cwd=tmp_path)
    assert r.returncode == 2, r.stderr
    assert "Traceback" not in r.stderr
    lines = [l for l in r.stderr.splitlines() if l.strip()]
    assert len(lines) == 1 and lines[0].startswith("ismpc-gen: error: ")
    assert not (tmp_path / "generated").exists(), "nothing written on bad input"


def test_malicious_spec_via_cli_executes_nothing(tmp_path):
    spec = (ROOT / "tests" / "bad_specs" / "code_injection.toml").read_text()
    spec = spec.replace("touch pwned", f"touch {tmp_path / 'pwned'}")
    (tmp_path / "evil.toml").write_text(spec)
    r = run("design", str(tmp_path / "evil.toml"), cwd=tmp_path)
    assert r.returncode == 2
    assert not (tmp_path / "pwned").exists()


def test_argument_errors_exit_2():
    r = run("simulate")
    assert r.returncode == 2 and "Traceback" not in r.stderr
    r = run("no-such-command")
    assert r.returncode == 2


def test_unknown_example_suggests():
    r = run("bounds", "pendulumm")
    assert r.returncode == 2
    assert "Consider one of the built-in examples: chua, pendulum" in r.stderr


def test_examples_listed():
    r = run("examples")
    assert r.returncode == 0
    from ismpc_gen.spec import EXAMPLES

    names = [l.split("\t")[0] for l in r.stdout.splitlines()]
    assert names == list(EXAMPLES) and names[:3] == ["chua", "pendulum", "pendulum_paper"]


def test_bad_design_json_exit_2(tmp_path):
    (tmp_path / "design.json").write_text('{"schema": "ismpc-gen/design/0"}')
    for cmd in (["certify", str(tmp_path)], ["render", str(tmp_path / "design.json"), "-o",
                                               str(tmp_path / "out")], ["check", str(tmp_path)]):
        r = run(*cmd)
        assert r.returncode == 2, (cmd, r.stderr)
        assert "schema is 'ismpc-gen/design/0'" in r.stderr
        assert "Traceback" not in r.stderr
    (tmp_path / "design.json").write_text('{"schema": "ismpc-gen/design/1", "system": {')
    r = run("certify", str(tmp_path / "design.json"))
    assert r.returncode == 2 and "is not valid JSON" in r.stderr
    assert not (tmp_path / "out").exists()


def test_version():
    r = run("--version")
    assert r.returncode == 0 and r.stdout.startswith("ismpc-gen ")
    assert json.loads('"' + r.stdout.strip().split()[-1] + '"')


@pytest.mark.slow
def test_infeasible_design_exit_3_with_table_and_its_record_written(tmp_path):
    """The paper-faithful pendulum (its slabs, offsets and printed eps, Theorem 2 as printed):
    exit 3, and (issue 27) the attempt table, the closest miss and the ranked next steps are
    written into -o DIR (attempts.json, report.md); nothing else there is touched."""
    out = tmp_path / "out"
    out.mkdir()
    (out / "keep.txt").write_text("mine")
    r = run("design", str(ROOT / "tests" / "specs" / "pendulum_paper.toml"), "-o", str(out),
            cwd=tmp_path)
    assert r.returncode == 3, r.stderr
    assert "Traceback" not in r.stderr
    assert r.stderr.startswith("ismpc-gen: infeasible: Theorem 2")
    assert "Consider smaller explicit eps" in r.stderr, "explicit eps: refining cannot help"
    rows = [ln for ln in r.stderr.splitlines() if ln.startswith("│ theorem2.")]
    assert len(rows) == 5, "one row per slab"
    # every row's eigenvalue is positive: the LMI really fails on every slab
    assert all(float(ln.split("│")[3]) > 0 for ln in rows)
    assert sorted(p.name for p in out.iterdir()) == ["attempts.json", "keep.txt", "report.md"]
    assert (out / "keep.txt").read_text() == "mine"
    assert f"{out}/attempts.json" in r.stderr
    rec = json.loads((out / "attempts.json").read_text())
    printed = [ln for ln in r.stderr.splitlines() if ln.startswith("  attempt: ")]
    assert rec["exit_code"] == 3 and len(rec["attempts"]) >= len(printed) - 1 > 10
    assert 0 < rec["closest_miss"]["eps_margin"] < 1
    assert len([t for t in rec["closest_miss"]["lmi_table"]
                if t["label"].startswith("theorem2.")]) == 5
    assert rec["next_steps"][0].startswith("Consider smaller explicit eps")
    md = (out / "report.md").read_text()
    assert md.startswith("# pendulum_as_printed: no certified design")
    assert "1. Consider smaller explicit eps" in md and md.count("\n| 5 |") == len(rec["attempts"])


@pytest.mark.slow
def test_report_keeps_the_rendered_code(tmp_path):
    """`ismpc-gen report DIR` rewrites report.md and plots/ and leaves c/, python/, vectors/."""
    import shutil

    d = tmp_path / "pendulum"
    shutil.copytree(ROOT / "generated" / "pendulum", d)
    def files():
        return {str(p.relative_to(d)): p.read_bytes() for p in sorted(d.rglob("*"))
                if p.is_file()}

    before = files()
    r = run("report", str(d), "-q", cwd=tmp_path)
    assert r.returncode == 0, r.stderr
    after = files()
    assert sorted(after) == sorted(before)
    code = [k for k in before if k.split("/")[0] in ("c", "python", "vectors")
            or k == "design.json"]
    assert code and all(before[k] == after[k] for k in code), "the code is left as it was"
    # a second report gives the same bytes (the committed report may predate a report change)
    r = run("report", str(d), "-q", cwd=tmp_path)
    assert r.returncode == 0, r.stderr
    again = files()
    changed = sorted(k for k in after if after[k] != again[k])
    assert changed == ["timings.md"], "everything but the timings is deterministic"


@pytest.mark.slow
@pytest.mark.parametrize("fast", [False, True])
def test_certify_warning_count_is_the_verbose_warn_rows(fast):
    """One warning count: the summary's N warnings are the rows --verbose marks "warn" (a
    theorem2.eps warning the interval proof settled is an "ok" row, counted nowhere)."""
    import re

    args = ("--fast",) if fast else ()
    r = run("certify", str(ROOT / "generated" / "chua"), "--verbose", *args)
    assert r.returncode in (0, 2, 4), r.stderr
    (count,) = re.findall(r"(\d+) warnings;", r.stdout)
    warn_rows = [line for line in r.stdout.splitlines() if re.search(r"[│|] warn [│|]", line)]
    assert int(count) == len(warn_rows)
    listed = sum(int(k) for k in re.findall(r"warning \((\d+) rows?\):", r.stdout))
    assert listed == len(warn_rows)
    if fast:        # without the proof the per-slab pairs stay warnings
        assert warn_rows
    else:
        assert not any("theorem2.eps" in line for line in warn_rows)
        assert "settled: the interval proof" in r.stdout


@pytest.mark.slow
def test_certify_verdict_and_exit_codes(tmp_path):
    """One verdict, three values: 0 for the plant, 4 for the given eps only, 2 not certified;
    the verdict comes first, the full table only with --verbose."""
    import json

    r = run("certify", str(ROOT / "generated" / "chua"))
    assert r.returncode == 0, r.stderr
    # the one verdict line says which loop: chua's implemented loop holds at its sample time
    tree = json.loads((ROOT / "generated" / "chua" / "design.json").read_text())
    assert tree["certificate"]["implemented"]["holds"] is True
    dt = tree["gains"]["sample_time"]
    assert r.stdout.splitlines()[0] == ("chua: certified for the plant; implemented loop at "
                                        f"dt = {dt:g} s in single precision")
    assert "interval proof of the eps from system.dynamics" in r.stdout
    assert "every check (LMI rows" not in r.stdout
    assert "0 failed, 0 warnings" in r.stdout      # the proof covers the per-slab pairs
    r = run("certify", str(ROOT / "generated" / "pendulum_paper"))
    assert r.returncode == 4, r.stderr
    from ismpc_gen.verdict import headline

    paper = json.loads((ROOT / "generated" / "pendulum_paper" / "design.json").read_text())
    assert r.stdout.splitlines()[0] == f"pendulum_paper: {headline(paper)}"
    assert headline(paper).startswith("certified for the given eps only (ideal sliding motion)")
    assert "x what they allow" in r.stdout
    r = run("certify", str(ROOT / "generated" / "chua"), "--fast", "--verbose")
    assert r.returncode == 0 and "proof of the eps was skipped: --fast" in r.stdout
    assert "every check (LMI rows" in r.stdout
    # a consistent hand edit the LMI re-check cannot see: eps halved and relabelled explicit,
    # while the record still claims "certified for the plant"
    t = json.loads((ROOT / "generated" / "chua" / "design.json").read_text())
    for k in ("eps_f0", "eps_f", "eps_g"):
        t["bounds"][k]["method"] = "explicit"
        t["bounds"][k]["value"] *= 0.5
    t["bounds"]["mode"] = "explicit"
    for i, e in enumerate(t["certificate"]["theorem2"]["eps"]):
        e[0] *= 0.5
        e[1] *= 0.5
        t["slabs"][i]["eps"] = {"f": e[0], "g": e[1]}
    (tmp_path / "design.json").write_text(json.dumps(t))
    r = run("certify", str(tmp_path / "design.json"))
    assert r.returncode == 2, r.stdout
    assert "not certified" in r.stdout


@pytest.mark.slow
def test_design_prints_the_verdict_and_every_attempt(tmp_path):
    r = run("design", "duffing", "-o", str(tmp_path / "d"), "--no-report", cwd=tmp_path)
    assert r.returncode == 0, r.stderr
    assert "duffing: certified for the plant" in r.stdout
    assert "design search (every attempt)" in r.stdout
    h = (tmp_path / "d" / "c" / "duffing_ismpc.h").read_text()
    assert "Verdict: certified for the plant" in h
    assert '#define DUFFING_ISMPC_VERDICT "certified for the plant"' in h
    py = (tmp_path / "d" / "python" / "duffing_ismpc.py").read_text()
    assert 'VERDICT = "certified for the plant"' in py
    # which loop is certified: the stored implemented-loop record, in stdout and the header
    import json

    imp = json.loads((tmp_path / "d" / "design.json").read_text())["certificate"]["implemented"]
    said = "certified at" if imp["holds"] else "NOT certified at"
    assert f"Implemented loop (smoothed sign, held input loop, zero-order hold): {said}" in r.stdout
    flat = " ".join(h.replace(" * ", " ").split())       # the header comment, unwrapped
    assert "Implemented loop" in flat
    # rounding: what the certificate covers, and what it does not, in the header too
    assert f"rounding of the {imp['rounding']}-precision step" in flat
    assert "not covered: the conversion of the sensor value" in flat


# ----------------------------------------------------------------------------- everyday use

DUFFING = ROOT / "ismpc_gen" / "examples" / "corpus" / "duffing.toml"


@pytest.mark.slow
def test_output_paths_are_checked_before_any_work(tmp_path):
    a_file = tmp_path / "a_file"
    a_file.write_text("x")
    cases = [["design", "duffing", "-o", "/proc/x"],
             ["design", "duffing", "-o", str(a_file / "sub")],
             ["render", "generated/pendulum", "-o", str(a_file)],
             ["simulate", "generated/pendulum", "--x0", "x1=0", "-o", "/proc/x"],
             ["montecarlo", "generated/pendulum", "-o", str(a_file / "mc")],
             ["report", "generated/pendulum", "-o", "/proc/x"],
             ["bench", "-o", "/proc/x/bench.md"]]
    for cmd in cases:
        r = run(*cmd, "-q", timeout=60)
        assert r.returncode == 2, (cmd, r.stderr)
        out = cmd[cmd.index("-o") + 1]
        assert "ismpc-gen: error: -o: " in r.stderr and out in r.stderr, (cmd, r.stderr)
        assert "internal error" not in r.stderr


def test_internal_error_exits_70_also_with_debug(monkeypatch, capsys):
    from ismpc_gen import cli

    def boom(args, progress):
        raise RuntimeError("a bug")

    monkeypatch.setattr(cli, "cmd_examples", boom)
    assert cli.main(["examples"]) == 70
    assert "internal error: RuntimeError: a bug" in capsys.readouterr().err
    assert cli.main(["examples", "--debug"]) == 70
    err = capsys.readouterr().err
    assert "Traceback" in err and "RuntimeError: a bug" in err


def test_exit_codes_are_documented():
    from ismpc_gen import cli, errors

    assert set(errors.EXIT_CODES) == {0, 1, 2, 3, 4, 70, 130}
    for code in errors.EXIT_CODES:
        assert f"- {code} " in cli.__doc__
    r = run("-h")
    assert "exit codes: 0 success" in r.stdout and "70 internal error" in r.stdout


@pytest.mark.slow
def test_simulate_summary_and_exit_1_when_it_leaves_the_box():
    r = run("simulate", "generated/pendulum", "--x0", "x1=0.1,x2=0", "-q")
    assert r.returncode == 0, r.stderr
    assert "start: inside the certified set (V/level = " in r.stdout
    assert "stayed inside X x U" in r.stdout
    # convergence per variable, each against its own half-width (issue 27), and the default
    # horizon from the design's decay rate, printed
    assert "converged (every state within 1% of its half-width of X: |x1| <= 0.00785 rad, " \
        "|x2| <= 0.015 rad/s, from then on)" in r.stdout
    from ismpc_gen import design as design_mod
    from ismpc_gen import simulate as sim

    t_end, note = sim.default_horizon(design_mod.load(ROOT / "generated/pendulum"))
    nu = min(design_mod.load(ROOT / "generated/pendulum").data["certificate"]["implemented"]
             ["constants"]["decay"])
    assert f"t_end = {t_end:g} s ({note}" in r.stdout and f"nu = {nu:.3g}/s" in note
    r = run("simulate", "generated/pendulum/design.json", "--x0", "x1=0.7,x2=0", "-q")
    assert r.returncode == 1, r.stderr
    assert "start: OUTSIDE the certified set" in r.stdout
    assert "LEFT X x U at t = " in r.stdout and "x2 lower" in r.stdout
    r = run("simulate", "generated/pendulum", "--x0", "x1=0.7,x2=0", "--json")
    assert r.returncode == 1
    assert json.loads(r.stdout)["left_region"]["bound"] == "x2 lower"


@pytest.mark.slow
def test_design_json_accepted_where_a_directory_is(tmp_path):
    (tmp_path / "design.json").write_bytes((ROOT / "generated/pendulum/design.json").read_bytes())
    r = run("verify", str(tmp_path / "design.json"), "-q")
    assert r.returncode == 2
    assert f"render {tmp_path / 'design.json'} -o {tmp_path}`" in r.stderr
    assert "design.json/design.json" not in r.stderr
    r = run("check", "generated/pendulum/design.json", "-q")
    assert r.returncode in (0, 1) and "not a directory" not in r.stderr


@pytest.mark.parametrize("edit, message", [
    (("[design]\n", "[design]\nper_slab_esp = true\n"),
     "design: unknown key 'per_slab_esp'. Did you mean 'per_slab_eps'?"),
    (('"-c*v', '"-cc*v'), "unknown name 'cc' in '-cc*v - k*x - k3*x**3 + u'. Did you mean "
                          "'c'? Valid names: states and inputs: x, v, u; parameters: c, k, k3"),
    (("[partition]\ntheta = { x = 1 }\nslabs = 7\n", ""),
     "partition: missing section. It needs theta (the direction the slabs cut along) and "
     "either slabs = N"),
])
def test_did_you_mean(tmp_path, edit, message):
    text = DUFFING.read_text()
    assert edit[0] in text
    (tmp_path / "s.toml").write_text(text.replace(edit[0], edit[1]))
    r = run("bounds", str(tmp_path / "s.toml"), "-q")
    assert r.returncode == 2 and message in r.stderr, r.stderr


@pytest.mark.slow
def test_eps_too_large_is_a_warning_with_the_dominant_term(tmp_path):
    text = DUFFING.read_text()
    for a, b in (("x = [-2, 2]", "x = [-1e6, 1e6]"), ("v = [-4, 4]", "v = [-1e6, 1e6]"),
                 ("u = [-20, 20]", "u = [-1e6, 1e6]")):
        text = text.replace(a, b)
    (tmp_path / "big.toml").write_text(text)
    r = run("bounds", str(tmp_path / "big.toml"), "--json")
    assert r.returncode == 0, r.stderr
    origin = json.loads(r.stdout)["slabs"][3]
    assert origin["contains_origin"]
    ratio = origin["error_ratio"]
    assert 1e10 < ratio["lower"] <= ratio["upper"] <= 1.01 * ratio["lower"]
    assert (f"warning: eps too large: slab 3: sup ||e||/||xbar|| = {ratio['upper']:.3g} "
            "(eps_f0)") in r.stderr
    assert "the term -1.0*x**3 of dynamics.v dominates" in r.stderr
    r = run("bounds", "duffing", "--json")
    assert "eps too large" not in r.stderr


@pytest.mark.slow
def test_design_reuses_a_bounds_file_after_checking_it(tmp_path):
    r = run("bounds", "duffing", "--json")
    assert r.returncode == 0, r.stderr
    tree = json.loads(r.stdout)
    from ismpc_gen.spec import load_spec

    assert tree["spec_sha256"] == load_spec("duffing").source_sha256
    assert tree["mode"] == "certified" and tree["schema"] == "ismpc-gen/bounds/1"
    (tmp_path / "b.json").write_text(r.stdout)
    r = run("design", "duffing", "--bounds", str(tmp_path / "b.json"), "-o",
            str(tmp_path / "out"), "--no-report")
    assert r.returncode == 0, r.stderr
    assert "bounds: read from" in r.stdout and "no branch and bound" in r.stdout
    d = json.loads((tmp_path / "out" / "design.json").read_text())
    assert d["bounds"]["eps_f0"] == tree["bounds"]["eps_f0"]
    # another spec: the sha256 differs
    (tmp_path / "other.toml").write_text(DUFFING.read_text().replace("c = 0.2", "c = 0.3"))
    r = run("design", str(tmp_path / "other.toml"), "--bounds", str(tmp_path / "b.json"), "-q",
            "-o", str(tmp_path / "o2"))
    assert r.returncode == 2 and "--bounds:" in r.stderr and "sha256" in r.stderr
    # another mode
    r = run("bounds", "duffing", "--mode", "sampled", "--json")
    (tmp_path / "s.json").write_text(r.stdout)
    r = run("design", "duffing", "--bounds", str(tmp_path / "s.json"), "-q", "-o",
            str(tmp_path / "o3"))
    assert r.returncode == 2
    assert "holds 'sampled' bounds, but the spec's design.bounds is 'certified'" in r.stderr
    assert not (tmp_path / "o2").exists() and not (tmp_path / "o3").exists()


def test_simulate_a_spec_says_it_designs_first(tmp_path):
    """`simulate SPEC` runs the whole design search: it says so before it starts (issue 27),
    and takes the start in the spec's physical units."""
    r = run("simulate", str(ROOT / "tests" / "specs" / "tank_physical.toml"), "--x0",
            "h=14 cm", "-q", cwd=tmp_path)
    assert r.returncode == 0, r.stderr
    first = r.stderr.splitlines()[0]
    assert "tank_physical.toml is a spec, not a design: designing it first" in first
    assert "ismpc-gen design" in first and "ismpc-gen simulate DIR" in first
    assert "simulation from h=14 cm" in r.stdout
    assert not (tmp_path / "generated").exists(), "nothing written"


_NOISY = """
import ctypes, os, sys
import ismpc_gen.cli as cli
from ismpc_gen.cli.console import emit_json, emits_json
@emits_json
def noisy(args, progress):
    ctypes.pythonapi.PySys_WriteStdout(b"WARNING - large complementary slackness residual\\n")
    os.write(1, b"a C library's printf\\n")
    print("a stray print")
    emit_json({"ok": True})
    return 0
cli.cmd_examples = noisy
raise SystemExit(cli.main(sys.argv[1:]))
"""
NOISE = ("complementary slackness", "printf", "stray print")


@pytest.mark.parametrize("as_json", [True, False])
def test_json_stdout_is_one_document_whatever_a_solver_prints(as_json):
    """Under --json, what a solver writes (SCS warns through PySys_WriteStdout, a C library
    through descriptor 1) and any stray print go to stderr, so stdout parses; without --json
    they stay on stdout."""
    env = dict(os.environ, PYTHONPATH=str(ROOT))
    args = ["examples"] + (["--json"] if as_json else [])
    r = subprocess.run([sys.executable, "-c", _NOISY, *args], capture_output=True,
                       text=True, cwd=ROOT, env=env, timeout=120)
    assert r.returncode == 0, r.stderr
    if as_json:
        assert json.loads(r.stdout) == {"ok": True}
        assert all(n in r.stderr for n in NOISE), r.stderr
    else:
        assert all(n in r.stdout for n in NOISE) and '{"ok": true}' in r.stdout


def test_json_stdout_leaves_a_captured_stdout_the_document(capfd):
    """With the caller's own stdout (here pytest's capture, not descriptor 1), the document
    reaches it and everything else reaches stderr; afterwards both are back."""
    from ismpc_gen.cli.console import emit_json, json_stdout

    with json_stdout():
        os.write(1, b"native\n")
        print("python")
        emit_json({})
    os.write(1, b"after\n")
    print("again")
    out, err = capfd.readouterr()
    assert out == "{}\nafter\nagain\n" and err == "native\npython\n"
