"""report.md: content from design.json, relative figure links, determinism, honest failures."""

from __future__ import annotations

import copy
import math
import re

import numpy as np
from test_simulate import certified_x1, pendulum

from ismpc_gen import design as design_mod
from ismpc_gen import montecarlo as mc
from ismpc_gen import report
from ismpc_gen import simulate as sim


def _inputs():
    data = copy.deepcopy(pendulum().data)
    data["system"]["units"] = {"x1": "rad", "x2": "rad/s", "u": "N"}   # degrees for rad only
    d = design_mod.from_dict(data)
    runs = {"inside": sim.simulate(d, certified_x1(d), t_end=4.0),
            "paper-88deg": sim.simulate(d, "x1=88deg")}
    res = mc.run(d, samples=6, seed=2, workers=1, t_end=4.0)
    return d, runs, res


def test_report_content_links_and_determinism(tmp_path):
    d, runs, res = _inputs()
    code = {"c/pendulum.c": b"int x;\nint y;\n", "python/pendulum.py": b"x = 1\n",
            "design.json": b"{}\n"}
    p1 = report.write_report(d, tmp_path / "a", sim=runs, mc=res, code=code,
                             extra={"Notes": "hello"})
    p2 = report.write_report(d, tmp_path / "b", sim=runs, mc=res, code=code,
                             extra={"Notes": "hello"})
    text = p1.read_text()
    assert p1.read_bytes() == p2.read_bytes()
    for png in sorted((tmp_path / "a" / "plots").glob("*.png")):
        assert png.read_bytes() == (tmp_path / "b" / "plots" / png.name).read_bytes(), png.name
    # Every embedded figure is a relative link to an existing PNG.
    links = re.findall(r"!\[[^\]]*\]\(([^)]+)\)", text)
    assert len(links) == 2 * 4 + 1
    for link in links:
        assert not link.startswith("/") and (tmp_path / "a" / link).is_file(), link
    # PALM, gains and S come from the design.
    for s in d.slabs:
        assert report.fmat(s.A) in text and report.fmat(s.B) in text
        assert report.fmat(s.K) in text
    assert report.fmat(d.S) in text
    assert "[0, 1; 19.6, 0]" in text and "[0; -0.333333]" in text
    # The certificate table has a row per stored check, and the numpy re-check rejects the
    # fixture's hand-made certificate (it is not one).
    cert = d.data["certificate"]
    n_checks = sum(len(cert[k]["max_eig"]) for k in ("lemma1", "theorem2", "invariant_set"))
    assert len(re.findall(r"^\| (lemma1|theorem2|invariant_set) \|", text, re.M)) == n_checks
    assert re.search(r"^\| re-check \| certificate\.\S+ \| .* \| VIOLATED \|$", text, re.M)
    # The largest certified angle: sqrt(level / P_11) in degrees.
    inv = cert["invariant_set"]
    deg = math.degrees(math.sqrt(inv["level"] / inv["P"][0][0]))
    assert f"({deg:.6g} deg)" in text
    # Events of the runs, Monte Carlo fractions, code sizes, extra sections.
    r88 = runs["paper-88deg"]
    assert f"{report.fnum(r88.left_region['time'])} s (x1 upper)" in text
    assert "| inside |" in text and "Every start inside the certified set" in text
    assert "| c/pendulum.c | 14 | 2 |" in text and "design.json |" not in text
    assert "## Notes" in text and "hello" in text
    # Timings are kept out of report.md.
    assert "seconds" not in text
    assert "montecarlo 6 starts" in (tmp_path / "a" / "timings.md").read_text()
    # No table row is broken by a pipe inside a cell (||e||, |u|): rows match their header.
    width = None
    for line in text.splitlines():
        if not line.startswith("|"):
            width = None
            continue
        cells = len(re.findall(r"(?<!\\)\|", line))
        width = cells if width is None else width
        assert cells == width, line


def test_report_shows_violations_and_soundness_failures(tmp_path):
    d = pendulum()
    data = copy.deepcopy(d.data)
    data["certificate"]["lemma1"]["max_eig"] = [
        {"label": "lemma1.slab", "slab": 3, "value": 2.5e-3}]
    data["certificate"]["invariant_set"]["level"] *= 60.0
    bad = design_mod.from_dict(data)
    res = mc.run(bad, starts=np.array([[math.radians(82.0), 0.0, 0.0]]), workers=1, t_end=2.0)
    text = report.write_report(bad, tmp_path, sim={}, mc=res).read_text()
    assert "| lemma1 | lemma1.slab | 3 | 0.0025 | - | VIOLATED |" in text
    assert "**1 start(s) inside the certified set left X x U or failed" in text
    assert "| 0 | [1.43117, 0, 0] | left |" in text


def test_report_default_runs_include_the_paper_starts(tmp_path):
    d = pendulum()
    runs = report.default_runs(d)
    labels = [r[0] for r in runs]
    assert labels == ["certified-x1", "paper-82deg", "paper-88deg"]
    assert runs[0][1]["x1"] == certified_x1(d)[0]
    assert report.default_runs(design_mod.from_dict({**d.data, "certificate": None})) == [
        r for r in runs if r[0] != "certified-x1"]
