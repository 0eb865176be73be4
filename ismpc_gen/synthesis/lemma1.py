"""Lemma 1 (eq. ``lemmaf``) and Algorithm 1 (the offsets D_i), box-scaled.

Lemma 1 is solved for fixed offsets (:func:`solve`: ``W_z >= I`` or a bounded condition
number, every LMI ``<= -margin I``, or its phase 1); Algorithm 1 (:func:`stage`) tries D = 0
first and then alternates a convex offset step (W fixed, the primal S-procedure form linear in
``(H_i, D_i, tau)``) with Lemma 1. Also the design constraints on (W, H) (``gain_bound``,
``input_speed``, ``speed_limit``), Lemma 1 for fixed gains, and the variants the design search
tries (:data:`LEMMA1_VARIANTS`, :func:`variants`)."""

from __future__ import annotations

from dataclasses import replace

import numpy as np

from .. import certify
from ..errors import InputError
from .records import Options
from .scaling import Context, check_table, phys_D, slab_dicts
from .sdp import Solver, affine_block, affine_map, bmat, neg, reshape11, sym, sym_of, sym_var


def _block(ctx: Context, i: int, W, Hi, li, Di, decay: float, tau_form: bool = False):
    """Lemma 1's block of slab i (scaled, eq. ``lemmaf``); numbers give a numpy array.

    ``tau_form``: W is a constant, D an expression, ``li`` is tau (primal S-procedure form).
    """
    import cvxpy as cp

    N = ctx.N
    AW = ctx.R1 @ ctx.Abar[i] @ W + ctx.R2 @ Hi
    Om = AW + AW.T + 2.0 * decay * W
    if i == ctx.origin:
        return Om
    numeric = isinstance(W, np.ndarray) and isinstance(Hi, np.ndarray) and \
        isinstance(Di, np.ndarray) and not isinstance(li, cp.Expression)
    c = np.concatenate([ctx.Cz[i], Di]).reshape(N, 1) if isinstance(Di, np.ndarray) else \
        cp.reshape(cp.hstack([ctx.Cz[i], Di]), (N, 1), order="C")
    f = ctx.f[i]
    Wq = (W @ ctx.q[i]).reshape(N, 1) if isinstance(W, np.ndarray) else \
        cp.reshape(W @ ctx.q[i], (N, 1), order="C")
    if tau_form:
        top = Om - li * (Wq @ Wq.T)
        off = c - li * f * Wq
        corner = -li * (f * f - 1.0)
    else:
        top = Om - li * (c @ c.T)
        off = Wq - li * f * c
        corner = li * (1.0 - f * f)
    corner = np.array([[float(corner)]]) if numeric else reshape11(corner)
    return bmat([[top, off], [off.T, corner]])


def cp_blocks(ctx: Context, W, H, lam, D, decay: float, tau_form: bool = False):
    """cvxpy Lemma 1 blocks (scaled), one per slab, in slab order (eq. ``lemmaf``).

    ``tau_form``: W is a constant, D an expression, lam holds tau (primal S-procedure form).
    """
    return [_block(ctx, i, W, H[i], lam[i], D[i], decay, tau_form)
            for i in range(len(ctx.Abar))]


def design_constraints(ctx: Context, W, H, o: Options):
    """gain_bound, input_speed and speed_limit constraints on (W, H) (scaled)."""
    import cvxpy as cp

    cons = []
    m = ctx.m
    for i in range(len(ctx.Abar)):
        if o.gain_bound is not None:
            g = float(o.gain_bound)
            cons.append(sym(cp.bmat([[g * g * np.eye(m), H[i]], [H[i].T, W]])) >> 0)
        if o.input_speed is not None:
            Hu = H[i] @ ctx.R2
            cons.append(sym(Hu + Hu.T) << -2.0 * float(o.input_speed) * (ctx.R2.T @ W @ ctx.R2))
        if o.speed_limit is not None:
            r = float(o.speed_limit)
            AW = ctx.R1 @ ctx.Abar[i] @ W + ctx.R2 @ H[i]
            cons.append(sym(cp.bmat([[-r * W, AW], [AW.T, -r * W]])) << 0)
    return cons


def solve(ctx: Context, Dz, o: Options, solver: Solver, *, phase1: bool = False):
    """Solve Lemma 1 for fixed scaled offsets; returns (status, Wz, Hz, lam, t)."""
    import cvxpy as cp

    N, m, L = ctx.N, ctx.m, len(ctx.Abar)
    w, W, basis = sym_var(N)
    nW, nH = len(basis), m * N
    hs = [cp.Variable(nH) for _ in range(L)]
    H = [cp.reshape(h, (m, N), order="F") for h in hs]
    lam = [cp.Variable(nonneg=True) for _ in range(L)]
    blocks = []
    for i in range(L):     # each block affine in (W, H_i, lam_i): see affine_map
        origin = i == ctx.origin
        F0, F = affine_map(
            lambda x, i=i, origin=origin: _block(
                ctx, i, sym_of(x[:nW], basis), x[nW:nW + nH].reshape((m, N), order="F"),
                0.0 if origin else float(x[-1]), Dz[i], o.decay_rate),
            nW + nH + (0 if origin else 1))
        xs = [w, hs[i]] + ([] if origin else [cp.reshape(lam[i], (1,), order="C")])
        blocks.append(affine_block(F0, F, cp.hstack(xs)))
    ms = 10.0 * o.margin
    if phase1:
        t = cp.Variable()
        cons = [W >> 0, cp.trace(W) == N]
        cons += [sym(b) << t * np.eye(b.shape[0]) for b in blocks]
        cons += [lam[i] >= 0 for i in range(L)]
        prob = cp.Problem(cp.Minimize(t), cons + design_constraints(ctx, W, H, o))
    else:
        t = None
        if o.condition_bound is None:      # W_z >= I: the legacy normalisation
            cons = [sym(W) >> np.eye(N)]
        else:                              # c I <= W_z <= I: a bounded condition number
            cons = [sym(W) >> float(o.condition_bound) * np.eye(N), sym(W) << np.eye(N)]
        cons += [neg(b, ms) for b in blocks]
        cons += [lam[i] >= ms for i in range(L) if i != ctx.origin]
        prob = cp.Problem(cp.Minimize(0), cons + design_constraints(ctx, W, H, o))
    status = solver.solve(prob)
    if w.value is None or any(h.value is None for h in hs):
        return status, None, None, None, None
    Hv = [np.asarray(h.value, float).reshape((m, N), order="F") for h in hs]
    lv = [None if i == ctx.origin else float(lam[i].value) for i in range(L)]
    return status, sym(sym_of(w.value, basis)), Hv, lv, \
        (None if t is None else float(t.value))


def _offset_step(ctx: Context, Wz: np.ndarray, o: Options, solver: Solver):
    """Algorithm 1, convex step: W fixed, LMIs linear in (H_i, D_i, tau_i); returns D_z."""
    import cvxpy as cp

    N, m, L = ctx.N, ctx.m, len(ctx.Abar)
    H = [cp.Variable((m, N)) for _ in range(L)]
    tau = [cp.Variable(nonneg=True) for _ in range(L)]
    Dv = [cp.Variable(m) for _ in range(L)]
    t = cp.Variable()
    blocks = cp_blocks(ctx, Wz, H, tau, Dv, o.decay_rate, tau_form=True)
    cons = [sym(b) << t * np.eye(b.shape[0]) for b in blocks]
    cons += [Dv[ctx.origin] == 0, t >= -1.0]
    for i, j in enumerate(ctx.mirror):
        if j is not None and j < i:
            cons.append(Dv[i] == -Dv[j])
    prob = cp.Problem(cp.Minimize(t), cons + design_constraints(ctx, Wz, H, o))
    solver.solve(prob)
    if Dv[0].value is None:
        return None
    return [np.asarray(d.value, float).reshape(m) for d in Dv]


def _initial_offsets(ctx: Context, o: Options, L: int):
    """Scaled offsets to start Algorithm 1 from, and how many offset-search rounds to run."""
    n, h = ctx.n, ctx.h
    if o.offsets is None:
        return [np.zeros(ctx.m) for _ in range(L)], 3
    if len(o.offsets) != L or any(len(d) != ctx.m for d in o.offsets):
        raise InputError(f"offsets must give {L} vectors of length {ctx.m}",
                         field="design.offsets")
    Dz = [np.asarray(d, float) / h[n:] for d in o.offsets]
    if np.any(Dz[ctx.origin] != 0):
        raise InputError("the origin slab's offset must be 0 (D_0 = 0, eq. surf)",
                         field="design.offsets")
    return Dz, 0


def stage(ctx: Context, palm, o: Options, solver: Solver, tick=lambda: None):
    """Algorithm 1 + Lemma 1: (ok, status, Wz, Hz, lam, Dz); ok means every LMI re-checked."""
    Dz, searches = _initial_offsets(ctx, o, len(palm.slabs))
    ok, status, Wz, Hz, lam = False, "not run", None, None, None
    for rnd in range(searches + 1):
        status, Wz, Hz, lam, _ = solve(ctx, Dz, o, solver)
        tick()
        ok = Wz is not None and all(
            c.ok for c in _checks(ctx, palm, Wz, Hz, lam, Dz, o))
        if ok or rnd == searches:
            break
        _, Wp, _, _, _ = solve(ctx, Dz, o, solver, phase1=True)
        if Wp is None:
            break
        Wn = Wp / max(np.linalg.eigvalsh(Wp)[0], 1e-12)
        newD = _offset_step(ctx, sym(Wn), o, solver)
        if newD is None:
            break
        Dz = newD
    return ok, status, Wz, Hz, lam, Dz


def gains(Wz: np.ndarray, Hz) -> list[np.ndarray]:
    """The scaled gains ``K_i = H_i W^-1`` of a Lemma 1 solution (eq. ``lemmaf``'s change of
    variables), one per slab."""
    return [Hz[i] @ np.linalg.inv(Wz) for i in range(len(Hz))]


def phase1_table(ctx: Context, palm, Dz, o: Options, solver: Solver):
    """Phase-1 eigenvalues of Lemma 1 (positive = the LMI that fails), for the diagnosis."""
    _, Wp, Hp, lp, _ = solve(ctx, Dz, o, solver, phase1=True)
    if Wp is None:
        return [("lemma1.origin", ctx.origin, float("inf"))]
    Wp = Wp / max(np.linalg.eigvalsh(Wp)[0], 1e-12)
    return check_table(_checks(ctx, palm, Wp, Hp, lp, Dz, o, skip_norm=True))


def _checks(ctx, palm, Wz, Hz, lam, Dz, o, skip_norm: bool = False):
    h = ctx.h
    W = Wz * np.outer(h, h)
    H = [h[ctx.n:, None] * np.asarray(x) * h[None, :] for x in Hz]
    Kp = [np.linalg.solve(W.T, x.T).T for x in H]
    blocks = certify.lemma1_blocks(h, ctx.n, slab_dicts(palm, Kp, phys_D(ctx, Dz)), W, H,
                                   lam, o.decay_rate)
    if skip_norm:
        blocks = [b for b in blocks if b.label in ("lemma1.origin", "lemma1.slab")]
    return certify.check_blocks(blocks, o.margin)


def fixed_gain(ctx: Context, Kz, Dz, o: Options, solver: Solver):
    """Lemma 1 for fixed gains (after a K-step): LMIs in (W, lambda), H_i = K_i W."""
    import cvxpy as cp

    N, L = ctx.N, len(ctx.Abar)
    W = cp.Variable((N, N), symmetric=True)
    lam = [cp.Variable(nonneg=True) for _ in range(L)]
    H = [np.asarray(Kz[i]) @ W for i in range(L)]
    ms = 10.0 * o.margin
    blocks = cp_blocks(ctx, W, H, lam, Dz, o.decay_rate)
    cons = [sym(W) >> np.eye(N)] + [neg(b, ms) for b in blocks]
    cons += [lam[i] >= ms for i in range(L) if i != ctx.origin]
    solver.solve(cp.Problem(cp.Minimize(0), cons))
    if W.value is None or any(lam[i].value is None for i in range(L) if i != ctx.origin):
        return None, None
    return sym(np.asarray(W.value, float)), \
        [None if i == ctx.origin else float(lam[i].value) for i in range(L)]


#: Lemma 1 variants the search tries, in order: (condition_bound, decay_rate). A bounded
#: condition number of W_z (0.01 I <= W_z <= I in box-scaled coordinates) with a decay rate
#: was measured to make Theorem 2 feasible on unseen plants where W_z >= I failed; the last
#: entry is the first release's normalisation.
LEMMA1_VARIANTS: tuple[tuple[float | None, float], ...] = (
    (0.01, 0.5), (0.01, 0.0), (None, 0.0), (0.001, 2.0))
#: A plant slower than this (its rate omega, :func:`plant_rate`, in 1/time unit) is also tried
#: with the variants' non-zero decay rates in units of omega, after the fixed ones (on the
#: spec's own partition: ``search_partition(own_time=...)``): a decay of
#: 0.5 per second asks a ship's yaw (omega = 0.08) to settle 6x faster than it moves.
#: Measured on a Norrbin ship (tests/specs/ship_norrbin.toml): no fixed variant designs it on
#: its box, decay 0.5 omega = 0.04 does (certified, its implemented loop at its own 1 s).
SLOW_RATE = 0.25


def plant_rate(ctx: Context) -> float:
    """The plant's rate omega (1/time unit): the 2-norm of the origin slab's box-scaled
    ``T_x^-1 [A_0, B_0] T``, how fast the linearisation at the origin moves a box-sized state
    and input across the box. It scales with the plant's time unit and not with a uniform
    scaling of the box; 1 when it is 0 or not finite."""
    w = float(np.linalg.norm(np.asarray(ctx.Abar[ctx.origin], float), 2))
    return w if np.isfinite(w) and w > 0.0 else 1.0


def label(o: Options) -> str:
    norm = "W_z >= I" if o.condition_bound is None else f"W_z in [{o.condition_bound:g}, 1]"
    parts = [norm, f"decay {o.decay_rate:g}"]
    if o.speed_limit is not None:
        parts.append(f"speed <= {o.speed_limit:.4g}")
    if o.input_speed is not None:
        parts.append(f"input_speed {o.input_speed:g}")
    return ", ".join(parts)


def variants(o: Options, rate: float | None = None) -> list[Options]:
    """The Lemma 1 variants to try; a key the spec set explicitly is never overridden. With the
    plant's ``rate`` (:func:`plant_rate`) below :data:`SLOW_RATE`, the variants with a decay
    rate follow again with it in units of ``rate``."""
    if not o.search:
        return [o]
    scaled = () if rate is None or not rate < SLOW_RATE else tuple(   # 2 digits: no last bits
        (cb, float(f"{dr * rate:.2g}")) for cb, dr in LEMMA1_VARIANTS if dr > 0.0)
    out: list[Options] = []
    for cb, dr in LEMMA1_VARIANTS + scaled:
        v = replace(o, condition_bound=o.condition_bound if "condition_bound" in o.given else cb,
                    decay_rate=o.decay_rate if "decay_rate" in o.given else dr)
        if v not in out:
            out.append(v)
    return out
