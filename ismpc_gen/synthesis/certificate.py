"""A solution in physical coordinates, every LMI re-checked by :mod:`ismpc_gen.certify`,
as the :class:`~ismpc_gen.synthesis.records.Synthesis` record (with the certified set of
initial states and Theorem 1's switching terms)."""

from __future__ import annotations

import numpy as np

from .. import certify
from ..certify import LmiCheck
from .records import InvariantSet, Lemma1Certificate, Options, Synthesis, Theorem2Certificate
from .scaling import Context, euler_dt, phys_D, phys_K, phys_P, slab_dicts, surface
from .sdp import sym
from .theorem2 import young_weight


def assemble(bounds, ctx: Context, o: Options, eps, Kz, Dz, Wz, lam, Pz, eta0, eta):
    """Map a solution back to physical coordinates, re-check every LMI, build the record."""
    palm = bounds.palm
    h, n = ctx.h, ctx.n
    K = phys_K(ctx, Kz)
    D = phys_D(ctx, Dz)
    W = sym(Wz * np.outer(h, h))
    H = [K[i] @ W for i in range(len(K))]
    # K is recomputed from the stored (W, H) so the certificate and the gains agree exactly.
    K = [np.linalg.solve(W.T, x.T).T for x in H]
    P = phys_P(ctx, Pz)
    S = surface(ctx, Pz, o)
    slabs = slab_dicts(palm, K, D)
    l1 = certify.check_blocks(certify.lemma1_blocks(h, n, slabs, W, H, lam, o.decay_rate),
                              o.margin)
    t2 = certify.check_blocks(certify.theorem2_blocks(h, n, slabs, P, S, eta0, eta, eps,
                                                      form=o.form, rows=ctx.rows,
                                                      young=young_weight(o)), o.margin)
    inv = None
    ichecks: tuple[LmiCheck, ...] = ()
    if o.invariant_set:
        Pinv = np.linalg.inv(P)
        reach = np.minimum(-np.asarray(palm.lower, float), np.asarray(palm.upper, float))
        level = float(np.min(reach ** 2 / np.diag(Pinv))) * (1.0 - 1e-9)
        ichecks = certify.check_blocks(
            certify.invariant_blocks(h, palm.lower, palm.upper, P, level), o.margin)
        # a candidate whose P is not positive definite has no set (its checks fail): 0, not NaN
        max_abs = tuple(float(np.sqrt(level / P[k, k])) if level > 0.0 and P[k, k] > 0.0
                        else 0.0 for k in range(ctx.N))
        inv = InvariantSet(P=P, level=level, max_abs=max_abs, checks=ichecks)
    Sx = S[:, :n] @ ctx.E
    nS = float(np.linalg.norm(Sx, 2)) if Sx.size else 0.0
    alpha = tuple(0.0 if s.contains_origin else eps[s.index][1] * nS for s in palm.slabs)
    ups = tuple(eps[s.index][0] * nS for s in palm.slabs)
    fastest, dt = euler_dt(K, palm)
    syn = Synthesis(
        bounds=bounds, K=tuple(K), D=tuple(D), S=S, alpha=alpha, upsilon_coeff=ups,
        gamma=o.gamma, delta=o.delta,
        lemma1=Lemma1Certificate(W=W, H=tuple(H), lam=tuple(lam), checks=l1,
                                 decay_rate=o.decay_rate),
        theorem2=Theorem2Certificate(P=P, eta0=eta0, eta=tuple(eta), eps=tuple(eps), checks=t2,
                                     form=o.form, rows=ctx.rows, young=young_weight(o)),
        invariant_set=inv, scaling=h.copy(), margin=o.margin, sdp_count=0, solver="",
        attempts=(), max_speed=fastest, euler_dt=dt)
    return syn, tuple(l1) + tuple(t2) + tuple(ichecks)
