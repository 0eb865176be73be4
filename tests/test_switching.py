"""gamma and delta chosen for the implemented loop (``ismpc_gen.switching``)."""

from __future__ import annotations

import copy
import json
from pathlib import Path
from types import SimpleNamespace

import pytest

from ismpc_gen import implemented, switching

ROOT = Path(__file__).resolve().parent.parent
PENDULUM = ROOT / "generated" / "pendulum" / "design.json"


@pytest.fixture(scope="module")
def tree() -> dict:
    return json.loads(PENDULUM.read_text())


@pytest.fixture(scope="module")
def free(tree) -> switching.Choice:
    return switching.for_record(tree)


def _with(tree: dict, gamma: float, delta: float) -> dict:
    out = copy.deepcopy(tree)
    out["gains"]["gamma"], out["gains"]["delta"] = gamma, delta
    return out


@pytest.mark.slow
def test_the_chosen_pair_is_certified_by_the_checker(tree, free):
    assert free.holds and free.searched == ("gamma", "delta")
    again = implemented.certificate(_with(tree, free.gamma, free.delta))
    assert again["holds"], again["reason"]
    # the stored certificate may add what at_sample_time does not (rounding): close, not equal
    assert again["sampled"]["level"] == pytest.approx(free.level, rel=1e-3)
    assert again["max_sample_time"] >= free.dt
    # the search never does worse than the record's own pair at the spec's sample time
    given = implemented.at_sample_time(implemented.loop_data(tree), free.dt)
    assert free.level >= (given.level if given.holds else 0.0)


@pytest.mark.slow
def test_the_selection_is_deterministic(tree, free):
    assert switching.for_record(tree) == free


@pytest.mark.slow
@pytest.mark.parametrize("given", [("gamma",), ("delta",), ("delta", "gamma")])
def test_a_given_key_is_never_overridden(tree, given):
    gains = tree["gains"]
    got = switching.for_record(tree, given)
    assert set(got.searched) == {"gamma", "delta"} - set(given)
    for key in given:
        assert getattr(got, key) == gains[key]
    if len(given) == 2:
        assert got.tried == 1
    lv = implemented.certificate(_with(tree, got.gamma, got.delta))
    assert lv["holds"] == got.holds


def test_the_candidates_scale_with_the_record(tree):
    """The grid is in units of the record (s_cap, s_cap/dt): scaling P, S and the switching
    magnitudes by kappa scales the chosen gamma and delta by kappa."""
    k = implemented.loop_data(tree)
    s_cap, g_unit = switching.scales(k, 1e-3)
    assert g_unit == pytest.approx(s_cap / 1e-3)
    assert switching.scales(k, 2e-3)[1] == pytest.approx(g_unit / 2)


def test_speed_limits_follow_the_sample_time():
    assert switching.speed_limits(1e4, 1e-3) == [500.0, 200.0, 100.0]
    assert switching.speed_limits(1e4, 2e-3) == [250.0, 100.0, 50.0]
    assert switching.speed_limits(30.0, 2e-3) == [25.0, 10.0]   # only below the design's
    assert switching.speed_limits(5.0, 2e-3) == []


def _choice(holds: bool, continuous: bool = True, dt: float = 1e-3) -> switching.Choice:
    return switching.Choice(1.0, 0.1, dt, holds, 1.0 if holds else 0.0, dt if holds else 0.0,
                            continuous, "" if holds else "the sampling error of s", 1, 0,
                            ("gamma", "delta"))


def test_settle_prefers_a_design_whose_loop_holds(monkeypatch):
    verdict = {"big": _choice(False), "small": _choice(True)}
    monkeypatch.setattr(switching, "tune",
                        lambda syn, given, lyapunov=None: (syn, verdict[syn.name]))
    designs = [SimpleNamespace(name="big", size=2.0, max_speed=1e4, euler_dt=1.0),
               SimpleNamespace(name="small", size=1.0, max_speed=1e4, euler_dt=1.0)]
    notes = []
    got = switching.settle(designs, size=lambda s: s.size, given=(),
                           note=lambda s, c, t: notes.append(s.name), retry=None)
    assert got.name == "small" and notes == ["big", "small"]


def test_settle_retries_slower_loops_only_when_sampling_limits(monkeypatch):
    verdict = {"fast": _choice(False), "slow": _choice(True), "stuck": _choice(False, False)}
    monkeypatch.setattr(switching, "tune",
                        lambda syn, given, lyapunov=None: (syn, verdict[syn.name]))
    asked = []

    def retry(syn, speed):
        asked.append(speed)
        slow = SimpleNamespace(name="slow", size=0.5, max_speed=speed, euler_dt=1.0)
        return [slow] if speed < 300 else []

    fast = SimpleNamespace(name="fast", size=2.0, max_speed=1e4, euler_dt=1.0)
    got = switching.settle([fast], size=lambda s: s.size, given=(), note=lambda *a: None,
                           retry=retry)
    assert got.name == "slow" and asked == [500.0, 200.0]
    # not limited by the sample time (fails even as dt -> 0): no retry, the design as found
    asked.clear()
    stuck = SimpleNamespace(name="stuck", size=2.0, max_speed=1e4, euler_dt=1.0)
    got = switching.settle([stuck], size=lambda s: s.size, given=(), note=lambda *a: None,
                           retry=retry)
    assert got is stuck and asked == []
    # ... unless its nominal loop's Euler step is unstable at the sample time (dc_motor, boost):
    # that loop is too fast for dt however the argument fails
    unstable = SimpleNamespace(name="stuck", size=2.0, max_speed=1e4, euler_dt=3e-4)
    got = switching.settle([unstable], size=lambda s: s.size, given=(), note=lambda *a: None,
                           retry=retry)
    assert asked == [500.0, 200.0] and got.name == "slow"


@pytest.mark.slow
def test_the_search_picks_gamma_and_delta_unless_given():
    """tank (its corpus spec sets neither): the stored pair is the chosen one and its
    certificate holds at the spec's sample time; a given gamma stays as given."""
    import ismpc_gen

    d = ismpc_gen.design("tank").record
    imp = d.data["certificate"]["implemented"]
    assert imp["holds"], imp["reason"]
    rows = [a for a in d.data["provenance"]["attempts"]
            if a["result"].startswith("implemented loop")]
    assert rows and "searched gamma and delta" in rows[-1]["result"]
    again = implemented.certificate(d.data)
    assert again["holds"] and again["sampled"]["level"] == pytest.approx(
        imp["sampled"]["level"], rel=1e-12)
    g = ismpc_gen.design("tank", gamma=0.5).record
    assert g.data["gains"]["gamma"] == 0.5
    assert "searched delta" in [a for a in g.data["provenance"]["attempts"]
                                if a["result"].startswith("implemented loop")][-1]["result"]


def test_a_loop_certified_only_as_dt_vanishes_keeps_the_records_pair(tree, monkeypatch):
    """When no sample time down to dt / 4^20 is certified (only the limit dt -> 0, where the
    step's rounding does not enter), the search keeps the record's pair: the limit's best pair
    (a tiny delta) is no better at any real sample time and makes the loop too stiff to
    simulate. The choice still says the limit holds (so the speed retries stay available)."""
    k = implemented.loop_data(tree)

    def limit_only(kk, dt):
        ok = dt == 0.0 and kk.delta < 1e-3 * k.delta
        return implemented.LoopLevel(dt, 0.0, 0.0, 1.0 if ok else 0.0, 0.0, ok,
                                     "" if ok else "the sampling error of s reaches gamma")

    monkeypatch.setattr(implemented, "at_sample_time", limit_only)
    got = switching.choose(k, float(tree["gains"]["sample_time"]))
    assert (got.gamma, got.delta) == (k.gamma, k.delta)
    assert not got.holds and got.continuous and got.max_dt == 0.0
    assert got.sampling_limited and "not even as dt -> 0" in got.text()
