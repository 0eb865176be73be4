"""The sampled-data Lyapunov matrix ``P_d`` of the implemented loop (design.json
``certificate.sampled_lyapunov``), solved at the spec's sample time.

Theorem 2's ``P`` is tied to the sliding surface (``S = R2^T P``, the paper's form), so the
decrease of ``V`` it proves for the ideal sliding motion can be tiny (1e-5/s on dc_motor, three_tank
and attitude_tanh, measured), and every perturbation of the implemented loop must fit under it.
Once the gains and ``S`` are fixed, the loop the generated step closes over one sample is, on
slab ``i``, the exact one-sample map ``z_{k+1} = Phi_i xbar_k + phi_i + Pi Gamma_i e_i(xbar_k) -
R2 S_u^-1 s_k + eps_k`` (:func:`ismpc_gen.implemented.one_sample_map`), and nothing ties the
Lyapunov matrix of *its* argument to ``S``. So this module looks for ``P_d`` with

``V_d(Phi_i xbar + phi_i + Pi Gamma_i e) <= (1 - nu dt) V_d(xbar)``

on every slab, for every PALM error the slab's eps admit (the S-procedure of
:func:`ismpc_gen.implemented.decay_terms`, with multipliers of its own), and the largest ``nu``
found by bisection. Among the solutions at that ``nu`` it takes the roundest in box-scaled
coordinates (``I <= P_z <= t I``, ``t`` minimised), so the box-inscribed level set is as large as
the decay allows. The implemented-loop argument then runs with ``P_d`` in place of ``P``
(:func:`ismpc_gen.implemented.loop_data`, ``lyapunov="sampled"``); ``certify`` re-derives every
decrease from the stored ``P_d`` and multipliers by eigenvalues, so nothing here is trusted.

cvxpy stays in this module: the result is a :class:`~ismpc_gen.synthesis.records.SampledLyapunov`
of numpy arrays.
"""

from __future__ import annotations

import math

import numpy as np

from .. import implemented
from .records import SampledLyapunov
from .sdp import Solver, sym

#: Geometric bisection steps of the decay rate nu in (0, 1/dt).
BISECTION_STEPS = 12
#: The least decay tried, as a fraction of 1/dt (below it the loop counts as not contracting).
NU_FLOOR = 1e-7
#: Shares of the largest decay also solved for (:func:`solve`).
BACK_OFF = (0.98, 0.9)
#: Strictness of every block: ``<= -STRICT dt I`` (box-scaled, ``P_z >= I``), so the eigenvalue
#: re-check of the stored, rounded solution keeps a decrease.
STRICT = 1e-4


def _problem(k: implemented.LoopData, dt: float, nu: float, slabs: tuple[int, ...]):
    """The SDP at decay ``nu``: variables ``P_z``, the multipliers per slab, the bound ``t``."""
    import cvxpy as cp

    sd = k.sampled
    N = sd.h.size
    Pz = cp.Variable((N, N), symmetric=True)
    t = cp.Variable()
    cons = [Pz >> np.eye(N), Pz << t * np.eye(N)]
    etas: dict[int, list] = {}
    for i in slabs:
        m = sd.models[i]
        terms = implemented.decay_terms(sd, m, implemented.one_sample_map(sd, m, dt), dt)
        if terms is None:               # an origin slab with an offset: no homogeneous V decays
            return None
        L, J, Ms = terms
        eta = [cp.Variable(nonneg=True) for _ in Ms]
        block = L.T @ Pz @ L - (1.0 - dt * nu) * (J.T @ Pz @ J)
        for e, M in zip(eta, Ms):
            block = block + dt * e * M
        cons.append(sym(block) << -STRICT * dt * np.eye(L.shape[1]))
        etas[i] = eta
    return cp.Problem(cp.Minimize(t), cons), Pz, etas


def _solve_at(k, dt, nu, slabs, solver: Solver):
    got = _problem(k, dt, nu, slabs)
    if got is None:
        return None
    prob, Pz, etas = got
    status = solver.solve(prob)
    if status not in ("optimal", "optimal_inaccurate") or Pz.value is None:
        return None
    if any(e.value is None for es in etas.values() for e in es):
        return None
    return (0.5 * (np.asarray(Pz.value, float) + np.asarray(Pz.value, float).T),
            {i: tuple(max(0.0, float(e.value)) for e in es) for i, es in etas.items()})


def _record(k: implemented.LoopData, dt: float, nu: float, Pz: np.ndarray,
            etas: dict[int, tuple[float, ...]]) -> SampledLyapunov:
    h = k.sampled.h
    P = Pz / np.outer(h, h)
    # slabs left out of the solve (they do not meet the set) keep zero multipliers
    eta = tuple(etas.get(i, (0.0,) * len(m.eta)) for i, m in enumerate(k.sampled.models))
    return SampledLyapunov(P=0.5 * (P + P.T), eta=eta, sample_time=float(dt), decay=float(nu))


def _verified(tree: dict, sl: SampledLyapunov) -> bool:
    """The stored ``P_d`` re-checked as ``certify`` will: every slab that meets its set
    decreases ``V_d`` over one sample (eigenvalues, :func:`ismpc_gen.implemented.loop_data`)."""
    work = dict(tree)
    work["certificate"] = dict(tree["certificate"], sampled_lyapunov=sl.record())
    try:
        kd = implemented.loop_data(work, precision=None, lyapunov="sampled")
    except (ValueError, np.linalg.LinAlgError):
        return False
    return all(kd.slabs[i].mu > 0.0 for i in kd.in_set)


def solve(tree: dict, solver: Solver):
    """Candidates ``P_d`` for the design record ``tree`` at the spec's sample time: at the
    largest one-sample decay found, then at the shares :data:`BACK_OFF` of it (the
    implemented-loop argument's margin was measured not to be monotone in the decay:
    cartpole_reduced holds at 0.98 of it and not at 1 or 0.9); empty when the loop the step closes
    does not contract at that sample time on some slab (e.g. the Euler step of a fast input
    loop is unstable there). Tried on every slab first, then on the slabs that meet Theorem
    2's set (kept only when ``P_d``'s own set meets no other slab). A generator: the shares
    are solved only when the caller asks for them (:func:`ismpc_gen.switching.tune` stops at
    the first that holds)."""
    dt = float(tree["gains"]["sample_time"])
    if dt <= 0.0:
        return
    try:
        k = implemented.loop_data(tree, precision=None)
    except (KeyError, ValueError, TypeError, IndexError, np.linalg.LinAlgError):
        return
    every = tuple(range(len(k.slabs)))
    for slabs in dict.fromkeys((every, k.in_set)):
        lo = NU_FLOOR / dt
        best = _solve_at(k, dt, lo, slabs, solver)
        if best is None:
            continue
        hi, best_nu = 1.0 / dt, lo
        for _ in range(BISECTION_STEPS):
            mid = math.sqrt(best_nu * hi)
            got = _solve_at(k, dt, mid, slabs, solver)
            if got is None:
                hi = mid
            else:
                best, best_nu = got, mid
        sl = _record(k, dt, best_nu, *best)
        if not _verified(tree, sl):
            continue
        yield sl
        for share in BACK_OFF:      # the argument's margin is not monotone in the decay
            got = _solve_at(k, dt, share * best_nu, slabs, solver)
            if got is not None:
                alt = _record(k, dt, share * best_nu, *got)
                if _verified(tree, alt):
                    yield alt
        return
