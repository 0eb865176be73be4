"""Monte Carlo: deterministic starts, parallel == serial, soundness failures are shown."""

from __future__ import annotations

import copy
import json
import math

import numpy as np
import pytest
from test_simulate import pendulum

from ismpc_gen import design as design_mod
from ismpc_gen import montecarlo as mc
from ismpc_gen.errors import InputError


def _inflated(design, factor):
    """The same design with its 'certified' level multiplied: an unsound certificate."""
    data = copy.deepcopy(design.data)
    data["certificate"]["invariant_set"]["level"] *= factor
    return design_mod.from_dict(data)


def test_starts_are_deterministic_and_where_they_claim():
    d = pendulum()
    a, src = mc.draw_starts(d, 41, seed=7)
    b, _ = mc.draw_starts(d, 41, seed=7)
    c, _ = mc.draw_starts(d, 41, seed=8)
    assert np.array_equal(a, b) and not np.array_equal(a, c)
    assert src.count("certified") == 20 and src.count("box") == 21
    inv = d.data["certificate"]["invariant_set"]
    P = np.array(inv["P"])
    cert = a[np.array(src) == "certified"]
    assert np.all(np.einsum("ki,ij,kj->k", cert, P, cert) <= inv["level"])
    assert np.any(np.abs(cert[:, 2]) > 1.0)        # the u(0) component is sampled too
    box = a[np.array(src) == "box"]
    assert np.all(box[:, :2] >= d.lower[:2]) and np.all(box[:, :2] <= d.upper[:2])
    assert np.all(box[:, 2] == 0.0)
    assert np.array_equal(mc.inside_certified_set(d, cert), np.ones(len(cert), bool))


def test_no_certified_set_draws_over_the_box(pendulum_design):
    starts, src = mc.draw_starts(pendulum_design, 10)
    assert set(src) == {"box"} and starts.shape == (10, 3)
    assert not mc.inside_certified_set(pendulum_design, starts).any()


@pytest.mark.slow
def test_parallel_equals_serial_and_inside_starts_converge():
    d = pendulum()
    serial = mc.run(d, samples=12, seed=1, workers=1, t_end=6.0)
    parallel = mc.run(d, samples=12, seed=1, workers=2, t_end=6.0)
    assert serial.outcomes == parallel.outcomes
    assert np.array_equal(serial.starts, parallel.starts)
    np.testing.assert_array_equal(serial.converged_time, parallel.converged_time)
    assert mc.summary_bytes(serial) == mc.summary_bytes(parallel)
    fr = serial.fractions()
    assert fr["inside"]["count"] >= 6
    assert fr["inside"]["converged_fraction"] == 1.0 and serial.sound
    assert fr["all"]["count"] == 12
    assert fr["inside"]["count"] + fr["outside"]["count"] == 12
    # Outcomes agree with the per-run fields.
    for k, o in enumerate(serial.outcomes):
        assert (o == "left") == (not math.isnan(serial.left_time[k]))
        assert (o == "converged") == (not math.isnan(serial.converged_time[k]))


def test_a_failure_inside_the_certified_set_is_listed_not_hidden(tmp_path):
    d = _inflated(pendulum(), 60.0)
    starts = np.array([[math.radians(82.0), 0.0, 0.0], [0.05, 0.0, 0.0]])
    res = mc.run(d, starts=starts, workers=1, t_end=3.0)
    assert res.inside.all()
    assert res.outcomes == ("left", "converged")
    assert not res.sound
    fails = res.failures_inside()
    assert [f["index"] for f in fails] == [0]
    assert fails[0]["start"] == pytest.approx(list(starts[0]))
    assert fails[0]["bound"] == "x1 upper" and fails[0]["left_time"] > 0
    text = "\n".join(res.lines())
    assert "SOUNDNESS FAILURE: 1 start(s) inside the certified set left X x U" in text
    assert "#0 [1.43117, 0, 0]: left at t=" in text
    paths = mc.write_outputs(res, d, tmp_path)
    tree = json.loads(paths["summary"].read_text())
    assert tree["soundness_failures"][0]["index"] == 0
    assert tree["outcomes"] == {"converged": 1, "failed": 0, "left": 1, "stayed": 0}
    rows = paths["table"].read_text().splitlines()
    assert len(rows) == 3 and rows[1].split(",")[6] == "left"
    assert paths["scatter"].read_bytes()[:4] == b"\x89PNG"


def test_bad_arguments():
    d = pendulum()
    with pytest.raises(InputError, match=r"--samples: samples must be at least 1, got 0"):
        mc.run(d, samples=0)
    with pytest.raises(InputError, match=r"starts: starts must have 3 columns"):
        mc.run(d, starts=np.zeros((2, 2)))
    with pytest.raises(InputError, match=r"--workers: workers must be at least 1"):
        mc.run(d, samples=2, workers=0)


@pytest.mark.slow
@pytest.mark.parametrize("name", ["chua", "pendulum"])
def test_committed_design_is_sound_on_a_small_sample(name):
    from test_simulate import real_design

    d = real_design(name)
    res = mc.run(d, samples=16, seed=0, workers=2, t_end=30.0)
    assert res.sound, "\n".join(res.lines())


def test_batch_and_per_start_integration_agree_on_outcomes():
    """The same starts, integrated all at once (batchsim) and one at a time by LSODA: the same
    outcome, face and (to the integrators' accuracy) the same times."""
    d = _inflated(pendulum(), 3.0)          # some certified-set starts leave: every outcome
    starts, _ = mc.draw_starts(d, 16, seed=3)
    batch = mc.run(d, starts=starts, workers=1, t_end=6.0)
    per = mc.run(d, starts=starts, workers=1, t_end=6.0, method="LSODA")
    assert batch.method == "batch" and per.method == "LSODA"
    assert batch.outcomes == per.outcomes
    assert set(batch.outcomes) >= {"converged", "left"}
    assert batch.left_bound == per.left_bound
    for a, b in ((batch.left_time, per.left_time), (batch.converged_time, per.converged_time),
                 (batch.sliding_time, per.sliding_time)):
        np.testing.assert_array_equal(np.isnan(a), np.isnan(b))
        np.testing.assert_allclose(a[~np.isnan(a)], b[~np.isnan(b)], rtol=1e-4, atol=1e-6)


def test_a_batch_start_does_not_depend_on_its_batch():
    """Each start has its own step size: alone, in a different order or in a smaller batch,
    its row is the same to the bit."""
    from ismpc_gen import batchsim
    from ismpc_gen import simulate as sim

    d = pendulum()
    starts, _ = mc.draw_starts(d, 6, seed=5)
    plant = sim.Plant(d)
    _, _, tol = sim.horizon_and_tolerances(d, 4.0, None, None, 1e-8, 1e-10)
    whole = batchsim.run_batch(d, plant, starts, 4.0, tol)
    order = [4, 1, 5]
    part = batchsim.run_batch(d, plant, starts[order], 4.0, tol)
    alone = batchsim.run_batch(d, plant, starts[2:3], 4.0, tol)
    assert [whole[k] for k in order] == part and whole[2] == alone[0]
    assert all(r.steps > 0 for r in whole)


def test_draws_are_prefixes_of_larger_draws():
    d = pendulum()
    small, src_small = mc.draw_starts(d, 9, seed=2)
    big, src_big = mc.draw_starts(d, 40, seed=2)
    assert np.array_equal(small, big[:9]) and src_small == src_big[:9]


def test_clopper_pearson_bound():
    from scipy.stats import binom

    assert mc.clopper_pearson_upper(0, 100) == pytest.approx(1 - 0.05 ** (1 / 100), rel=1e-12)
    assert mc.clopper_pearson_upper(0, 100) < 3 / 100            # the rule of three, above
    assert mc.clopper_pearson_upper(1, 10) == pytest.approx(0.39416, abs=1e-5)
    assert mc.clopper_pearson_upper(5, 5) == 1.0
    for k, n in ((0, 7), (2, 50), (9, 20)):   # the bound is where k or fewer has prob. 5%
        assert binom.cdf(k, n, mc.clopper_pearson_upper(k, n)) == pytest.approx(0.05)
    with pytest.raises(ValueError):
        mc.clopper_pearson_upper(3, 2)


def test_the_count_rule_is_a_function_of_step_counts():
    assert mc.plan_count(40 * 5000, 40, 200, 2_000_000) == 200
    assert mc.plan_count(40 * 25000, 40, 200, 2_000_000) == 80
    assert mc.plan_count(40 * 10 ** 6, 40, 200, 2_000_000) == 40          # never below the pilot
    assert mc.plan_count(123, 40, 30, 1) == 30                            # the pilot is all
    counts = [mc.plan_count(40 * w, 40, 1000, 10 ** 6) for w in range(100, 5000, 37)]
    assert counts == sorted(counts, reverse=True)                         # more work, fewer
    assert all(c % mc.COUNT_STEP == 0 for c in counts)


def test_a_sampled_run_counts_its_samples():
    """The work of a sampled run is its samples times SAMPLE_WORK (it was 0: the count rule
    saw no work and ran every start); a continuous run's is its steps."""
    assert mc.run_work({"steps": 812, "nfev": 5000}) == 812
    assert mc.run_work({"samples": 2201}) == 2201 * mc.SAMPLE_WORK
    d = pendulum()
    assert mc.predicted_work(d, "continuous", 10.0) is None
    assert mc.predicted_work(d, "sampled", 0.5) == 501 * mc.SAMPLE_WORK          # dt 1e-3
    assert mc.predicted_work(d, "sampled", 0.5, sample_time=0.01) == 51 * mc.SAMPLE_WORK


def test_the_pilot_of_a_sampled_study_fits_the_budget():
    """A sampled start's work is known before it runs (at most its horizon's samples): the
    pilot is cut to what the budget allows, never below one count step, so a study of long
    sampled starts takes a bounded share of the budget (three_tank ran all 200 starts)."""
    budget = mc.REPORT_BUDGET
    assert mc.pilot_count(200, budget) == mc.PILOT
    assert mc.pilot_count(30, budget) == 30
    for samples in (11, 201, 2201, 5001, 20001, 10 ** 6):
        per = samples * mc.SAMPLE_WORK
        first = mc.pilot_count(mc.REPORT_SAMPLES, budget, per)
        assert first % mc.COUNT_STEP == 0 and mc.COUNT_STEP <= first <= mc.PILOT
        assert first * per <= budget or first == mc.COUNT_STEP
        # the count the pilot's work allows: within the budget (or the pilot itself)
        count = mc.plan_count(first * per, first, mc.REPORT_SAMPLES, budget)
        assert count * per <= budget or count == first
        assert count == mc.plan_count(first * per, first, mc.REPORT_SAMPLES, budget)


def test_a_budgeted_sampled_study_stays_within_its_budget():
    """The planned count of a sampled study is bounded by the budget, from counts only: the
    same starts and outcomes on every run, the first ones of the draw."""
    d = pendulum()
    t_end = 0.2                                            # 201 samples of 1 ms per start
    per = mc.predicted_work(d, "sampled", t_end)
    budget = 30 * per
    res = mc.run(d, samples=60, seed=4, workers=1, t_end=t_end, mode="sampled",
                 method="LSODA", budget=budget)
    assert res.pilot == mc.COUNT_STEP and res.samples == mc.COUNT_STEP
    assert 0 < res.work <= budget and res.work <= res.samples * per
    again = mc.run(d, samples=60, seed=4, workers=1, t_end=t_end, mode="sampled",
                   method="LSODA", budget=budget)
    assert mc.summary_bytes(again) == mc.summary_bytes(res) and again.work == res.work
    full = mc.draw_starts(d, 60, seed=4)[0]
    assert np.array_equal(res.starts, full[:res.samples])
    text = res.count_text()
    assert f"a sample of the sampled loop counts as {mc.SAMPLE_WORK} steps" in text
    assert f"the first {mc.COUNT_STEP} (not {mc.PILOT}:" in text
    assert res.leave_bound()["count"] == mc.COUNT_STEP // 2


def test_a_budgeted_study_runs_the_first_starts_of_its_draw():
    d = pendulum()
    full = mc.run(d, samples=60, seed=4, workers=1, t_end=3.0)
    res = mc.run(d, samples=60, seed=4, workers=1, t_end=3.0, budget=1)
    assert res.samples == mc.PILOT and res.requested == 60 and res.budget == 1
    assert np.array_equal(res.starts, full.starts[:mc.PILOT])
    assert res.outcomes == full.outcomes[:mc.PILOT]
    again = mc.run(d, samples=60, seed=4, workers=1, t_end=3.0, budget=1)
    assert mc.summary_bytes(again) == mc.summary_bytes(res)
    roomy = mc.run(d, samples=60, seed=4, workers=1, t_end=3.0, budget=10 ** 9)
    assert roomy.samples == 60 and mc.summary_bytes(roomy) != mc.summary_bytes(full)  # budget
    assert roomy.outcomes == full.outcomes
    text = "\n".join(res.lines())
    assert f"Count rule: at most 60 starts within 1 integrator steps; the first {mc.PILOT}" in text
    b = res.leave_bound()
    assert b["count"] == mc.PILOT // 2 and b["left"] == 0
    assert f"at most {100 * mc.clopper_pearson_upper(0, b['count']):.3g}%" in text
