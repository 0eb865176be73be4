"""Region search: the largest uniform scaling of the box with a design certified for the plant."""

from __future__ import annotations

import numpy as np
import pytest

from ismpc_gen import assemble, certify, design, pipeline, region, spec, verdict

#: f is nonlinear in x2 (theta does not split it): no design on the full box, one on a smaller.
OFF_THETA = """
name = "offtheta"
states = ["x1", "x2"]
inputs = ["u"]
[dynamics]
x1 = "x2"
x2 = "x1 + 0.5*x2**2*cos(x1) + u"
[region]
x1 = [-1, 1]
x2 = [-3, 3]
u = [-5, 5]
[partition]
theta = { x1 = 1 }
slabs = 3
[design]
refine_limit = 0
region = "search"
"""


def test_scaled_spec_scales_box_and_partition_together():
    sp = spec.parse_spec(OFF_THETA, origin="test")
    half = region.scaled_spec(sp, 0.5)
    np.testing.assert_allclose(half.lower, 0.5 * np.asarray(sp.lower))
    np.testing.assert_allclose(half.upper, 0.5 * np.asarray(sp.upper))
    np.testing.assert_allclose(half.breakpoints, 0.5 * np.asarray(sp.breakpoints))
    assert len(half.operating_points) == len(sp.operating_points)
    assert half.dynamics == sp.dynamics


@pytest.mark.slow
def test_region_search_finds_a_smaller_box_certified_for_the_plant():
    sp = spec.parse_spec(OFF_THETA, origin="test")
    syn, probes = pipeline.search_region(sp, probes=4)
    assert probes[0].scale == 1.0 and probes[0].result != "designed"   # the full box fails
    designed = [p for p in probes if p.result == "designed"]
    assert designed and syn.region_scale == max(p.scale for p in designed)
    assert all(p.scale < syn.region_scale or p.result != "designed" for p in probes
               if p.scale > syn.region_scale)
    s = syn.region_scale
    np.testing.assert_allclose(syn.bounds.palm.upper, s * np.asarray(sp.upper))
    d = assemble.from_synthesis(syn)
    rec = d.data["provenance"]["region_search"]
    assert rec["rule"] == "uniform" and rec["scale"] == s
    assert [p["scale"] for p in rec["probes"]] == [p.scale for p in probes]
    v = verdict.decide(d.data, certify.check_tree(d.data), certify.prove(d.data))
    assert v.value == verdict.PLANT, v.reason


# ----------------------------------------------------------------------------- the fallback

@pytest.mark.parametrize("k, scales", [
    (0.6, (0.5, 0.25, 0.125, 0.0625)),   # 2^ceil(log2 k) = 1 is clamped to 1/2, then halved
    (0.203, (0.25, 0.125, 0.0625)),
    (0.098, (0.125, 0.0625)),
    (0.027, (0.0625,)),          # clamped up to the floor; half of it would be below
    (0.01, ()),                  # below floor / 4: the box would have to shrink too far
    (0.0, ()),
    (None, ()),
    (1.0, ()),                   # k = 1 is not a closest miss
])
def test_fallback_scales_follow_the_closest_miss(k, scales):
    assert region.fallback_scales(k) == scales
    assert all(region.FALLBACK_FLOOR <= s <= 0.5 for s in scales)


@pytest.mark.parametrize("s, k, probed, spare, nxt", [
    (0.125, 8.03, {1.0: False, 0.125: True}, False, 0.5),     # ball_beam: 0.125 -> 0.5
    (0.125, 8.03, {1.0: False, 0.125: True, 0.5: False}, False, 0.25),   # the jump failed
    (0.125, 8.03, {1.0: False, 0.125: True, 0.5: False, 0.25: False}, False, None),
    (0.125, 3.11, {1.0: False, 0.125: True}, False, 0.25),    # 2^floor(log2 3.11) = 2
    (0.25, 3.11, {1.0: False, 0.5: False, 0.25: True}, False, None),  # 0.5 failed before
    (0.0625, 8.0, {1.0: False, 0.125: False, 0.0625: True}, False, None),  # none above a fail
    (0.125, 1.23, {1.0: False, 0.125: True}, False, None),    # under GROW_MARGIN
    (0.125, 1.23, {1.0: False, 0.125: True}, True, 0.25),     # ... but budget time is left
    (0.5, 16.0, {1.0: False, 0.5: True}, False, None),        # never above 1/2
])
def test_the_growth_skips_scales_that_cannot_succeed(s, k, probed, spare, nxt):
    """At 2^j s the margin is at most k / 2^j (the errors grow at least linearly with the
    box): the growth probes the largest scale that can succeed, below every failed one."""
    t = region.grow_scale(s, k, probed, spare)
    assert t == nxt
    if t is not None:
        assert s < t <= 0.5 and t not in probed
        assert all(t < f for f, ok in probed.items() if not ok and f > s)
        assert spare or k / (t / s) >= 1.0


def _fallback_spec(**design):
    text = OFF_THETA.replace('region = "search"\n', "".join(
        f"{k} = {v!r}\n".replace("'", '"') for k, v in design.items()))
    return spec.parse_spec(text, origin="test")


@pytest.mark.slow
def test_fallback_designs_on_a_scaled_box_and_says_so():
    from ismpc_gen import bounds, model, render, report
    from ismpc_gen.errors import InfeasibleError

    sp = _fallback_spec()
    assert sp.design.region == "fallback"                     # the default
    b = bounds.compute_bounds(model.build_palm(sp), workers=1)
    with pytest.raises(InfeasibleError) as exc:               # the spec's own box: no design
        pipeline.synthesize(b)
    syn = pipeline.synthesize_with_fallback(b)
    s = syn.region_scale
    # a scale the rule probes first, or one of its doublings (the growth), never above 1/2
    firsts = region.fallback_scales(exc.value.eps_margin)
    assert firsts and s <= 0.5 and any(s == t * 2 ** j for t in firsts for j in range(5))
    rows = syn.region_rows
    assert rows[0].scale == 1.0 and rows[0].result.startswith("no certified design")
    assert [r.scale for r in rows if r.result == "designed"] and s < 1.0
    np.testing.assert_allclose(syn.bounds.palm.lower, s * np.asarray(sp.lower))
    np.testing.assert_allclose(syn.bounds.palm.upper, s * np.asarray(sp.upper))
    d = assemble.from_synthesis(syn)
    rec = d.data["provenance"]["region_search"]
    assert rec["trigger"] == "fallback" and rec["scale"] == s
    np.testing.assert_allclose(d.data["region"]["upper"], s * np.asarray(sp.upper))
    # the certified set lies in the scaled box, and every LMI re-checks there
    n = len(sp.states)
    ext = np.asarray(region.set_extent(syn.invariant_set))
    assert np.all(ext[:n] <= s * np.asarray(sp.upper[:n]) * (1 + 1e-9))
    inv = syn.invariant_set                   # the extent bounds the set; the intercept is in it
    assert np.all(ext >= np.sqrt(inv.level / np.diag(inv.P)) * (1 - 1e-12))
    kept = [r for r in rows if r.scale == s and r.result == "designed"]
    assert kept and kept[-1].extent == tuple(ext)
    assert [p["extent"] for p in rec["probes"] if p["scale"] == s][-1] == list(ext)
    v = verdict.decide(d.data, certify.check_tree(d.data), certify.prove(d.data))
    assert v.value == verdict.PLANT and f"scaled by {s:g}" in v.reason
    assert "not on the spec's own box" in d.data["certificate"]["verdict"]["reason"]
    text = "\n".join(report.spec_section(d))
    assert f"scaled by {report.fnum(s)} about the origin" in text and "region fallback" in text
    # the C header and the Python docstring say it too
    assert f"scaled by {s:g} about the origin (the region fallback), NOT the spec's own box" in \
        " ".join(render.coverage_lines(d))
    # every design-search row is kept, the spec's box first: its failed rows, then each
    # probe's, tagged with the probe's scale (design.json, report.md)
    spec_rows = exc.value.attempt_rows
    assert spec_rows and [a.line() for a in spec_rows] == exc.value.attempts
    att = syn.attempt_rows
    # (the same search as the failed one above: the same rows but for their times)
    assert [a.record() for a in att[:len(spec_rows)]] == [a.record() for a in spec_rows]
    assert all(a.box_scale == 1.0 for a in spec_rows)
    assert not any(a.result == "designed" for a in spec_rows)
    probed = [r.scale for r in rows[1:]]
    later = att[len(spec_rows):]
    scales = {a.box_scale for a in later}
    assert later and scales <= set(probed) and s in scales
    assert [a.box_scale for a in later] == sorted((a.box_scale for a in later),
                                                  key=probed.index)   # in probe order
    assert list(syn.attempts) == [a.line() for a in att]
    stored = d.data["provenance"]["attempts"]
    assert len(stored) == len(att) and "box_scale" not in stored[0]
    assert stored[-1]["box_scale"] == att[-1].box_scale != 1.0
    view = design.from_dict(d.data).provenance.attempts
    assert [a.box_scale for a in view] == [a.box_scale for a in att]
    table = "\n".join(report.search_section(d))
    assert "| box | slabs |" in table and f"| x{report.fnum(s, 4)} |" in table and "| x1 |" in table


@pytest.mark.slow
def test_region_given_refuses_instead_of_falling_back():
    from ismpc_gen import bounds, model
    from ismpc_gen.errors import InfeasibleError

    sp = _fallback_spec(region="given")
    b = bounds.compute_bounds(model.build_palm(sp), workers=1)
    with pytest.raises(InfeasibleError) as exc:
        pipeline.synthesize_with_fallback(b)
    assert exc.value.eps_margin is not None and "region fallback" not in (exc.value.hint or "")
