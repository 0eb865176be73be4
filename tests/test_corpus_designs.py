"""Corpus plants designed with default options, as ``ismpc-gen design NAME`` runs them.

Slow: each runs bounds and the full design search. Every design is checked as a user would
stake hardware on it: the verdict, the LMI re-check, the interval re-proof of its eps from
``system.dynamics``, the paper's form, and closed-loop runs of the real nonlinear plant from
starts on the edge of the certified set, which must stay in X x U.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
from test_c_closed_loop import check_single_precision_loop

from ismpc_gen import assemble, certify, derived, implemented, simulate, verdict

#: Six plants of different kinds: a hardening spring, a state-dependent input gain, a
#: one-state tank, Van der Pol, a pendulum with a first-order actuator (its implemented loop
#: certified at its own 5 ms since the cap on v of the s bound) and three coupled tanks (at its
#: own 1 s since the step integrates the drift of s). Measured: each designs in under two
#: minutes.
PLANTS = ("duffing", "cartpole_reduced", "tank", "vanderpol", "pendulum_actuator", "three_tank",
          # a user's plant (not in the corpus): its exact row x2' = (x1 - x2)/5 is stored with
          # the double 0.2, which certify's re-proof once refused
          str(Path(__file__).parent / "specs" / "heater.toml"),
          # a user's slow plant (a Norrbin ship, T = 40 s): designs only with the Lemma 1
          # decay in units of its own rate (omega ~ 0.08 per s)
          str(Path(__file__).parent / "specs" / "ship_norrbin.toml"),
          # a conical tank (the area grows with the level squared): its eps point t = 0.97 is
          # attained at a box vertex, and certify's proof refused it until the points of the
          # eps line were taken EPS_ROOM above the certified sups
          str(Path(__file__).parent / "specs" / "conical_tank.toml"),
          # a quadrotor's altitude with drag and a rotor lag (3 states)
          str(Path(__file__).parent / "specs" / "quad_altitude.toml"))


@pytest.mark.slow
@pytest.mark.parametrize("name", PLANTS)
def test_corpus_plant_designs_as_certified_ismpc_with_defaults(name, tmp_path):
    from ismpc_gen.bounds import compute_bounds
    from ismpc_gen.model import build_palm
    from ismpc_gen.pipeline import synthesize
    from ismpc_gen.spec import load_spec

    syn = synthesize(compute_bounds(build_palm(load_spec(name))))
    assert syn.bounds.mode == "certified" and syn.theorem2.form == "paper"
    d = assemble.proved(assemble.from_synthesis(syn))        # what `ismpc-gen design` stores
    checks = derived.check_record(d.data)
    proof = certify.prove(d.data)
    v = verdict.decide(d.data, checks, proof)             # what `ismpc-gen certify` says
    assert v.value == verdict.PLANT, v.reason
    assert d.data["certificate"]["verdict"]["value"] == v.value   # design never claims more
    assert d.data["certificate"]["theorem2"]["form"] == "paper"
    S = np.asarray(d.data["gains"]["S"])
    assert np.any(np.abs(S[:, :len(d.states)]) > 0), "S_x != 0: switching action exists"
    inv = syn.invariant_set
    n = len(d.states)
    for k in range(n):                     # along each state axis, on the set's edge
        x0 = np.zeros(n)
        x0[k] = 0.95 * d.invariant_set.axis_intercepts[k]    # on the axis, inside the set
        run = simulate.simulate(d, x0, t_end=10.0, physical=False)   # x0 in deviations
        assert run.left_region is None, (name, k, run.left_region)
        xbar = np.concatenate([run.final_state, run.final_input])
        assert xbar @ inv.P @ xbar < inv.level
    # the implemented-loop certificate is re-derived; where it holds at the spec's sample
    # time, sampled runs from its set (along each state axis) stay in X x U with V <= c
    assert all(c.ok for c in implemented.checks(d.data))
    imp = d.data["certificate"]["implemented"]
    if imp["holds"]:
        dt = float(d.data["gains"]["sample_time"])
        # a sample time that holds is never reported above the largest certified one (heater
        # held at 0.1 s with its largest recorded as 0: its limit dt -> 0 is not certified)
        assert imp["max_sample_time"] >= dt * (1 - 1e-9), (name, imp["max_sample_time"])
        for k in range(n):
            x0 = np.zeros(n)
            x0[k] = 0.95 * imp["sampled"]["axis_intercepts"][k]
            run = simulate.simulate(d, x0, t_end=2.0, mode="sampled", sample_time=dt,
                                    physical=False)
            assert run.left_region is None, (name, k, run.left_region)
            xb = np.hstack([run.x, run.u])
            P, c = implemented.loop_set(d.data)      # Theorem 2's P, or the sampled-data P_d
            assert float(np.max(np.einsum("ij,jk,ik->i", xb, P, xb))) <= c
        # the loop the firmware runs: the single-precision C step, compiled on the host
        check_single_precision_loop(d, tmp_path)


#: The other corpus plants that design on their own box (test above: duffing, cartpole_reduced,
#: tank, vanderpol, pendulum_actuator, three_tank). cstr and maglev get no design; ball_beam
#: and quadtank design only on a scaled box (ismpc-gen bench --only corpus records design's and
#: certify's verdicts for all 14).
AGREE = ("attitude_tanh", "boost", "dc_motor", "flexible_joint")


@pytest.mark.slow
@pytest.mark.parametrize("name", AGREE)
def test_design_and_certify_give_the_same_verdict(name, tmp_path):
    """`design` stores the verdict of certify's own interval proof: certify (LMIs, record,
    spec text, every derived field, the interval proof) gives the same on the stored record.
    Where the implemented loop is certified at the spec's sample time, the single-precision
    C step closes the loop on the plant from that set (``test_c_closed_loop``)."""
    import ismpc_gen

    d = ismpc_gen.design(name).record                  # the API's pipeline, as the CLI's
    again = verdict.decide(d.data, derived.check_record(d.data), certify.prove(d.data))
    assert d.data["certificate"]["verdict"]["value"] == again.value, again.reason
    if d.data["certificate"]["implemented"]["holds"]:
        check_single_precision_loop(d, tmp_path)


@pytest.mark.slow
def test_the_step_holds_a_fast_input_loop_where_euler_leaves_the_box():
    """dc_motor's input loop is fast for its 1 ms (G_i dt = -2.3 .. -6.1): the step's update of
    u weighted by gains.input_hold (H_i = phi(G_i dt)) keeps sampled runs from the ideal
    certified set's axes in X x U, while the same record with forward Euler (no input_hold)
    leaves the box (measured: within 7 samples)."""
    import copy

    import ismpc_gen
    from ismpc_gen import design as design_mod

    d = ismpc_gen.design("dc_motor").record
    dt = float(d.data["gains"]["sample_time"])
    fast = [float(np.min(np.linalg.eigvals(np.asarray(K, float)[:, len(d.states):]).real)) * dt
            for K in d.data["gains"]["K"]]
    assert min(fast) < -2.0, fast                      # Euler's |1 + dt G| > 1 on some slab
    euler = copy.deepcopy(d.data)
    del euler["gains"]["input_hold"]
    plain = design_mod.from_dict(euler)
    left = 0
    for k in range(len(d.states)):
        x0 = np.zeros(len(d.states))
        x0[k] = 0.9 * d.invariant_set.axis_intercepts[k]
        run = simulate.simulate(d, x0, t_end=0.2, mode="sampled", sample_time=dt)
        assert run.left_region is None, (k, run.left_region)
        assert float(np.max(np.abs(run.x[-1]) / np.asarray(d.data["region"]["upper"][:len(
            d.states)], float))) < 0.05, run.x[-1]
        left += simulate.simulate(plain, x0, t_end=0.2, mode="sampled",
                                  sample_time=dt).left_region is not None
    assert left >= 1, "forward Euler stayed in the box: the test shows nothing"
