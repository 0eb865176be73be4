"""report.md: content from design.json, relative figure links, determinism, honest failures."""

from __future__ import annotations

import copy
import math
import re

import numpy as np
import pytest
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


@pytest.mark.slow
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


def _tiny_numbers(lines) -> list[str]:
    """Numbers of magnitude in (0, RESIDUAL_FLOOR) printed in the markdown tables of ``lines``."""
    out = []
    for line in lines:
        if not line.startswith("|"):
            continue
        for tok in re.findall(r"-?\d+(?:\.\d+)?(?:e[-+]?\d+)?", line):
            v = abs(float(tok))
            if 0.0 < v < report.RESIDUAL_FLOOR:
                out.append(tok)
    return out


def test_certificate_table_prints_no_residual_below_the_floor():
    """A re-check residual at the rounding floor (one ulp of every gain: lemma1.gain's
    relative gap ~1e-16, what another BLAS gives) and a stored eigenvalue of 4.7e-16 print
    as 0, and the floor is said once."""
    from pathlib import Path

    d = design_mod.load(Path(__file__).resolve().parent.parent / "generated" / "chua")
    data = copy.deepcopy(d.data)
    data["gains"]["K"] = np.nextafter(np.asarray(data["gains"]["K"], float), np.inf).tolist()
    data["certificate"]["lemma1"]["max_eig"] = [
        {"label": "lemma1.slab", "slab": 0, "value": 4.7e-16}]
    noisy = design_mod.from_dict(data)
    from ismpc_gen import certify

    gaps = [c.max_eig for c in certify.check_tree(noisy.data) if c.label == "lemma1.gain"]
    assert gaps and max(gaps) > 0.0 and max(gaps) < report.RESIDUAL_FLOOR   # the noise is there
    lines = report.certificate_section(noisy)
    assert _tiny_numbers(lines) == []
    assert sum(f"below {report.RESIDUAL_FLOOR:g}" in line for line in lines) == 1
    assert any(line.startswith("| lemma1 | lemma1.slab | 0 | 0 |") for line in lines)
    assert any(line.startswith("| re-check | lemma1.gain | 0 | - | 0 | ok |") for line in lines)
    # above the floor a value is printed as it is
    assert report.fresidual(2e-12) == "2e-12" and report.fresidual(-4.868e-10) == "-4.868e-10"
    assert report.fresidual(4.7e-16) == report.fresidual(0.0) == "0"


def test_certified_set_section_states_bound_and_intercept():
    """report.md: the extent (a bound over the set) and the axis intercept (others 0), equal
    to sqrt(level (P^-1)_kk) and sqrt(level / P_kk)."""
    d = pendulum()
    lc = report.largest_certified(d)
    P, level = np.asarray(d.invariant_set.P), d.invariant_set.level
    np.testing.assert_allclose(lc["alone"], np.sqrt(level / np.diag(P)), rtol=1e-12)
    np.testing.assert_allclose(lc["any"], np.sqrt(level * np.diag(np.linalg.inv(P))), rtol=1e-12)
    text = "\n".join(report.certificate_section(d))
    assert "extent of the set (others free)" in text and "half-width" not in text


def test_implemented_summary_says_the_ultimate_set_is_of_W():
    """The ultimate level is proved for W = V(xbar - R2 S_u^-1 s); V(xbar) gets rho added."""
    from pathlib import Path

    from ismpc_gen import implemented

    d = design_mod.load(Path(__file__).resolve().parent.parent / "generated" / "chua")
    samp = d.data["certificate"]["implemented"]["sampled"]
    text = "\n".join(implemented.summary(d.data))
    assert "enter V <=" not in text
    assert "proved for W = V(xbar - R2 S_u^-1 s), not V(xbar)" in text
    assert f"W <= {samp['ultimate_level']:.3g}" in text
    v_ult = (math.sqrt(samp["ultimate_level"]) + samp["rho"]) ** 2
    assert f"V(xbar) <= (sqrt({samp['ultimate_level']:.3g}) + rho)^2 = {v_ult:.3g}" in text
    assert f"|x1| <= {samp['ultimate_extent'][0]:.4g}" in text
    P = np.asarray(d.data["certificate"]["theorem2"]["P"], float)      # the extents of V(xbar)
    np.testing.assert_allclose(samp["ultimate_extent"],
                               np.sqrt(v_ult * np.diag(np.linalg.inv(P))), rtol=1e-9)
    # the start set: its extent is a bound, the axis intercepts are named as such
    assert f"|x1| <= {samp['extent'][0]:.4g}" in text
    assert f"meets each axis (others 0) at x1 {samp['axis_intercepts'][0]:.4g}" in text


def test_a_stiff_boundary_layer_is_reported_in_the_sampled_loop():
    """The report integrates the continuous loop unless its boundary layer's rate
    (gamma + a_max)/delta times the horizon passes STIFF_WORK; then the runs and the Monte
    Carlo close the loop the firmware runs, sampled at the spec's dt, and say why."""
    import json

    rep = report

    from pathlib import Path

    d = design_mod.load(Path(__file__).resolve().parent.parent / "generated" / "pendulum")
    assert rep.loop_mode(d, 10.0) == ("continuous", None, "")
    tree = copy.deepcopy(json.loads(d.to_json()))
    tree["gains"]["delta"] = 1e-9
    stiff = design_mod.from_dict(tree)
    mode, dt, why = rep.loop_mode(stiff, 10.0)
    a_max = tree["certificate"]["implemented"]["constants"]["a_max"]
    assert (mode, dt) == ("sampled", d.sample_time)
    assert f"{(d.gamma + a_max) / 1e-9:.3g}/s" in why and "steps per start" in why


def test_a_long_batch_round_is_reported_in_the_cheaper_sampled_loop():
    """Below STIFF_WORK, a start that takes more than BATCH_STEPS steps of the batch
    integrator, and more than the sampled loop's samples over the horizon, is run sampled
    (quadtank: 38,000 steps a start, a batch round per pilot); with more samples than steps
    the continuous loop stays."""
    import json
    from pathlib import Path

    d = design_mod.load(Path(__file__).resolve().parent.parent / "generated" / "pendulum")
    tree = copy.deepcopy(json.loads(d.to_json()))
    a_max = tree["certificate"]["implemented"]["constants"]["a_max"]
    rate = 2e4                                   # 6.1e4 steps over 10 s; rate x 10 < 1e6
    tree["gains"]["delta"] = (d.gamma + a_max) / rate
    slow = design_mod.from_dict(tree)
    steps = rate * 10.0 * report.LAYER_STEPS
    assert report.BATCH_STEPS < steps and rate * 10.0 < report.STIFF_WORK
    mode, dt, why = report.loop_mode(slow, 10.0)         # 1e4 samples of 1 ms < 6.1e4 steps
    assert (mode, dt) == ("sampled", d.sample_time)
    assert f"about {steps:.2g} integrator steps per start" in why
    assert "more than the sampled loop's 1e+04 samples" in why
    tree["gains"]["sample_time"] = 1e-4                  # 1e5 samples: more than the steps
    fine = design_mod.from_dict(tree)
    assert report.loop_mode(fine, 10.0) == ("continuous", None, "")
    # ... so its Monte Carlo integrates each start by LSODA, not the batch (one iteration per
    # step of its slowest start); a start of fewer steps keeps the batch
    assert report.mc_method(fine, 10.0, "continuous") == "LSODA"
    assert report.mc_method(d, 10.0, "continuous") == mc.BATCH
    assert report.mc_method(slow, 10.0, "sampled") == mc.BATCH
    # a sampled input loop unstable at dt measures the sample time, not the certificate
    # (dc_motor: every start left at its 1 ms): then the continuous loop stays, by LSODA
    tree["gains"]["sample_time"] = 0.5
    tree["certificate"]["implemented"]["holds"] = False     # not certified at that dt
    coarse = design_mod.from_dict(tree)
    assert sim.sampled_loop_warnings(coarse, 0.5)
    assert report.loop_mode(coarse, 10.0) == ("continuous", None, "")
    assert report.mc_method(coarse, 10.0, "continuous") == "LSODA"


@pytest.mark.parametrize("h, t", [(7.6, 10.0), (12.0, 12.0), (2500.0, 2500.0),
                                  (0.087, 0.348), (1.0, 4.0)])
def test_the_report_horizon_is_in_the_plants_own_time(monkeypatch, h, t):
    """At least 10 time units, but no more than 4 default horizons: boost's 0.087 s horizon
    ran 10 s (10^6 samples of 10 us a start); the committed designs keep 10 and 12."""
    from pathlib import Path

    d = design_mod.load(Path(__file__).resolve().parent.parent / "generated" / "pendulum")
    monkeypatch.setattr(report.sim_mod, "default_horizon", lambda design: (h, ""))
    assert report.report_horizon(d) == pytest.approx(t)
    runs = report.default_runs(d)
    assert runs[0][0] == "certified-x1" and runs[0][2] == pytest.approx(t)


def test_phase_plane_draws_slab_boundaries_only_where_theta_meets_the_plane(recwarn):
    """Slabs along a variable off the phase plane (attitude_tanh's theta = u on the (ang, w)
    plane) have no boundary on it: none is drawn, and nothing is divided by theta's zeros;
    along x1 (pendulum) every interior breakpoint is one vertical line."""
    import types

    import matplotlib

    matplotlib.use("Agg")
    from pathlib import Path

    import matplotlib.pyplot as plt

    from ismpc_gen import plots

    d = design_mod.load(Path(__file__).resolve().parents[1] / "generated" / "pendulum" /
                        "design.json")
    point = np.zeros(d.N)
    for theta, lines in (((1.0, 0.0, 0.0), len(d.breakpoints) - 2), ((0.0, 0.0, 1.0), 0)):
        view = types.SimpleNamespace(**{k: getattr(d, k) for k in (
            "lower", "upper", "breakpoints", "N", "states", "inputs", "invariant_set")},
            theta=np.asarray(theta))
        fig, ax = plt.subplots()
        plots._decorate_plane(ax, view, point)
        dotted = [ln for ln in ax.get_lines() if ln.get_linestyle() == ":"]
        plt.close(fig)
        assert len(dotted) == lines, (theta, len(dotted))
    assert not [w for w in recwarn if issubclass(w.category, RuntimeWarning)]
