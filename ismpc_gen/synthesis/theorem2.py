"""Theorem 2 (eq. ``lmi2``, or the exact extension) for fixed gains, box-scaled.

The blocks (:func:`affine_blocks`: each block affine in ``(svec(P), eta_i)``), the final strict
solve and the phase 1 (:func:`solve`; the phase 1 through a compiled, parametrised program per
shape, :class:`Phase1Program`), the sliding-motion decay (:func:`with_decay`), the K-step of the
K/P alternation (:func:`gain_step`), the Young weight the theorem is solved with
(:func:`young_weight`), and the two scores the design search reads: the phase-1 eigenvalue
(:func:`phase1`) and the eps margin k (:func:`eps_scale`)."""

from __future__ import annotations

import threading

import numpy as np

from .. import certify
from .. import options as _opt
from . import lemma1
from .records import Options
from .scaling import Context, check_table, phys_D, phys_K, phys_P, slab_dicts, surface
from .sdp import (
    Solver,
    affine_block,
    affine_map,
    bmat,
    neg,
    reshape11,
    sym,
    sym_basis,
    sym_of,
    sym_var,
)


def _block(ctx: Context, i: int, P, Ki, czi, epsi, form: str, decay: float, eta,
           young: float = 1.0):
    """Theorem 2's block of slab i (scaled; eq. ``lmi2`` or the exact extension).

    ``P``, ``Ki`` and the multipliers ``eta`` (one for the origin slab, three otherwise, and
    a cell's one more per other direction, :func:`multiplier_count`) are
    numbers or cvxpy expressions; with numbers the block is a numpy array (the affine form of
    :func:`affine_blocks` evaluates it so). ``czi = [C_z; D_z]`` is the slab's affine term.
    ``young`` is the Young weight mu of the proof's two cross-term bounds (eqs. ``lemma11``,
    ``lemma12``; :func:`ismpc_gen.certify.theorem2_blocks`): 1 is eq. ``lmi2`` as printed.
    """
    m = ctx.m
    E = ctx.E
    r = E.shape[1]
    T2 = np.diag(ctx.h ** 2)
    Ur2 = np.diag((E.T @ ctx.h[:ctx.n]) ** 2)
    Acl = ctx.R1 @ ctx.Abar[i] + ctx.R2 @ Ki
    PA = P @ Acl
    Lam = PA + PA.T + 2.0 * decay * P if decay else PA + PA.T
    ef, eg = float(epsi[0]), float(epsi[1])
    X = P @ ctx.R1 @ E
    Pee = (E.T @ ctx.R1.T @ P @ ctx.R1 @ E) * (1.0 / young) if form == _opt.PAPER_FORM \
        else np.zeros((r, r))
    PR2 = P @ ctx.R2
    paper = form == _opt.PAPER_FORM
    if i == ctx.origin:
        (e0,) = eta
        rows = [[Lam + e0 * ef * ef * T2, X], [X.T, Pee - e0 * Ur2]]
        if paper:
            rows = [rows[0] + [PR2], rows[1] + [np.zeros((r, m))],
                    [PR2.T, np.zeros((m, r)), -(ctx.R2.T @ P @ ctx.R2) * (1.0 / young)]]
        return bmat(rows)
    e1, e2, e3, *ex = eta
    N = ctx.N
    q = ctx.q[i].reshape(N, 1)
    f = ctx.f[i]
    c = np.asarray(czi, float).reshape(N, 1)
    col = P @ c - e3 * f * q
    corner = e2 * eg * eg - e3 * (f * f - 1.0)
    S3 = e3 * (q @ q.T)
    for ek, qk, fk in zip(ex, _xrows(ctx, i), ctx.xf[i] if ctx.xf else ()):  # a cell's other
        col = col - ek * float(fk) * qk                                    # directions
        corner = corner - ek * (float(fk) * float(fk) - 1.0)
        S3 = S3 + ek * (qk @ qk.T)
    corner = np.array([[corner]]) if isinstance(corner, (int, float, np.floating)) else \
        reshape11(corner)
    zr = np.zeros((r, r))
    z1 = np.zeros((r, 1))
    rows = [[Lam + e1 * ef * ef * T2 - S3, X, X, col],
            [X.T, Pee - e1 * Ur2, zr, z1],
            [X.T, zr, Pee - e2 * Ur2, z1],
            [col.T, z1.T, z1.T, corner]]
    if paper:
        rows[0].append(PR2)
        rows[1].append(np.zeros((r, m)))
        rows[2].append(np.zeros((r, m)))
        rows[3].append(np.zeros((1, m)))
        rows.append([PR2.T, np.zeros((m, r)), np.zeros((m, r)), np.zeros((m, 1)),
                     -(ctx.R2.T @ P @ ctx.R2) * (0.5 / young)])
    return bmat(rows)


def _xrows(ctx: Context, i: int) -> list[np.ndarray]:
    """Cell i's other directions' scaled rows as (N, 1) columns (none for a slab)."""
    return [r.reshape(-1, 1) for r in ctx.xq[i]] if ctx.xq else []


def multiplier_count(ctx: Context, i: int) -> int:
    """Theorem 2's multipliers of slab i: eta0 on the origin slab; eta1..3 and one per other
    direction of a cell (ismpc_gen.cells.extra_rows) elsewhere."""
    return 1 if i == ctx.origin else 3 + (len(ctx.xf[i]) if ctx.xf else 0)


def _cp_blocks(ctx: Context, P, K, cz, eps, form: str, decay: float = 0.0,
               young: float = 1.0):
    """cvxpy Theorem 2 blocks (scaled), one per slab (eq. ``lmi2`` or the exact extension).

    Either P or every K[i] is a variable; the other is constant. ``K[i]`` is the scaled gain,
    ``cz[i] = [C_z; D_z]`` the scaled affine term. ``decay`` ``a`` adds ``2 a P`` to every
    ``Lambda_i`` (the sliding motion then has ``Vdot <= -2 a V``: the margin the certificate of
    the implemented loop needs, :mod:`ismpc_gen.implemented`).
    """
    import cvxpy as cp

    out, etas = [], []
    for i in range(len(ctx.Abar)):
        eta = (cp.Variable(nonneg=True),) if i == ctx.origin else \
            tuple(cp.Variable(nonneg=True) for _ in range(multiplier_count(ctx, i)))
        etas.append(eta[0] if i == ctx.origin else eta)
        out.append(_block(ctx, i, P, K[i], cz[i], eps[i], form, decay, eta, young))
    return out, etas


def affine_blocks(ctx: Context, Kz, cz, eps, form: str, decay: float, young: float = 1.0):
    """Theorem 2's blocks for fixed gains as affine maps (:func:`affine_map`): per slab
    ``(F0, F)`` with ``vec(block_i) = F0 + F [svec(P); eta_i]`` (coordinates of
    :func:`sym_basis`); each block is linear in (P, eta) for fixed K, so this is exact."""
    basis = sym_basis(ctx.N)
    nP = len(basis)
    out = []
    for i in range(len(ctx.Abar)):
        ne = multiplier_count(ctx, i)
        out.append(affine_map(
            lambda x, i=i: _block(ctx, i, sym_of(x[:nP], basis), Kz[i], cz[i],
                                  eps[i], form, decay, tuple(x[nP:].tolist()),
                                  young),
            nP + ne))
    return out


class Phase1Program:
    """Theorem 2's phase 1 for fixed gains as one parametrised cvxpy problem (DPP):
    minimise t s.t. ``sym(mat(F0_i + F_i [svec(P); eta_i])) <= t I``, ``P >= 0``,
    ``trace(P) = N``, with ``(F0_i, F_i)`` (:func:`affine_blocks`) as parameters.

    The search scores hundreds of (gains, eps, Young weight) triples on one partition; they
    differ only in these numbers. cvxpy compiles the problem once and later solves only map
    the new parameter values (measured on boost: its compilation was 60 of the search's 100 s).
    """

    def __init__(self, N: int, origin: int, shapes: tuple[tuple[int, int], ...]):
        import cvxpy as cp

        self.p, P, self.basis = sym_var(N)
        self.t = cp.Variable()
        self.etas, self.params = [], []
        cons = [P >> 0, cp.trace(P) == N]
        nP = self.p.size
        for size, nz in shapes:
            e = cp.Variable(nz - nP, nonneg=True)   # eta0, or eta1..3 and a cell's others
            F0, F = cp.Parameter(size), cp.Parameter((size, nz))
            blk = affine_block(F0, F, cp.hstack([self.p, e]))
            cons.append(sym(blk) << self.t * np.eye(blk.shape[0]))
            self.etas.append(e)
            self.params.append((F0, F))
        self.prob = cp.Problem(cp.Minimize(self.t), cons)

    def solve(self, maps, solver: Solver) -> str:
        for (F0, F), (a0, a) in zip(self.params, maps):
            F0.value, F.value = a0, a
        for v in self.prob.variables():     # no stale values when both solvers fail
            v.value = None
        return solver.solve(self.prob)


#: How many compiled phase-1 programs a thread keeps (a partition's search reuses one).
PHASE1_PROGRAMS = 8
_PHASE1_LOCAL = threading.local()


def phase1_programs() -> dict:
    """This thread's compiled programs by shape, least recently used first (per thread: a
    program's parameters are set and solved in one go)."""
    progs = getattr(_PHASE1_LOCAL, "programs", None)
    if progs is None:
        progs = _PHASE1_LOCAL.programs = {}
    return progs


def phase1_program(N: int, origin: int, maps) -> Phase1Program:
    """The :class:`Phase1Program` of this shape (compiled on first use, then reused)."""
    progs = phase1_programs()
    key = (N, origin, tuple((F0.size, F.shape[1]) for F0, F in maps))
    prog = progs.pop(key, None)
    if prog is None:
        prog = Phase1Program(N, origin, key[2])
    progs[key] = prog                       # most recently used last
    while len(progs) > PHASE1_PROGRAMS:
        progs.pop(next(iter(progs)))
    return prog


def solve(ctx: Context, Kz, cz, eps, o: Options, solver: Solver, *, mode: str,
          decay: float = 0.0):
    """mode 'final': strict LMIs, box normalisation (+ invariant objective);
    mode 'phase1': minimise the largest eigenvalue t with trace(P_z) = N.

    The blocks enter through their affine form (:func:`affine_blocks`)."""
    import cvxpy as cp

    N = ctx.N
    maps = affine_blocks(ctx, Kz, cz, eps, o.form, decay, young_weight(o))
    if mode == "phase1":
        prog = phase1_program(N, ctx.origin, maps)
        status = prog.solve(maps, solver)
        p, etas, t, basis = prog.p, prog.etas, prog.t, prog.basis
    else:
        t = None
        p, P, basis = sym_var(N)
        etas, blocks = [], []
        for i, (F0, F) in enumerate(maps):
            e = cp.Variable(multiplier_count(ctx, i), nonneg=True)
            etas.append(e)
            blocks.append(affine_block(F0, F, cp.hstack([p, e])))
        ms = 10.0 * o.margin
        cons = [neg(b, ms) for b in blocks] + [sym(P) >> ms * np.eye(N)]
        for k in range(N):
            ek = np.zeros((N, 1))
            ek[k] = 1.0
            rk = ctx.reach[k] * (1.0 - 1e-6)
            cons.append(sym(cp.bmat([[P, ek], [ek.T, np.array([[rk * rk]])]])) >> 0)
        cons += [e >= ms for e in etas]
        obj = cp.Minimize(sum(P[k, k] for k in range(ctx.n))) if o.invariant_set \
            else cp.Minimize(0)
        status = solver.solve(cp.Problem(obj, cons))
    if p.value is None or any(e.value is None for e in etas):
        return status, None, None, None, None
    vals = [np.asarray(e.value, float).reshape(-1) for e in etas]
    eta0 = float(vals[ctx.origin][0])
    eta = tuple(None if i == ctx.origin else tuple(float(v) for v in vals[i])
                for i in range(len(vals)))
    return status, sym(sym_of(p.value, basis)), eta0, eta, \
        (None if t is None else float(t.value))


#: Bisection steps of the sliding-motion decay (``with_decay``).
DECAY_STEPS = 7


def _decay_ok(ctx: Context, Kz, cz, eps, o: Options, solver: Solver, a: float):
    _, Pz, e0, et, _ = solve(ctx, Kz, cz, eps, o, solver, mode="final", decay=a)
    return None if Pz is None else (Pz, e0, et)


def with_decay(ctx: Context, Kz, cz, eps, o: Options, solver: Solver, found):
    """Re-solve the final Theorem 2 with half the largest sliding-motion decay rate it admits.

    Theorem 2 alone proves ``Vdot < 0`` of the ideal sliding motion with no rate; the loop the
    generated code closes (smoothed sign, sampled steps) is a perturbation of it and needs one
    (:mod:`ismpc_gen.implemented`). The largest ``a`` with ``Lambda_i + 2 a P`` feasible is
    bracketed by growing ``a`` fourfold from 1e-3 until it fails, then bisected
    (``DECAY_STEPS``); half of it is kept, so the trace objective (the certified set) keeps room.
    With ``design.sliding_decay = 0`` (or any explicit value) that value is used as given.
    Returns ``(P_z, eta0, eta)``: the original solution when no positive rate is feasible.
    """
    given = o.sliding_decay
    if given is not None:
        if given <= 0.0:
            return found
        got = _decay_ok(ctx, Kz, cz, eps, o, solver, float(given))
        return found if got is None else got
    lo, hi = 0.0, 1e-3
    for _ in range(12):                 # bracket: hi infeasible
        if _decay_ok(ctx, Kz, cz, eps, o, solver, hi) is None:
            break
        lo, hi = hi, 4.0 * hi
    else:
        hi = 2.0 * lo
    for _ in range(DECAY_STEPS):
        mid = 0.5 * (lo + hi) if lo > 0.0 else 0.25 * hi
        if _decay_ok(ctx, Kz, cz, eps, o, solver, mid) is None:
            hi = mid
        else:
            lo = mid
    if lo <= 0.0:
        return found
    got = _decay_ok(ctx, Kz, cz, eps, o, solver, 0.5 * lo)
    return found if got is None else got


def gain_step(ctx: Context, Pz: np.ndarray, eps, Dz, o: Options, solver: Solver):
    """K-step of the alternation: P fixed; variables K_z and the multipliers. Minimises the
    largest eigenvalue t of Theorem 2's blocks and of Lemma 1's blocks at W_z = P_z^-1 (a
    common t, so the nominal loop stays certifiable). Returns scaled gains or None."""
    import cvxpy as cp

    N, m, L = ctx.N, ctx.m, len(ctx.Abar)
    Wz = np.linalg.inv(Pz)
    Wz = sym(Wz / np.linalg.eigvalsh(Wz)[0])
    K = [cp.Variable((m, N)) for _ in range(L)]
    H = [K[i] @ Wz for i in range(L)]
    lam = [cp.Variable(nonneg=True) for _ in range(L)]
    t = cp.Variable()
    cz = [np.concatenate([ctx.Cz[i], Dz[i]]) for i in range(L)]
    blocks, _ = _cp_blocks(ctx, Pz, K, cz, eps, o.form, young=young_weight(o))
    l1 = lemma1.cp_blocks(ctx, Wz, H, lam, Dz, o.decay_rate)
    cons = [sym(b) << t * np.eye(b.shape[0]) for b in blocks + l1]
    cons += lemma1.design_constraints(ctx, Wz, H, o) + [t >= -1.0]
    prob = cp.Problem(cp.Minimize(t), cons)
    solver.solve(prob)
    if K[0].value is None:
        return None
    return [np.asarray(k.value, float) for k in K]


def young_weight(o: Options) -> float:
    """The Young weight Theorem 2 is solved with (1, eq. ``lmi2`` as printed, when unset)."""
    return 1.0 if o.young is None else float(o.young)


def phase1(ctx: Context, palm, Kz, Dz, eps, o: Options, solver: Solver):
    """(largest eigenvalue t, per-LMI table) of Theorem 2's phase 1 for fixed gains."""
    cz = [np.concatenate([ctx.Cz[i], Dz[i]]) for i in range(len(Kz))]
    _, Pp, e0, et, tp = solve(ctx, Kz, cz, eps, o, solver, mode="phase1")
    if Pp is None:
        return float("inf"), [("theorem2.slab", None, float("inf"))]
    blocks = certify.theorem2_blocks(
        ctx.h, ctx.n, slab_dicts(palm, phys_K(ctx, Kz), phys_D(ctx, Dz)), phys_P(ctx, Pp),
        surface(ctx, Pp, o), e0, et, eps, form=o.form, rows=ctx.rows, young=young_weight(o))
    table = check_table([c for c in certify.check_blocks(blocks, o.margin)
                         if c.label in ("theorem2.origin", "theorem2.slab")])
    return float(max(r[2] for r in table)), table


def eps_scale(ctx: Context, palm, Kz, Dz, eps, o: Options, solver: Solver, lo: float,
              hi: float, steps: int = 6) -> float:
    """Largest k in [lo, hi] (bisection) with Theorem 2 feasible at k * eps (phase 1 < 0):
    the lower end of :func:`eps_bracket`."""
    return eps_bracket(ctx, palm, Kz, Dz, eps, o, solver, lo, hi, steps)[0]


def eps_bracket(ctx: Context, palm, Kz, Dz, eps, o: Options, solver: Solver, lo: float,
                hi: float, steps: int = 6) -> tuple[float, float]:
    """``(k_lo, k_hi)``: Theorem 2 is feasible at ``k_lo * eps`` (phase 1 < 0; ``k_lo = lo``
    when no point was, i.e. the margin is below the bisection's resolution) and was found
    infeasible at ``k_hi * eps`` (``k_hi = hi`` when ``hi`` itself is feasible, then
    ``k_lo = k_hi``). Bisection from ``hi``: by quarters while ``lo = 0``, then halves, at most
    ``steps`` solves after the first, stopping at a 10 % bracket."""
    def feasible(k):
        scaled = tuple((k * a, k * b) for a, b in eps)
        return phase1(ctx, palm, Kz, Dz, scaled, o, solver)[0] < 0

    if feasible(hi):
        return hi, hi
    for _ in range(steps):
        mid = 0.5 * (lo + hi) if lo > 0 else hi / 4.0 if hi > 1e-3 else 0.5 * hi
        if feasible(mid):
            lo = mid
        else:
            hi = mid
        if lo > 0 and hi / lo < 1.1:
            break
    return lo, hi
