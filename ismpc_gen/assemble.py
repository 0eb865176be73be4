"""The design stage's record: a :class:`~ismpc_gen.synthesis.Synthesis` assembled into the
:class:`~ismpc_gen.design.Design` record (:func:`from_synthesis`: its primary data, then the
derived part by :func:`ismpc_gen.derived.fill`), and its verdict decided by ``certify``'s own
interval proof (:func:`proved`).

The record module :mod:`ismpc_gen.design` stays below the checker (``certify`` walks trees
with its :func:`~ismpc_gen.design.lookup`); assembling a record needs the checker's derivations
(:mod:`ismpc_gen.derived`, :mod:`ismpc_gen.verdict`, :mod:`ismpc_gen.prove`), so it lives
here, above them. :mod:`ismpc_gen.switching` assembles each candidate the search tunes the
same way, so the certificate chosen for is the one stored.
"""

from __future__ import annotations

import json

from . import __version__
from .design import SCHEMA, Design, dumps, from_dict, lookup_or

__all__ = ["from_synthesis", "proved"]


def _versions() -> dict:
    import importlib.metadata as md

    out = {}
    for pkg in ("casadi", "clarabel", "cvxpy", "numpy", "python-flint", "piqp", "scipy", "scs",
                "sympy"):
        try:
            out[pkg] = md.version(pkg)
        except md.PackageNotFoundError:  # pragma: no cover - all are dependencies
            out[pkg] = None
    return out


def _integrand(slabs: list, syn, n: int, dt: float) -> dict:
    """``gains.input_hold``, ``gains.integrand_dM`` / ``integrand_dc``: per slab, the step's
    hold of its input loop and the drift of ``s`` it leaves, both at the spec's sample time.

    - ``H_i = phi(G_i dt)`` (:func:`ismpc_gen.implemented.input_hold`): the step updates ``u``
      by ``dt (H_i (K_i xbar + D_i) - switching)``, the input's own loop ``udot = G_i u + ...``
      integrated exactly over a sample. Forward Euler (``H = I``) is unstable once ``|1 + dt
      lambda(G_i)| > 1``: dc_motor's ``G dt`` is -6.1 at its 1 ms, and its Euler loop left
      the box within 7 samples where this one converges.
    - ``dM_i``, ``dc_i``: the drift of ``s`` per unit time over one sample of the PALM under
      that law (:func:`ismpc_gen.implemented.one_sample_drift`), which the step's integral
      term then integrates along with ``M_i xbar + c_i``: on each slab's PALM without error,
      ``s`` stays where it was over a sample, instead of drifting by ``O(dt^2)`` under the
      rectangle rule (measured on three_tank at its 1 s: the sampling error of ``s`` 162 ->
      8.8, the implemented loop's edge/room 1.24 -> 0.17).

    Empty at ``dt = 0``."""
    import numpy as np

    from .implemented import input_hold, one_sample_drift
    from .reference import step_gains

    if not dt > 0.0:
        return {}
    S = np.asarray(syn.S, float)
    hold, dM, dc = [], [], []
    for i, sl in enumerate(slabs):
        A = np.asarray(sl["A"], float)
        B = np.asarray(sl["B"], float).reshape(n, -1)
        K, D = np.asarray(syn.K[i], float), np.asarray(syn.D[i], float)
        H = input_hold(K[:, n:], dt)
        Ks, Ds = step_gains(H, K, D)
        L, l = one_sample_drift(A.reshape(n, n), B, np.asarray(sl["C"], float).reshape(n),
                                K, D, S[:, :n], dt, step=(Ks, Ds, S[:, n:]))
        hold.append(H.tolist())
        dM.append(L.tolist())
        dc.append(l.tolist())
    return {"input_hold": hold, "integrand_dM": dM, "integrand_dc": dc}


def from_synthesis(syn) -> Design:
    """Assemble the design record from a :class:`~ismpc_gen.synthesis.Synthesis`: its primary
    data from the synthesis, then its derived part by :func:`ismpc_gen.derived.fill` (what
    ``certify`` re-derives and compares, field by field)."""
    from . import derived
    from . import verdict as verdict_mod
    from .bounds import bounds_to_dict

    bounds = syn.bounds
    palm = bounds.palm
    spec = palm.spec
    opts = spec.design
    tree = bounds_to_dict(bounds)
    slabs = tree["slabs"]
    inv = syn.invariant_set
    data = {
        "schema": SCHEMA,
        "system": {
            "name": spec.name, "states": list(spec.states), "inputs": list(spec.inputs),
            "spec": spec.source, "spec_overrides": derived.overrides(spec),
            "parameters": [{"name": k, "expr": e} for k, e in spec.parameter_exprs],
            "dynamics": {s: t for s, t in zip(spec.states, spec.dynamics_text)},
            **({"units": dict(spec.units)} if spec.units else {}),
            **({"time_unit": spec.time_unit} if getattr(spec, "time_unit", "") else {}),
            **({"equilibrium": dict(spec.equilibrium)} if getattr(spec, "equilibrium", ())
               else {}),
        },
        "region": tree["region"],
        "partition": {"theta": palm.theta, "breakpoints": palm.breakpoints,
                      **({"directions": [{"index": int(j), "along": palm.names[j],
                                          "breakpoints": [float(v) for v in b]}
                                         for j, b in palm.directions]}
                         if palm.directions else {})},
        "slabs": slabs,
        "bounds": {"mode": bounds.mode, **tree["bounds"],
                   "split": getattr(bounds, "split", None),
                   "weight": getattr(bounds, "weight", None),
                   "tolerance": getattr(bounds, "tolerance", None),
                   "tradeoff": [list(p) for p in bounds.tradeoff]},
        "gains": {"K": list(syn.K), "D": list(syn.D), "S": syn.S, "gamma": syn.gamma,
                  "delta": syn.delta, "sample_time": opts.sample_time,
                  **_integrand(slabs, syn, len(spec.states), float(opts.sample_time))},
        "certificate": {
            "scaling": syn.scaling, "margin": syn.margin,
            "lemma1": {"W": syn.lemma1.W, "H": list(syn.lemma1.H),
                       "lambda": list(syn.lemma1.lam), "decay_rate": syn.lemma1.decay_rate},
            "theorem2": {"P": syn.theorem2.P, "eta0": syn.theorem2.eta0,
                         "form": syn.theorem2.form,
                         "young_weight": syn.theorem2.young,
                         "rows": None if syn.theorem2.rows is None else list(syn.theorem2.rows),
                         "eta": [list(e) if e is not None else None for e in syn.theorem2.eta],
                         "eps": [list(e) for e in syn.theorem2.eps]},
            "verdict": {"value": verdict_mod.at_design(bounds.mode).value},
            "invariant_set": None if inv is None else {},
            **({"sampled_lyapunov": syn.sampled_lyapunov.record()}
               if getattr(syn, "sampled_lyapunov", None) is not None else {}),
        },
        "provenance": {
            "tool": "ismpc-gen", "tool_version": __version__, "solver": syn.solver,
            "versions": _versions(),
            "max_speed": syn.max_speed, "euler_dt": syn.euler_dt,
            "attempts": [a.record() for a in syn.attempt_rows] if syn.attempt_rows
            else list(syn.attempts),
            "region_search": None if not syn.region_rows else {
                "rule": "uniform", "trigger": str(opts.region), "scale": syn.region_scale,
                "probes": [r.record() for r in syn.region_rows]},
            "search": None if not syn.attempt_rows else {
                "lemma1": syn.lemma1_label, "eps": syn.eps_label, "eps_scale": syn.eps_scale},
            "options": {k: getattr(opts, k) for k in sorted(vars(opts))},
        },
    }
    tree = derived.fill(json.loads(dumps(data)))
    return from_dict(json.loads(dumps(tree)))


def proved(record: Design, progress=None) -> Design:
    """The record with its verdict decided by ``certify``'s own interval proof.

    A fresh design in mode "certified" claims "certified for the plant" only if the proof
    ``ismpc-gen certify`` runs (:func:`ismpc_gen.prove.design_proof`: the same rows, budget and
    cap) holds on it; otherwise its stored verdict is "not certified", with a reason that says
    the proof did not close (``certify DIR`` names the slab and what to do). So ``design`` never
    claims what ``certify`` refutes. Explicit or sampled eps ("certified for the given eps
    only") are not claimed as bounds, so they are not proved here.

    Returns
    -------
    Design
        ``record`` itself when the proof holds (or is not needed), else a new record.
    """
    from . import derived
    from . import verdict as verdict_mod
    from .prove import design_proof

    if lookup_or(record.data, "certificate.verdict.value") != verdict_mod.PLANT:
        return record
    rows = design_proof(record.data, progress=progress)
    if all(r.ok for r in rows):
        return record
    tree = json.loads(dumps(record.data))
    tree["certificate"]["verdict"] = {"value": verdict_mod.NOT_CERTIFIED}
    return from_dict(json.loads(dumps(derived.fill(tree))))
