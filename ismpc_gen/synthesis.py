"""Synthesis: Lemma 1 + Algorithm 1 (gains, offsets), Theorem 2 (sliding surface), Theorem 1
(switching terms), Algorithm 2's refinement loop, and the certified set of initial states.

cvxpy objects never leave this module. Every solve is re-checked by :mod:`ismpc_gen.certify`
(numpy eigenvalues) before it is accepted: a solver status is never trusted.

Coordinates. The solver works in ``xbar = T z``, ``T = diag(h)`` with ``h`` the box half-widths
(``max(|lower|, |upper|)`` per axis); every matrix leaving this module is mapped back to physical
coordinates (``W = T W_z T``, ``H_i = T_u H_z T``, ``K_i = T_u K_z T^-1``, ``P = T^-1 P_z T^-1``,
``D_i = T_u D_z``); :mod:`ismpc_gen.certify` documents the exact congruences.

Pipeline of one attempt (Algorithm 2, steps 2-3):

1. Lemma 1 (eq. ``lemmaf``): ``W_z >= I`` (normalisation), every LMI ``<= -margin I``;
   options ``decay_rate`` (``+ 2 a W`` in every block), ``gain_bound`` (``[[g^2 I, H_z],
   [H_z^T, W_z]] >= 0``, so ``||K_z|| <= g`` because ``W_z >= I``), ``input_speed`` ``s``
   (``H_u + H_u^T <= -2 s W_uu``: the input loop is at least that fast, the explicit
   Lemma 1 -> Theorem 2 coupling) and ``speed_limit`` ``r`` (``[[-r W, Acl W], [*, -r W]] <= 0``:
   every closed-loop eigenvalue inside the disc of radius r, so the sampled input loop stays
   usable at ``sample_time``).
2. Algorithm 1 (offsets D_i): fixed ``offsets`` skip the search. Otherwise D = 0 is tried
   first (one SDP; it respects the odd symmetry ``D_mirror = -D`` trivially) and, only if that
   fails, a convex alternation replaces the paper's grid: with W fixed, the primal S-procedure
   form ``[[Omega_i - tau W Q^T Q W, c_i - tau f W Q^T], [*, -tau (f^2 - 1)]]`` is *linear* in
   ``(H_i, D_i, tau)``, so one SDP moves every D at once (mirrors tied by ``D_j' = -D_j`` for
   odd-symmetric plants), then Lemma 1 is re-solved with the new D. Each round costs 2 SDPs.
3. Theorem 2 (eq. ``lmi2``) with K fixed: LMIs in (P, eta). ``sliding_form = "paper"`` is the
   printed theorem (S = R2^T P); ``"exact"`` is the extension documented in
   :mod:`ismpc_gen.certify` (exact sliding-motion derivative, S = [0, I_m] i.e. L = 0, the
   projection that does not amplify the unmatched PALM error).
   The Lemma 1 -> Theorem 2 coupling is explicit (``design.coupling``): ``"none"`` solves each
   once; ``"auto"`` (default, only when neither ``input_speed`` nor ``speed_limit`` is set)
   re-solves Lemma 1 with ``speed_limit`` = 1/2, 1/4, 1/8 of the failed gains' fastest
   eigenvalue when Theorem 2 fails (2 SDPs per try, each try one line of ``attempts``).
   Measured: slower nominal loops made Theorem 2 feasible for Chua (13 slabs, certified eps)
   and relax the sample time; for the pendulum a fast input loop (``input_speed``) enlarges the
   certified set instead. ``alternations`` (default 0) adds K-step/P-step rounds (P fixed:
   LMIs in K, eta, lambda; then K fixed); measured to stall on Chua, kept opt-in.
4. Certified set of initial states: the final Theorem 2 solve adds ``[[P_z, e_k], [e_k^T,
   r_k^2]] >= 0`` for every axis (the sublevel set ``{V <= 1}`` in the box; Theorem 2 is
   homogeneous in (P, eta), so these only fix the scale) and minimises ``sum_k P_z,kk`` over the
   states (maximises the set along the state axes). Soundness: on the box the error bounds hold,
   so V decreases on every slab of the box; a sublevel set inside the box is therefore
   invariant for the *ideal* sliding motion (s = 0, eq. ``eqslm``), which then never leaves
   X x U (Remark 3.1). The real loop with the smoothed sign s/(||s|| + delta) keeps s small but
   not zero, so its state differs from the sliding motion by R2 S_u^-1 s: the Monte Carlo
   measures that margin, it is not proved. With ``bounds`` "explicit" the set is certified only
   for the eps given, not for the plant's true error.
5. Theorem 1 (eqs. ``cont``, ``errd``): ``alpha_0 = 0``, ``alpha_j = eps_g,j ||S_x E||``,
   ``upsilon_coeff_i = eps_f,i ||S_x E||`` (E = I unless structured uncertainty is on).

Extensions (clearly labelled, each proved sound in :mod:`ismpc_gen.certify`):
``per_slab_eps`` (each slab its own pair, the S-procedure is per slab anyway),
``uncertain_rows = "auto"`` (rows of f that are affine have zero PALM error: R1 -> R1 E),
``sliding_form = "exact"``.
"""

from __future__ import annotations

import threading
import time
from dataclasses import dataclass, replace

import numpy as np

from . import certify
from . import options as _opt
from .bounds import Bounds
from .certify import LmiCheck
from .errors import InfeasibleError, InputError
from .progress import SILENT, Progress

__all__ = [
    "Attempt",
    "InvariantSet",
    "Lemma1Certificate",
    "LmiCheck",
    "Synthesis",
    "Theorem2Certificate",
    "euler_dt",
    "synthesize",
]


@dataclass(frozen=True, eq=False)
class Lemma1Certificate:
    """Lemma 1 (eq. ``lemmaf``), physical coordinates: V = xbar^T W^-1 xbar, K_i = H_i W^-1."""

    W: np.ndarray                          # (N, N)
    H: tuple[np.ndarray, ...]              # per slab (m, N)
    lam: tuple[float | None, ...]          # per slab; None for the origin slab
    checks: tuple[LmiCheck, ...]
    decay_rate: float = 0.0


@dataclass(frozen=True, eq=False)
class Theorem2Certificate:
    """Theorem 2 (eq. ``lmi2``), physical coordinates: V = xbar^T P xbar, S = R2^T P."""

    P: np.ndarray                                        # (N, N)
    eta0: float
    eta: tuple[tuple[float, float, float] | None, ...]   # per slab (eta1, eta2, eta3); None origin
    eps: tuple[tuple[float, float], ...]                 # per slab (eps_f, eps_g) used
    checks: tuple[LmiCheck, ...]
    form: str = _opt.PAPER_FORM                          # "paper" | "exact" (extension)
    rows: tuple[int, ...] | None = None                  # uncertain rows of f (None = all)
    young: float = 1.0                                   # Young weight mu (1: eq. lmi2)


@dataclass(frozen=True, eq=False)
class InvariantSet:
    """{xbar : xbar^T P xbar <= level} inside X x U (extension of Remark 3.1)."""

    P: np.ndarray
    level: float
    max_abs: tuple[float, ...]             # largest certified |xbar_k(0)| along each axis
    checks: tuple[LmiCheck, ...]


@dataclass(frozen=True, eq=False)
class Synthesis:
    bounds: Bounds
    K: tuple[np.ndarray, ...]              # per slab (m, N) = [F_i, G_i]
    D: tuple[np.ndarray, ...]              # per slab (m,)
    S: np.ndarray                          # (m, N) = [S_x, S_u]
    alpha: tuple[float, ...]               # per slab (eq. errd)
    upsilon_coeff: tuple[float, ...]       # per slab: upsilon_i = coeff * ||xbar||
    gamma: float
    delta: float
    lemma1: Lemma1Certificate
    theorem2: Theorem2Certificate
    invariant_set: InvariantSet | None
    scaling: np.ndarray                    # (N,) box half-widths used inside the solver
    margin: float
    sdp_count: int
    solver: str
    attempts: tuple[str, ...]              # one line per Algorithm 2 attempt
    seconds: float = 0.0
    max_speed: float = 0.0                 # largest |eig(R1 Abar_i + R2 K_i)| over the slabs
    euler_dt: float = 0.0                  # largest dt with |1 + dt lambda| < 1 for all of them
    eps_scale: float | None = None         # largest k with k * eps feasible (search only)
    lemma1_label: str = ""                 # the Lemma 1 variant the design uses
    eps_label: str = ""                    # the eps point the design uses
    attempt_rows: tuple = ()               # the search's Attempt rows
    region_rows: tuple = ()                # region search probes (ismpc_gen.region)
    region_scale: float | None = None      # the scale of the spec's box the design is on
    variant: tuple | None = None           # the search's Lemma 1 (condition_bound, decay_rate)


# ----------------------------------------------------------------------------- options

_FORMS = _opt.choices("sliding_form")


@dataclass(frozen=True)
class _Opts:
    """The options synthesis reads, taken from :class:`~ismpc_gen.spec.DesignOptions` (whose
    defaults and allowed values are :data:`ismpc_gen.options.OPTIONS`)."""

    margin: float
    decay_rate: float
    gain_bound: float | None
    input_speed: float | None
    speed_limit: float | None
    per_slab_eps: bool
    invariant_set: bool
    form: str
    rows_mode: str
    coupling: str
    alternations: int
    offsets: tuple[tuple[float, ...], ...] | None
    gamma: float
    delta: float
    condition_bound: float | None
    search: bool
    budget: float
    eps_split: str
    given: tuple[str, ...]
    sliding_decay: float | None
    young: float | None = None          # Theorem 2's Young weight (None: searched, else given)


def _young(o: _Opts) -> float:
    """The Young weight Theorem 2 is solved with (1, eq. ``lmi2`` as printed, when unset)."""
    return 1.0 if o.young is None else float(o.young)


def _options(opts) -> _Opts:
    """Check the options synthesis relies on and gather them (``opts``: DesignOptions)."""
    form = str(opts.sliding_form)
    if form not in _FORMS:
        raise InputError(f"unknown sliding_form {form!r}, expected one of {_FORMS}",
                         field="design.sliding_form")
    rows_mode = str(opts.uncertain_rows)
    if rows_mode not in _opt.choices("uncertain_rows"):
        raise InputError(f"unknown uncertain_rows {rows_mode!r}, expected 'all' or 'auto'",
                         field="design.uncertain_rows")
    coupling = str(opts.coupling)
    if coupling not in _opt.choices("coupling"):
        raise InputError(f"unknown coupling {coupling!r}, expected 'auto' or 'none'",
                         field="design.coupling")
    margin = float(opts.margin)
    if not margin > 0:
        raise InputError(f"margin must be positive, got {margin!r}", field="design.margin")
    return _Opts(margin=margin, decay_rate=float(opts.decay_rate or 0.0),
                 gain_bound=opts.gain_bound, input_speed=opts.input_speed,
                 speed_limit=opts.speed_limit, per_slab_eps=bool(opts.per_slab_eps),
                 invariant_set=bool(opts.invariant_set), form=form, rows_mode=rows_mode,
                 coupling=coupling, alternations=int(opts.alternations), offsets=opts.offsets,
                 gamma=float(opts.gamma), delta=float(opts.delta),
                 condition_bound=opts.condition_bound, search=bool(opts.search),
                 budget=float(opts.budget), eps_split=str(opts.eps_split),
                 given=tuple(opts.given),
                 sliding_decay=None if opts.sliding_decay is None
                 else float(opts.sliding_decay),
                 young=None if opts.young_weight is None else float(opts.young_weight))


# ----------------------------------------------------------------------------- context

@dataclass(frozen=True, eq=False)
class _Ctx:
    h: np.ndarray
    n: int
    m: int
    N: int
    R1: np.ndarray
    R2: np.ndarray
    Abar: tuple[np.ndarray, ...]       # scaled (n, N)
    Cz: tuple[np.ndarray, ...]         # scaled (n,)
    q: tuple[np.ndarray, ...]          # scaled Q_i^T, (N,)
    f: tuple[float, ...]
    origin: int
    mirror: tuple[int | None, ...]     # odd-symmetric partner slab, if any
    reach: np.ndarray                  # distance 0 -> nearest face per axis, scaled
    E: np.ndarray                      # (n, r) uncertain-row selector
    rows: tuple[int, ...] | None


def _uncertain_rows(palm, mode: str) -> tuple[int, ...] | None:
    """Rows of f with a possibly nonzero PALM error; None means all (the paper).

    A row whose Jacobian is constant is affine; with f(0) = 0 it is linear, every slab's A_i,
    B_i rows equal that Jacobian row and C_i's row is 0, so e_i's row vanishes identically.
    """
    if mode == _opt.ROWS_ALL:
        return None
    rows = []
    for k in range(palm.n):
        jrow = palm.jacobian[k, :]
        affine = all(not getattr(v, "free_symbols", set()) for v in jrow)
        exact = affine and all(abs(float(s.C[k])) <= 1e-12 for s in palm.slabs)
        if not exact:
            rows.append(k)
    if not rows:
        rows = [0]
    return tuple(rows) if len(rows) < palm.n else None


def _context(palm, rows_mode: str) -> _Ctx:
    lower = np.asarray(palm.lower, float)
    upper = np.asarray(palm.upper, float)
    h = np.maximum(-lower, upper)
    if not np.all(h > 0) or np.any(lower > 0) or np.any(upper < 0):
        raise InputError("the box X x U must contain the origin with nonzero width",
                         field="region")
    n, m, N = palm.n, palm.m, palm.N
    Ab, Cz, q, f = [], [], [], []
    for s in palm.slabs:
        a, c, Q = certify._scaled_slab(h, n, s.A, s.B, s.C, np.zeros(m), s.Q)
        Ab.append(a)
        Cz.append(c[:n])
        q.append(Q.reshape(-1))
        f.append(float(s.f))
    mirror: list[int | None] = [None] * len(palm.slabs)
    L = len(palm.slabs)
    for s in palm.slabs:
        j = L - 1 - s.index
        o = palm.slabs[j]
        if (np.allclose(s.A, o.A, atol=1e-9) and np.allclose(s.B, o.B, atol=1e-9)
                and np.allclose(s.C, -o.C, atol=1e-9)
                and np.isclose(s.lower, -o.upper) and j != s.index):
            mirror[s.index] = j
    rows = _uncertain_rows(palm, rows_mode)
    E = np.eye(n) if rows is None else np.eye(n)[:, list(rows)]
    reach = np.minimum(-lower, upper) / h
    return _Ctx(h=h, n=n, m=m, N=N, R1=np.eye(N)[:, :n], R2=np.eye(N)[:, n:], Abar=tuple(Ab),
                Cz=tuple(Cz), q=tuple(q), f=tuple(f), origin=palm.origin_slab,
                mirror=tuple(mirror), reach=reach, E=E, rows=rows)


# ----------------------------------------------------------------------------- solving

class _Solver:
    """Clarabel by default, SCS as fallback; counts the SDPs it was asked to solve.

    Any status Clarabel returns (including the ``*_inaccurate`` ones) is final: the caller
    re-checks every LMI by eigenvalues, so a status is only a hint. SCS (fixed settings) is
    used when Clarabel raises a solver error or returns no status.
    """

    _DONE = ("optimal", "optimal_inaccurate", "infeasible", "infeasible_inaccurate",
             "unbounded", "unbounded_inaccurate")

    def __init__(self) -> None:
        self.count = 0
        self.used: set[str] = set()

    def solve(self, prob) -> str:
        import warnings

        import cvxpy as cp

        self.count += 1
        for name, kw in (("CLARABEL", {}), ("SCS", {"eps": 1e-8, "max_iters": 5000})):
            try:
                with warnings.catch_warnings():
                    warnings.simplefilter("ignore")
                    # no warm start: a reused problem (:class:`_Phase1Program`) would
                    # otherwise update the previous solver object, and the result would
                    # depend on what was solved before (the search must repeat exactly)
                    prob.solve(solver=name, warm_start=False, **kw)
            except (cp.error.SolverError, ArithmeticError, ValueError):
                continue
            if prob.status in self._DONE:
                self.used.add(name)
                return prob.status
        return prob.status or "solver_error"


def _sym(M):
    return 0.5 * (M + M.T)


def _neg(M, margin: float):
    """The cvxpy constraint sym(M) <= -margin I."""
    return _sym(M) << -margin * np.eye(M.shape[0])


# ----------------------------------------------------------------------------- Lemma 1

def _lemma1_block(ctx: _Ctx, i: int, W, Hi, li, Di, decay: float, tau_form: bool = False):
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
    corner = np.array([[float(corner)]]) if numeric else _reshape11(corner)
    return _bmat([[top, off], [off.T, corner]])


def _lemma1_blocks_cp(ctx: _Ctx, W, H, lam, D, decay: float, tau_form: bool = False):
    """cvxpy Lemma 1 blocks (scaled), one per slab, in slab order (eq. ``lemmaf``).

    ``tau_form``: W is a constant, D an expression, lam holds tau (primal S-procedure form).
    """
    return [_lemma1_block(ctx, i, W, H[i], lam[i], D[i], decay, tau_form)
            for i in range(len(ctx.Abar))]


def _affine_map(fn, n: int):
    """``(F0, F)`` with ``vec(fn(x)) = F0 + F x`` (column-major vec) for a matrix function
    ``fn`` that is affine in ``x`` in R^n: exact, from n + 1 evaluations. The solves compile
    one matrix product per block instead of a tree of small cvxpy expressions (measured:
    cvxpy's compilation was over 90 % of the design search's time)."""
    F0 = np.asarray(fn(np.zeros(n)), float)
    cols = []
    for j in range(n):
        e = np.zeros(n)
        e[j] = 1.0
        cols.append((np.asarray(fn(e), float) - F0).reshape(-1, order="F"))
    return F0.reshape(-1, order="F"), np.column_stack(cols)


def _sym_basis(N: int) -> list[np.ndarray]:
    """A basis of the symmetric N x N matrices: E_kk, and E_kl + E_lk for k < l."""
    out = []
    for k in range(N):
        for j in range(k, N):
            B = np.zeros((N, N))
            B[k, j] = B[j, k] = 1.0
            out.append(B)
    return out


def _sym_of(x, basis) -> np.ndarray:
    """The symmetric matrix with coordinates x in ``basis``."""
    out = np.zeros_like(basis[0])
    for c, B in zip(np.asarray(x, float).tolist(), basis):
        if c:
            out = out + c * B
    return out


def _sym_var(N: int):
    """(coordinates variable, its symmetric N x N matrix expression, the basis)."""
    import cvxpy as cp

    basis = _sym_basis(N)
    v = cp.Variable(len(basis))
    M = cp.reshape(np.column_stack([B.reshape(-1, order="F") for B in basis]) @ v, (N, N),
                   order="F")
    return v, M, basis


def _affine_block(F0, F, x):
    """The cvxpy matrix ``mat(F0 + F x)`` (square)."""
    import cvxpy as cp

    d = int(round(np.sqrt(F0.size)))
    return cp.reshape(F @ x + F0, (d, d), order="F")


def _design_constraints(ctx: _Ctx, W, H, o: _Opts):
    """gain_bound, input_speed and speed_limit constraints on (W, H) (scaled)."""
    import cvxpy as cp

    cons = []
    m = ctx.m
    for i in range(len(ctx.Abar)):
        if o.gain_bound is not None:
            g = float(o.gain_bound)
            cons.append(_sym(cp.bmat([[g * g * np.eye(m), H[i]], [H[i].T, W]])) >> 0)
        if o.input_speed is not None:
            Hu = H[i] @ ctx.R2
            cons.append(_sym(Hu + Hu.T) << -2.0 * float(o.input_speed) * (ctx.R2.T @ W @ ctx.R2))
        if o.speed_limit is not None:
            r = float(o.speed_limit)
            AW = ctx.R1 @ ctx.Abar[i] @ W + ctx.R2 @ H[i]
            cons.append(_sym(cp.bmat([[-r * W, AW], [AW.T, -r * W]])) << 0)
    return cons


def _lemma1_solve(ctx: _Ctx, Dz, o: _Opts, solver: _Solver, *, phase1: bool = False):
    """Solve Lemma 1 for fixed scaled offsets; returns (status, Wz, Hz, lam, t)."""
    import cvxpy as cp

    N, m, L = ctx.N, ctx.m, len(ctx.Abar)
    w, W, basis = _sym_var(N)
    nW, nH = len(basis), m * N
    hs = [cp.Variable(nH) for _ in range(L)]
    H = [cp.reshape(h, (m, N), order="F") for h in hs]
    lam = [cp.Variable(nonneg=True) for _ in range(L)]
    blocks = []
    for i in range(L):     # each block affine in (W, H_i, lam_i): see _affine_map
        origin = i == ctx.origin
        F0, F = _affine_map(
            lambda x, i=i, origin=origin: _lemma1_block(
                ctx, i, _sym_of(x[:nW], basis), x[nW:nW + nH].reshape((m, N), order="F"),
                0.0 if origin else float(x[-1]), Dz[i], o.decay_rate),
            nW + nH + (0 if origin else 1))
        xs = [w, hs[i]] + ([] if origin else [cp.reshape(lam[i], (1,), order="C")])
        blocks.append(_affine_block(F0, F, cp.hstack(xs)))
    ms = 10.0 * o.margin
    if phase1:
        t = cp.Variable()
        cons = [W >> 0, cp.trace(W) == N]
        cons += [_sym(b) << t * np.eye(b.shape[0]) for b in blocks]
        cons += [lam[i] >= 0 for i in range(L)]
        prob = cp.Problem(cp.Minimize(t), cons + _design_constraints(ctx, W, H, o))
    else:
        t = None
        if o.condition_bound is None:      # W_z >= I: the legacy normalisation
            cons = [_sym(W) >> np.eye(N)]
        else:                              # c I <= W_z <= I: a bounded condition number
            cons = [_sym(W) >> float(o.condition_bound) * np.eye(N), _sym(W) << np.eye(N)]
        cons += [_neg(b, ms) for b in blocks]
        cons += [lam[i] >= ms for i in range(L) if i != ctx.origin]
        prob = cp.Problem(cp.Minimize(0), cons + _design_constraints(ctx, W, H, o))
    status = solver.solve(prob)
    if w.value is None or any(h.value is None for h in hs):
        return status, None, None, None, None
    Hv = [np.asarray(h.value, float).reshape((m, N), order="F") for h in hs]
    lv = [None if i == ctx.origin else float(lam[i].value) for i in range(L)]
    return status, _sym(_sym_of(w.value, basis)), Hv, lv, \
        (None if t is None else float(t.value))


def _offset_step(ctx: _Ctx, Wz: np.ndarray, o: _Opts, solver: _Solver):
    """Algorithm 1, convex step: W fixed, LMIs linear in (H_i, D_i, tau_i); returns D_z."""
    import cvxpy as cp

    N, m, L = ctx.N, ctx.m, len(ctx.Abar)
    H = [cp.Variable((m, N)) for _ in range(L)]
    tau = [cp.Variable(nonneg=True) for _ in range(L)]
    Dv = [cp.Variable(m) for _ in range(L)]
    t = cp.Variable()
    blocks = _lemma1_blocks_cp(ctx, Wz, H, tau, Dv, o.decay_rate, tau_form=True)
    cons = [_sym(b) << t * np.eye(b.shape[0]) for b in blocks]
    cons += [Dv[ctx.origin] == 0, t >= -1.0]
    for i, j in enumerate(ctx.mirror):
        if j is not None and j < i:
            cons.append(Dv[i] == -Dv[j])
    prob = cp.Problem(cp.Minimize(t), cons + _design_constraints(ctx, Wz, H, o))
    solver.solve(prob)
    if Dv[0].value is None:
        return None
    return [np.asarray(d.value, float).reshape(m) for d in Dv]


# ----------------------------------------------------------------------------- Theorem 2

def _bmat(rows):
    """The block matrix of ``rows``: filled in place when every entry is a 2-D number array
    (the affine maps evaluate a block thousands of times per search; ``np.block`` was a
    quarter of the search's time), ``cp.bmat`` otherwise."""
    if all(isinstance(x, np.ndarray) and x.ndim == 2 for r in rows for x in r):
        hs = [r[0].shape[0] for r in rows]
        ws = [x.shape[1] for x in rows[0]]
        out = np.empty((sum(hs), sum(ws)))
        i = 0
        for r, h in zip(rows, hs):
            j = 0
            for x, w in zip(r, ws):
                if x.shape != (h, w):
                    raise ValueError(f"block of shape {x.shape} where ({h}, {w}) belongs")
                out[i:i + h, j:j + w] = x
                j += w
            i += h
        return out
    import cvxpy as cp

    return cp.bmat(rows)


def _theorem2_block(ctx: _Ctx, i: int, P, Ki, czi, epsi, form: str, decay: float, eta,
                     young: float = 1.0):
    """Theorem 2's block of slab i (scaled; eq. ``lmi2`` or the exact extension).

    ``P``, ``Ki`` and the multipliers ``eta`` (one for the origin slab, three otherwise) are
    numbers or cvxpy expressions; with numbers the block is a numpy array (the affine form of
    :func:`_theorem2_affine` evaluates it so). ``czi = [C_z; D_z]`` is the slab's affine term.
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
        return _bmat(rows)
    e1, e2, e3 = eta
    N = ctx.N
    q = ctx.q[i].reshape(N, 1)
    f = ctx.f[i]
    c = np.asarray(czi, float).reshape(N, 1)
    col = P @ c - e3 * f * q
    corner = e2 * eg * eg - e3 * (f * f - 1.0)
    corner = np.array([[corner]]) if isinstance(corner, (int, float, np.floating)) else \
        _reshape11(corner)
    zr = np.zeros((r, r))
    z1 = np.zeros((r, 1))
    rows = [[Lam + e1 * ef * ef * T2 - e3 * (q @ q.T), X, X, col],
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
    return _bmat(rows)


def _reshape11(x):
    import cvxpy as cp

    return cp.reshape(x, (1, 1), order="C")


def _theorem2_blocks_cp(ctx: _Ctx, P, K, cz, eps, form: str, decay: float = 0.0,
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
            tuple(cp.Variable(nonneg=True) for _ in range(3))
        etas.append(eta[0] if i == ctx.origin else eta)
        out.append(_theorem2_block(ctx, i, P, K[i], cz[i], eps[i], form, decay, eta, young))
    return out, etas


def _theorem2_affine(ctx: _Ctx, Kz, cz, eps, form: str, decay: float, young: float = 1.0):
    """Theorem 2's blocks for fixed gains as affine maps (:func:`_affine_map`): per slab
    ``(F0, F)`` with ``vec(block_i) = F0 + F [svec(P); eta_i]`` (coordinates of
    :func:`_sym_basis`); each block is linear in (P, eta) for fixed K, so this is exact."""
    basis = _sym_basis(ctx.N)
    nP = len(basis)
    out = []
    for i in range(len(ctx.Abar)):
        ne = 1 if i == ctx.origin else 3
        out.append(_affine_map(
            lambda x, i=i: _theorem2_block(ctx, i, _sym_of(x[:nP], basis), Kz[i], cz[i],
                                           eps[i], form, decay, tuple(x[nP:].tolist()),
                                           young),
            nP + ne))
    return out


class _Phase1Program:
    """Theorem 2's phase 1 for fixed gains as one parametrised cvxpy problem (DPP):
    minimise t s.t. ``sym(mat(F0_i + F_i [svec(P); eta_i])) <= t I``, ``P >= 0``,
    ``trace(P) = N``, with ``(F0_i, F_i)`` (:func:`_theorem2_affine`) as parameters.

    The search scores hundreds of (gains, eps, Young weight) triples on one partition; they
    differ only in these numbers. cvxpy compiles the problem once and later solves only map
    the new parameter values (measured on boost: its compilation was 60 of the search's 100 s).
    """

    def __init__(self, N: int, origin: int, shapes: tuple[tuple[int, int], ...]):
        import cvxpy as cp

        self.p, P, self.basis = _sym_var(N)
        self.t = cp.Variable()
        self.etas, self.params = [], []
        cons = [P >> 0, cp.trace(P) == N]
        for i, (size, nz) in enumerate(shapes):
            e = cp.Variable(1 if i == origin else 3, nonneg=True)
            F0, F = cp.Parameter(size), cp.Parameter((size, nz))
            blk = _affine_block(F0, F, cp.hstack([self.p, e]))
            cons.append(_sym(blk) << self.t * np.eye(blk.shape[0]))
            self.etas.append(e)
            self.params.append((F0, F))
        self.prob = cp.Problem(cp.Minimize(self.t), cons)

    def solve(self, maps, solver: _Solver) -> str:
        for (F0, F), (a0, a) in zip(self.params, maps):
            F0.value, F.value = a0, a
        for v in self.prob.variables():     # no stale values when both solvers fail
            v.value = None
        return solver.solve(self.prob)


#: How many compiled phase-1 programs a thread keeps (a partition's search reuses one).
PHASE1_PROGRAMS = 8
_PHASE1_LOCAL = threading.local()


def _phase1_programs() -> dict:
    """This thread's compiled programs by shape, least recently used first (per thread: a
    program's parameters are set and solved in one go)."""
    progs = getattr(_PHASE1_LOCAL, "programs", None)
    if progs is None:
        progs = _PHASE1_LOCAL.programs = {}
    return progs


def _phase1_program(N: int, origin: int, maps) -> _Phase1Program:
    """The :class:`_Phase1Program` of this shape (compiled on first use, then reused)."""
    progs = _phase1_programs()
    key = (N, origin, tuple((F0.size, F.shape[1]) for F0, F in maps))
    prog = progs.pop(key, None)
    if prog is None:
        prog = _Phase1Program(N, origin, key[2])
    progs[key] = prog                       # most recently used last
    while len(progs) > PHASE1_PROGRAMS:
        progs.pop(next(iter(progs)))
    return prog


def _theorem2_solve(ctx: _Ctx, Kz, cz, eps, o: _Opts, solver: _Solver, *, mode: str,
                    decay: float = 0.0):
    """mode 'final': strict LMIs, box normalisation (+ invariant objective);
    mode 'phase1': minimise the largest eigenvalue t with trace(P_z) = N.

    The blocks enter through their affine form (:func:`_theorem2_affine`)."""
    import cvxpy as cp

    N = ctx.N
    maps = _theorem2_affine(ctx, Kz, cz, eps, o.form, decay, _young(o))
    if mode == "phase1":
        prog = _phase1_program(N, ctx.origin, maps)
        status = prog.solve(maps, solver)
        p, etas, t, basis = prog.p, prog.etas, prog.t, prog.basis
    else:
        t = None
        p, P, basis = _sym_var(N)
        etas, blocks = [], []
        for i, (F0, F) in enumerate(maps):
            e = cp.Variable(1 if i == ctx.origin else 3, nonneg=True)
            etas.append(e)
            blocks.append(_affine_block(F0, F, cp.hstack([p, e])))
        ms = 10.0 * o.margin
        cons = [_neg(b, ms) for b in blocks] + [_sym(P) >> ms * np.eye(N)]
        for k in range(N):
            ek = np.zeros((N, 1))
            ek[k] = 1.0
            rk = ctx.reach[k] * (1.0 - 1e-6)
            cons.append(_sym(cp.bmat([[P, ek], [ek.T, np.array([[rk * rk]])]])) >> 0)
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
    return status, _sym(_sym_of(p.value, basis)), eta0, eta, \
        (None if t is None else float(t.value))


#: Bisection steps of the sliding-motion decay (``_with_decay``).
DECAY_STEPS = 7


def _sliding_decay_ok(ctx: _Ctx, Kz, cz, eps, o: _Opts, solver: _Solver, a: float):
    _, Pz, e0, et, _ = _theorem2_solve(ctx, Kz, cz, eps, o, solver, mode="final", decay=a)
    return None if Pz is None else (Pz, e0, et)


def _with_decay(ctx: _Ctx, Kz, cz, eps, o: _Opts, solver: _Solver, found):
    """Re-solve the final Theorem 2 with half the largest sliding-motion decay rate it admits.

    Theorem 2 alone proves ``Vdot < 0`` of the ideal sliding motion with no rate; the loop the
    generated code closes (smoothed sign, Euler steps) is a perturbation of it and needs one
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
        got = _sliding_decay_ok(ctx, Kz, cz, eps, o, solver, float(given))
        return found if got is None else got
    lo, hi = 0.0, 1e-3
    for _ in range(12):                 # bracket: hi infeasible
        if _sliding_decay_ok(ctx, Kz, cz, eps, o, solver, hi) is None:
            break
        lo, hi = hi, 4.0 * hi
    else:
        hi = 2.0 * lo
    for _ in range(DECAY_STEPS):
        mid = 0.5 * (lo + hi) if lo > 0.0 else 0.25 * hi
        if _sliding_decay_ok(ctx, Kz, cz, eps, o, solver, mid) is None:
            hi = mid
        else:
            lo = mid
    if lo <= 0.0:
        return found
    got = _sliding_decay_ok(ctx, Kz, cz, eps, o, solver, 0.5 * lo)
    return found if got is None else got


def _gain_step(ctx: _Ctx, Pz: np.ndarray, eps, Dz, o: _Opts, solver: _Solver):
    """K-step of the alternation: P fixed; variables K_z and the multipliers. Minimises the
    largest eigenvalue t of Theorem 2's blocks and of Lemma 1's blocks at W_z = P_z^-1 (a
    common t, so the nominal loop stays certifiable). Returns scaled gains or None."""
    import cvxpy as cp

    N, m, L = ctx.N, ctx.m, len(ctx.Abar)
    Wz = np.linalg.inv(Pz)
    Wz = _sym(Wz / np.linalg.eigvalsh(Wz)[0])
    K = [cp.Variable((m, N)) for _ in range(L)]
    H = [K[i] @ Wz for i in range(L)]
    lam = [cp.Variable(nonneg=True) for _ in range(L)]
    t = cp.Variable()
    cz = [np.concatenate([ctx.Cz[i], Dz[i]]) for i in range(L)]
    blocks, _ = _theorem2_blocks_cp(ctx, Pz, K, cz, eps, o.form, young=_young(o))
    l1 = _lemma1_blocks_cp(ctx, Wz, H, lam, Dz, o.decay_rate)
    cons = [_sym(b) << t * np.eye(b.shape[0]) for b in blocks + l1]
    cons += _design_constraints(ctx, Wz, H, o) + [t >= -1.0]
    prob = cp.Problem(cp.Minimize(t), cons)
    solver.solve(prob)
    if K[0].value is None:
        return None
    return [np.asarray(k.value, float) for k in K]


def _lemma1_fixed_gain(ctx: _Ctx, Kz, Dz, o: _Opts, solver: _Solver):
    """Lemma 1 for fixed gains (after a K-step): LMIs in (W, lambda), H_i = K_i W."""
    import cvxpy as cp

    N, L = ctx.N, len(ctx.Abar)
    W = cp.Variable((N, N), symmetric=True)
    lam = [cp.Variable(nonneg=True) for _ in range(L)]
    H = [np.asarray(Kz[i]) @ W for i in range(L)]
    ms = 10.0 * o.margin
    blocks = _lemma1_blocks_cp(ctx, W, H, lam, Dz, o.decay_rate)
    cons = [_sym(W) >> np.eye(N)] + [_neg(b, ms) for b in blocks]
    cons += [lam[i] >= ms for i in range(L) if i != ctx.origin]
    solver.solve(cp.Problem(cp.Minimize(0), cons))
    if W.value is None or any(lam[i].value is None for i in range(L) if i != ctx.origin):
        return None, None
    return _sym(np.asarray(W.value, float)), \
        [None if i == ctx.origin else float(lam[i].value) for i in range(L)]


# ----------------------------------------------------------------------------- assembly

def _slab_dicts(palm, K, D):
    return [{"A": s.A, "B": s.B, "C": s.C, "D": D[s.index], "Q": s.Q, "f": s.f,
             "contains_origin": s.contains_origin, "K": K[s.index]} for s in palm.slabs]


def _eps_per_slab(bounds: Bounds, o: _Opts) -> tuple[tuple[float, float], ...]:
    out = []
    for sb in bounds.slabs:
        origin = sb.index == bounds.palm.origin_slab
        if o.per_slab_eps:
            out.append((float(sb.eps_f), 0.0 if origin else float(sb.eps_g)))
        elif origin:
            out.append((float(bounds.eps_f0.value), 0.0))
        else:
            out.append((float(bounds.eps_f.value), float(bounds.eps_g.value)))
    return tuple(out)


def euler_dt(K, palm) -> tuple[float, float]:
    """(largest |eig|, largest stable forward-Euler step) of the nominal closed loops.

    The sampled controller integrates ``u <- u + dt * udot``; for an eigenvalue ``lambda`` with
    negative real part, ``|1 + dt lambda| < 1`` iff ``dt < -2 Re(lambda) / |lambda|^2``.
    """
    fastest, dt = 0.0, float("inf")
    for s in palm.slabs:
        Acl = np.vstack([s.Abar, K[s.index]])
        ev = np.linalg.eigvals(Acl)
        fastest = max(fastest, float(np.max(np.abs(ev))))
        for lam in ev:
            if lam.real < 0:
                dt = min(dt, float(-2.0 * lam.real / abs(lam) ** 2))
            else:
                dt = 0.0
    return fastest, dt


def _table(checks) -> list[tuple[str, int | None, float]]:
    return [(c.label, c.slab, c.max_eig) for c in checks]


def _phys_K(ctx: _Ctx, Kz):
    return [ctx.h[ctx.n:, None] * np.asarray(k) / ctx.h[None, :] for k in Kz]


def _attempt(bounds: Bounds, o: _Opts, solver: _Solver, progress: Progress,
             log: list[str], diagnose: bool = True) -> Synthesis:
    palm = bounds.palm
    ctx = _context(palm, o.rows_mode)
    h, n, L = ctx.h, ctx.n, len(palm.slabs)
    eps = _eps_per_slab(bounds, o)
    label = f"{L} slabs, eps mode {bounds.mode}, form {o.form}"
    if o.speed_limit is not None:
        label += f", speed_limit {o.speed_limit:.4g}"
    # ---- Algorithm 1 + Lemma 1
    with progress.task("Lemma 1 (gains, offsets)", total=None) as task:
        ok, status, Wz, Hz, lam, Dz = _lemma1_stage(ctx, palm, o, solver, task.advance)
    if not ok:
        table = _lemma1_table(ctx, palm, Dz, o, solver)
        log.append(f"{label}: Lemma 1 infeasible ({status})")
        raise InfeasibleError(
            f"Lemma 1 (eq. lemmaf) has no certified solution on {L} slabs", table=table,
            hint=_hint(table, o), attempts=log)
    Kz = [Hz[i] @ np.linalg.inv(Wz) for i in range(L)]
    # ---- Theorem 2, with the K/P alternation if needed
    cz = [np.concatenate([ctx.Cz[i], Dz[i]]) for i in range(L)]
    lam1 = lam
    W1 = Wz
    res = None
    with progress.task("Theorem 2 (sliding surface)", total=None) as task:
        for rnd in range(o.alternations + 1):
            status, Pz, eta0, eta, _ = _theorem2_solve(ctx, Kz, cz, eps, o, solver, mode="final")
            task.advance()
            if Pz is not None:
                cand = _assemble(bounds, ctx, o, eps, Kz, Dz, W1, lam1, Pz, eta0, eta)
                if all(c.ok for c in cand[1]):
                    res = cand[0]
                    break
            if rnd == o.alternations:
                break
            _, Pp, _, _, tp = _theorem2_solve(ctx, Kz, cz, eps, o, solver, mode="phase1")
            if Pp is None:
                break
            progress.log(f"alternation {rnd + 1}: Theorem 2 largest eigenvalue {tp:.3g}")
            newK = _gain_step(ctx, Pp, eps, Dz, o, solver)
            if newK is None:
                break
            W1n, lam1n = _lemma1_fixed_gain(ctx, newK, Dz, o, solver)
            if W1n is None:
                progress.log(f"alternation {rnd + 1}: Lemma 1 fails for the new gains; stop")
                break
            Kz, W1, lam1 = newK, W1n, lam1n
    if res is None:
        Pp = None
        if diagnose:
            _, Pp, e0, et, tp = _theorem2_solve(ctx, Kz, cz, eps, o, solver, mode="phase1")
        if Pp is not None:
            blocks = certify.theorem2_blocks(
                h, n, _slab_dicts(palm, _phys_K(ctx, Kz), _phys_D(ctx, Dz)),
                _phys_P(ctx, Pp), _surface(ctx, Pp, o), e0, et, eps, form=o.form,
                rows=ctx.rows, young=_young(o))
            table = _table([c for c in certify.check_blocks(blocks, o.margin)
                            if c.label in ("theorem2.origin", "theorem2.slab")])
        else:
            table = [("theorem2.slab", None, float("inf"))]
        worst = max(r[2] for r in table)
        log.append(f"{label}: Theorem 2 infeasible" + (
            f" (largest eigenvalue {worst:.3g})" if diagnose else ""))
        exc = InfeasibleError(
            f"Theorem 2 (eq. lmi2, form {o.form}) has no certified solution on {L} slabs "
            f"with eps_f0={bounds.eps_f0.value:.4g}, eps_f={bounds.eps_f.value:.4g}, "
            f"eps_g={bounds.eps_g.value:.4g} ({bounds.mode})",
            table=table, hint=_hint(table, o, bounds.mode), attempts=log,
            fastest=euler_dt(_phys_K(ctx, Kz), palm)[0])
        raise exc
    log.append(f"{label}: designed")
    return res


def _initial_offsets(ctx: _Ctx, o: _Opts, L: int):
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


def _lemma1_stage(ctx: _Ctx, palm, o: _Opts, solver: _Solver, tick=lambda: None):
    """Algorithm 1 + Lemma 1: (ok, status, Wz, Hz, lam, Dz); ok means every LMI re-checked."""
    Dz, searches = _initial_offsets(ctx, o, len(palm.slabs))
    ok, status, Wz, Hz, lam = False, "not run", None, None, None
    for rnd in range(searches + 1):
        status, Wz, Hz, lam, _ = _lemma1_solve(ctx, Dz, o, solver)
        tick()
        ok = Wz is not None and all(
            c.ok for c in _lemma1_checks(ctx, palm, Wz, Hz, lam, Dz, o))
        if ok or rnd == searches:
            break
        _, Wp, _, _, _ = _lemma1_solve(ctx, Dz, o, solver, phase1=True)
        if Wp is None:
            break
        Wn = Wp / max(np.linalg.eigvalsh(Wp)[0], 1e-12)
        newD = _offset_step(ctx, _sym(Wn), o, solver)
        if newD is None:
            break
        Dz = newD
    return ok, status, Wz, Hz, lam, Dz


def _lemma1_table(ctx: _Ctx, palm, Dz, o: _Opts, solver: _Solver):
    """Phase-1 eigenvalues of Lemma 1 (positive = the LMI that fails), for the diagnosis."""
    _, Wp, Hp, lp, _ = _lemma1_solve(ctx, Dz, o, solver, phase1=True)
    if Wp is None:
        return [("lemma1.origin", ctx.origin, float("inf"))]
    Wp = Wp / max(np.linalg.eigvalsh(Wp)[0], 1e-12)
    return _table(_lemma1_checks(ctx, palm, Wp, Hp, lp, Dz, o, skip_norm=True))


_SLOWDOWN = (0.5, 0.25, 0.125)


def _coupled(bounds: Bounds, o: _Opts, solver: _Solver, progress: Progress,
             log: list[str]) -> Synthesis:
    """Lemma 1 -> Theorem 2 with the explicit coupling of ``design.coupling``.

    ``"none"``: one Lemma 1 solve, then Theorem 2. ``"auto"`` (when neither ``input_speed``
    nor ``speed_limit`` is given): if Theorem 2 fails, Lemma 1 is solved again with a
    ``speed_limit`` of 1/2, 1/4, 1/8 of the fastest closed-loop eigenvalue of the failed gains
    (slower input loops were measured to help Theorem 2 for Chua, and they relax the sample
    time); every try is one line of ``attempts``.
    """
    auto = o.coupling == _opt.COUPLING_AUTO and o.speed_limit is None and o.input_speed is None
    try:
        return _attempt(bounds, o, solver, progress, log)
    except InfeasibleError as exc:
        fastest = exc.fastest
        if not auto or not fastest:   # no coupling asked for, or Lemma 1 itself failed
            raise
        first = exc
    for factor in _SLOWDOWN:
        limit = round(float(fastest) * factor, 1)
        progress.log(f"coupling: Lemma 1 again with speed_limit {limit:g}")
        try:
            return _attempt(bounds, replace(o, speed_limit=limit), solver, progress, log,
                            diagnose=False)
        except InfeasibleError:
            continue
    # the uncoupled attempt's diagnosis is the informative one; the log lists every try
    raise InfeasibleError(first.message, table=first.table, hint=first.hint, attempts=log)


def _phys_D(ctx: _Ctx, Dz):
    return [ctx.h[ctx.n:] * np.asarray(d, float) for d in Dz]


def _phys_P(ctx: _Ctx, Pz):
    return _sym(Pz / np.outer(ctx.h, ctx.h))


def _surface(ctx: _Ctx, Pz, o: _Opts) -> np.ndarray:
    """S = R2^T P (paper) or [0, I_m] (exact extension, L = 0), physical."""
    if o.form == _opt.PAPER_FORM:
        return _phys_P(ctx, Pz)[ctx.n:, :].copy()
    return np.hstack([np.zeros((ctx.m, ctx.n)), np.eye(ctx.m)])


def _lemma1_checks(ctx, palm, Wz, Hz, lam, Dz, o, skip_norm: bool = False):
    h = ctx.h
    W = Wz * np.outer(h, h)
    H = [h[ctx.n:, None] * np.asarray(x) * h[None, :] for x in Hz]
    Kp = [np.linalg.solve(W.T, x.T).T for x in H]
    blocks = certify.lemma1_blocks(h, ctx.n, _slab_dicts(palm, Kp, _phys_D(ctx, Dz)), W, H,
                                   lam, o.decay_rate)
    if skip_norm:
        blocks = [b for b in blocks if b.label in ("lemma1.origin", "lemma1.slab")]
    return certify.check_blocks(blocks, o.margin)


def _assemble(bounds, ctx: _Ctx, o: _Opts, eps, Kz, Dz, Wz, lam, Pz, eta0, eta):
    """Map a solution back to physical coordinates, re-check every LMI, build the record."""
    palm = bounds.palm
    h, n = ctx.h, ctx.n
    K = _phys_K(ctx, Kz)
    D = _phys_D(ctx, Dz)
    W = _sym(Wz * np.outer(h, h))
    H = [K[i] @ W for i in range(len(K))]
    # K is recomputed from the stored (W, H) so the certificate and the gains agree exactly.
    K = [np.linalg.solve(W.T, x.T).T for x in H]
    P = _phys_P(ctx, Pz)
    S = _surface(ctx, Pz, o)
    slabs = _slab_dicts(palm, K, D)
    l1 = certify.check_blocks(certify.lemma1_blocks(h, n, slabs, W, H, lam, o.decay_rate),
                              o.margin)
    t2 = certify.check_blocks(certify.theorem2_blocks(h, n, slabs, P, S, eta0, eta, eps,
                                                      form=o.form, rows=ctx.rows,
                                                      young=_young(o)), o.margin)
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
                                     form=o.form, rows=ctx.rows, young=_young(o)),
        invariant_set=inv, scaling=h.copy(), margin=o.margin, sdp_count=0, solver="",
        attempts=(), max_speed=fastest, euler_dt=dt)
    return syn, tuple(l1) + tuple(t2) + tuple(ichecks)


def _hint(table, o: _Opts, mode: str = _opt.CERTIFIED) -> str:
    worst = max(table, key=lambda r: r[2]) if table else ("?", None, 0.0)
    where = f"{worst[0]} on slab {worst[1]}" if worst[1] is not None else worst[0]
    if mode == _opt.EXPLICIT:   # more slabs cannot shrink eps the spec fixes
        tips = ["Consider smaller explicit eps", "a smaller region"]
    else:
        tips = ["Consider --refine (more slabs)", "a smaller region"]
    if worst[0].startswith("theorem2"):
        if o.form == _opt.PAPER_FORM:
            tips.append("design.sliding_form = 'exact' (extension)")
        if not o.per_slab_eps:
            tips.append("design.per_slab_eps = true (extension)")
        if o.rows_mode == _opt.ROWS_ALL:
            tips.append("design.uncertain_rows = 'auto' (extension)")
    return f"Worst: {where} (max eigenvalue {worst[2]:.3g}). " + ", ".join(tips)


def _refined_partition(palm, table) -> tuple[list[float], list[tuple[float, ...]]]:
    """Split the slabs named in the failing rows (and their mirrors) at their midpoints.

    The origin slab [a, b] is split into [a, a/2], [a/2, b/2], [b/2, b] so one slab keeps the
    origin. Operating points: slab centres along theta (0 for the origin slab).
    """
    L = len(palm.slabs)
    bad = {r[1] for r in table if r[1] is not None and r[2] > -1e-12}
    if not bad:
        bad = set(range(L))
    bad |= {L - 1 - i for i in bad}
    theta = np.asarray(palm.theta, float)
    tt = float(theta @ theta)
    bps: list[float] = []
    ops: list[tuple[float, ...]] = []

    def op_at(base, sigma):
        base = np.asarray(base, float)
        return tuple(float(v) for v in base + (sigma - float(theta @ base)) * theta / tt)

    for s in palm.slabs:
        a, b = float(s.lower), float(s.upper)
        if s.index not in bad:
            pieces = [(a, b, s.operating_point)]
        elif s.contains_origin:
            pieces = [(a, a / 2, None), (a / 2, b / 2, np.zeros(palm.N)), (b / 2, b, None)]
        else:
            mid = 0.5 * (a + b)
            pieces = [(a, mid, None), (mid, b, None)]
        for lo, hi, op in pieces:
            if not bps:
                bps.append(lo)
            bps.append(hi)
            if op is None:
                op = op_at(s.operating_point, 0.5 * (lo + hi))
            ops.append(tuple(float(v) for v in op))
    return bps, ops


# ----------------------------------------------------------------------------- design search

@dataclass(frozen=True)
class Attempt:
    """One row of the design search: what was tried, how close Theorem 2 came, how long it took.

    ``max_eig`` is Theorem 2's phase-1 largest eigenvalue (trace(P_z) = N normalisation;
    negative means strictly feasible, the quantity the search maximises the margin of);
    ``eps_scale`` is the largest k for which k times the eps used is still feasible (the margin
    figure; measured for the chosen design and for the closest miss only).
    """

    slabs: int
    lemma1: str
    eps: str
    result: str
    max_eig: float | None = None
    eps_scale: float | None = None
    seconds: float = 0.0
    half_widths: tuple[float, ...] | None = None   # certified set along each axis (designed)
    box_scale: float = 1.0      # the spec's box scaled by this (a region fallback/search probe)

    def line(self) -> str:
        s = f"{self.slabs} slabs | Lemma 1: {self.lemma1} | eps: {self.eps} | {self.result}"
        if self.box_scale != 1.0:
            s = f"box x{self.box_scale:.4g} | " + s
        if self.max_eig is not None:
            s += f" | max eig {self.max_eig:.3g}"
        if self.eps_scale is not None:
            s += f" | eps margin k = {self.eps_scale:.3g}"
        if self.half_widths is not None:
            s += " | set " + ", ".join(f"{v:.3g}" for v in self.half_widths)
        return s

    def record(self) -> dict:
        """The deterministic part (no time): what design.json and report.md store."""
        out = {"slabs": self.slabs, "lemma1": self.lemma1, "eps": self.eps,
               "result": self.result, "max_eig": self.max_eig, "eps_scale": self.eps_scale,
               "half_widths": None if self.half_widths is None else list(self.half_widths)}
        if self.box_scale != 1.0:       # rows on the spec's own box carry no key
            out["box_scale"] = self.box_scale
        return out


#: Lemma 1 variants the search tries, in order: (condition_bound, decay_rate). A bounded
#: condition number of W_z (0.01 I <= W_z <= I in box-scaled coordinates) with a decay rate
#: was measured to make Theorem 2 feasible on unseen plants where W_z >= I failed; the last
#: entry is the first release's normalisation.
LEMMA1_VARIANTS: tuple[tuple[float | None, float], ...] = (
    (0.01, 0.5), (0.01, 0.0), (None, 0.0), (0.001, 2.0))
#: Points t of the certified (eps_f, eps_g) line per slab: (t R_j, (1 - t) A_j) with R_j, A_j
#: the certified sups of ||e||/||xbar|| and ||e||; t = 1/2 is the paper's split (eq. norm11).
EPS_POINTS: tuple[float, ...] = (0.5, 0.25, 0.75, 0.1, 0.9, 0.03, 0.97)
#: Young weights mu of Theorem 2's cross-term bounds (:func:`ismpc_gen.certify.theorem2_blocks`)
#: the search tries when the printed mu = 1 fails on every eps point: these first (in order,
#: stopping at the first feasible), then half and twice the two best (:func:`_young_search`).
#: Measured: with a fixed mu per search, Van der Pol's eps margin went 1.23 (mu = 1) -> 2.17
#: (mu = 8), infeasible at 16. With the scan dc_motor and pendulum_actuator design on their own
#: boxes (neither did at mu = 1) at mu = 2048 and 16. Phase 1's eigenvalue ranks the weights
#: only roughly: it shrinks towards 0 as mu grows, so the best alone sent the paper's pendulum
#: box to 1024 -> 512, 2048 and missed its design; the scan there succeeds only after moving
#: to the eps point t = 0.03 and scanning the weights again (mu = 64). A grid up to 256 left
#: dc_motor needing a refinement (13 slabs, 63 s) that 1024 (then 2048) did not (9 slabs).
YOUNG_GRID: tuple[float, ...] = (4.0, 16.0, 64.0, 256.0, 1024.0, 0.25)


def _l1_label(o: _Opts) -> str:
    norm = "W_z >= I" if o.condition_bound is None else f"W_z in [{o.condition_bound:g}, 1]"
    parts = [norm, f"decay {o.decay_rate:g}"]
    if o.speed_limit is not None:
        parts.append(f"speed <= {o.speed_limit:.4g}")
    if o.input_speed is not None:
        parts.append(f"input_speed {o.input_speed:g}")
    return ", ".join(parts)


def _lemma1_options(o: _Opts) -> list[_Opts]:
    """The Lemma 1 variants to try; a key the spec set explicitly is never overridden."""
    if not o.search:
        return [o]
    out: list[_Opts] = []
    for cb, dr in LEMMA1_VARIANTS:
        v = replace(o, condition_bound=o.condition_bound if "condition_bound" in o.given else cb,
                    decay_rate=o.decay_rate if "decay_rate" in o.given else dr)
        if v not in out:
            out.append(v)
    return out


def _slab_sups(bounds: Bounds, j: int) -> tuple[float, float]:
    """(R_j, A_j): the sups of ||e||/||xbar|| and ||e|| the eps of slab j must cover."""
    sb = bounds.slabs[j]
    if bounds.mode == _opt.CERTIFIED:
        return float(sb.error_ratio.upper), float(sb.error_abs.upper)
    return 2.0 * float(sb.eps_f), 2.0 * float(sb.eps_g)   # sampled: the paper's halves, doubled


def _eps_candidates(bounds: Bounds, o: _Opts) -> list[tuple[str, tuple]]:
    """Per-slab eps pairs to try: points of the certified line, or the bounds stage's pair.

    Every point is valid: ||e_j|| <= min(R_j ||xbar||, A_j) <= t R_j ||xbar|| + (1 - t) A_j.
    """
    name = "the spec's explicit eps" if bounds.mode == _opt.EXPLICIT else \
        f"{bounds.split} split ({bounds.mode})"
    fixed = [(name, _eps_per_slab(bounds, o))]
    if bounds.mode == _opt.EXPLICIT or not o.per_slab_eps or o.eps_split == _opt.SPLIT_TRADEOFF:
        return fixed
    ts = (0.5,) if o.eps_split == _opt.SPLIT_PAPER or not o.search else EPS_POINTS
    out = []
    if o.search and o.eps_split == _opt.SPLIT_SEARCH and bounds.split == _opt.SPLIT_SEARCH \
            and bounds.mode == _opt.CERTIFIED:
        out.append(("cutting-plane pairs", _eps_per_slab(bounds, o)))
    for t in ts:
        eps = []
        for s in bounds.palm.slabs:
            if s.contains_origin:
                eps.append((float(bounds.slabs[s.index].eps_f), 0.0))
            else:
                R, A = _slab_sups(bounds, s.index)
                eps.append((t * R, (1.0 - t) * A))
        out.append(("t = 0.5 (paper split)" if t == 0.5 else f"t = {t:g}", tuple(eps)))
    return out


def _scan(cands, scored):
    """The eps points in the order the search scores them: all of them when they are not the
    line of EPS_POINTS; otherwise t = 0.5, 0.1, 0.9, then the two points beside the best so
    far (``scored`` holds (max_eig, name, eps) of the points already scored)."""
    line = [c for c in cands if c[0].startswith("t = ")]
    by_t = {t: c for t, c in zip(EPS_POINTS, line)} if len(line) == len(EPS_POINTS) else None
    if by_t is None:
        yield from cands
        return
    yield from (c for c in cands if not c[0].startswith("t = "))
    for t in (0.5, 0.1, 0.9):
        yield by_t[t]
    names = {c[0]: t for t, c in by_t.items()}
    name = min((r for r in scored if r[1] in names), key=lambda r: r[0])[1]
    best_t = names[name]
    nxt = {0.5: (0.25, 0.75), 0.1: (0.03, 0.25), 0.9: (0.97, 0.75)}[best_t]
    for t in nxt:
        yield by_t[t]


def _theorem2_phase1(ctx: _Ctx, palm, Kz, Dz, eps, o: _Opts, solver: _Solver):
    """(largest eigenvalue t, per-LMI table) of Theorem 2's phase 1 for fixed gains."""
    cz = [np.concatenate([ctx.Cz[i], Dz[i]]) for i in range(len(Kz))]
    _, Pp, e0, et, tp = _theorem2_solve(ctx, Kz, cz, eps, o, solver, mode="phase1")
    if Pp is None:
        return float("inf"), [("theorem2.slab", None, float("inf"))]
    blocks = certify.theorem2_blocks(
        ctx.h, ctx.n, _slab_dicts(palm, _phys_K(ctx, Kz), _phys_D(ctx, Dz)), _phys_P(ctx, Pp),
        _surface(ctx, Pp, o), e0, et, eps, form=o.form, rows=ctx.rows, young=_young(o))
    table = _table([c for c in certify.check_blocks(blocks, o.margin)
                    if c.label in ("theorem2.origin", "theorem2.slab")])
    return float(max(r[2] for r in table)), table


def _eps_scale(ctx: _Ctx, palm, Kz, Dz, eps, o: _Opts, solver: _Solver, lo: float,
               hi: float, steps: int = 6) -> float:
    """Largest k in [lo, hi] (bisection) with Theorem 2 feasible at k * eps (phase 1 < 0)."""
    def feasible(k):
        scaled = tuple((k * a, k * b) for a, b in eps)
        return _theorem2_phase1(ctx, palm, Kz, Dz, scaled, o, solver)[0] < 0

    if feasible(hi):
        return hi
    for _ in range(steps):
        mid = 0.5 * (lo + hi) if lo > 0 else hi / 4.0 if hi > 1e-3 else 0.5 * hi
        if feasible(mid):
            lo = mid
        else:
            hi = mid
        if lo > 0 and hi / lo < 1.1:
            break
    return lo


@dataclass
class _Best:
    """The closest miss so far (for the diagnosis and the refinement)."""

    max_eig: float = float("inf")
    table: list | None = None
    o: _Opts | None = None
    eps: tuple | None = None
    Kz: list | None = None
    Dz: list | None = None
    lemma1_failed: bool = True
    k: float | None = None             # its eps margin in [0, 1] (when measured)
    weighted: _Best | None = None      # the closest miss among the Young-weighted rows

    def offer(self, tp, table, o, eps, Kz, Dz) -> None:
        """Keep (tp, table, ...) when its largest eigenvalue tp is the smallest so far."""
        if tp < self.max_eig:
            self.max_eig, self.table, self.o, self.eps = tp, table, o, eps
            self.Kz, self.Dz, self.lemma1_failed = Kz, Dz, False


def _set_size(syn: Synthesis) -> float:
    """Sum over the states of log(certified half-width / box half-width): larger is better."""
    if syn.invariant_set is None:
        return -float("inf")
    n = len(syn.bounds.palm.spec.states)
    return float(sum(np.log(max(a, 1e-300) / h) for a, h in
                     zip(syn.invariant_set.max_abs[:n], syn.scaling[:n])))


def _try_variant(bounds: Bounds, ctx: _Ctx, v: _Opts, cands, solver: _Solver,
                 progress: Progress, rows: list[Attempt], best: _Best,
                 l1=None) -> Synthesis | None:
    """One Lemma 1 variant: solve it (or take ``l1``, its solution), score every eps point by
    Theorem 2's phase 1, and make the final (strict, certified-set) solve at the best point
    when it is feasible."""
    palm = bounds.palm
    L = len(palm.slabs)
    label = _l1_label(v)

    def row(*args, t0: float, **kw) -> None:
        rows.append(Attempt(L, label, *args, seconds=round(time.perf_counter() - t0, 3), **kw))
        progress.log("attempt: " + rows[-1].line())

    t0 = time.perf_counter()
    ok, status, Wz, Hz, lam, Dz = l1 if l1 is not None else _lemma1_stage(ctx, palm, v, solver)
    if not ok:
        row("-", f"Lemma 1 infeasible ({status})", t0=t0)
        if best.lemma1_failed and best.table is None:
            best.table, best.o = _lemma1_table(ctx, palm, Dz, v, solver), v
        return None
    Kz = [Hz[i] @ np.linalg.inv(Wz) for i in range(L)]
    scored = []
    for name, eps in _scan(cands, scored):
        tp, table = _theorem2_phase1(ctx, palm, Kz, Dz, eps, v, solver)
        scored.append((tp, name, eps))
        row(name, "Theorem 2 feasible" if tp < 0 else "Theorem 2 infeasible", tp, t0=t0)
        t0 = time.perf_counter()
        best.offer(tp, table, v, eps, Kz, Dz)
    tp, name, eps = min(scored, key=lambda r: r[0])
    if not tp < 0 and v.young is None and v.search and v.form == _opt.PAPER_FORM:
        if best.weighted is None:
            best.weighted = _Best()
        v, tp, name, eps = _young_search(ctx, palm, Kz, Dz, v, cands, scored, solver, row,
                                         best.weighted)
    if not tp < 0:
        return None
    if v.young is not None and "young_weight" not in v.given:
        name = _weighted(name, v.young)
    cz = [np.concatenate([ctx.Cz[i], Dz[i]]) for i in range(L)]
    status, Pz, eta0, eta, _ = _theorem2_solve(ctx, Kz, cz, eps, v, solver, mode="final")
    if Pz is not None:
        syn, checks = _assemble(bounds, ctx, v, eps, Kz, Dz, Wz, lam, Pz, eta0, eta)
        if all(c.ok for c in checks):
            # spend part of the slack on a sliding-motion decay; keep it only if it re-checks
            dPz, de0, deta = _with_decay(ctx, Kz, cz, eps, v, solver, (Pz, eta0, eta))
            if dPz is not Pz:
                dsyn, dchecks = _assemble(bounds, ctx, v, eps, Kz, Dz, Wz, lam, dPz, de0, deta)
                if all(c.ok for c in dchecks):
                    syn, checks = dsyn, dchecks
            kmax = _eps_scale(ctx, palm, Kz, Dz, eps, v, solver, 1.0, 16.0)
            hw = None if syn.invariant_set is None else tuple(syn.invariant_set.max_abs)
            row(name, "designed", tp, eps_scale=kmax, half_widths=hw, t0=t0)
            return replace(syn, eps_scale=kmax, lemma1_label=label, eps_label=name,
                           variant=(v.condition_bound, v.decay_rate))
    row(name, f"final Theorem 2 solve failed its re-check ({status})", tp, t0=t0)
    return None


def _weighted(eps_name: str, mu: float) -> str:
    """An attempt row's eps column at Young weight ``mu`` (``_eps_insensitive`` and the
    README read the ``"; mu = "`` marker)."""
    return f"{eps_name}; mu = {mu:g}"


def _young_search(ctx: _Ctx, palm, Kz, Dz, v: _Opts, cands, scored, solver: _Solver, row,
                  best: _Best):
    """Theorem 2 failed at the printed Young weight mu = 1 on every eps point: a coordinate
    search over (weight, eps point). The weights of ``YOUNG_GRID`` are scored at the best eps
    point, then half and twice the two best; at the best weight every eps point is scored
    again; when that moves the best point, the weights are scanned once more there. Each scan
    stops at the first feasible row. Returns ``(options with young set, max eig, eps name,
    eps)`` of the best (point, weight), or the mu = 1 best when no weight beats it.

    Every weighted row is offered to ``best`` (the weighted closest miss, ``_Best.weighted``).
    Phase 1's eigenvalue shrinks towards 0 as mu grows (the R2 row's corner is
    ``-R2^T P R2 / (2 mu)``), so it ranks weights only roughly: hence the neighbours of the
    two best, and the closest misses compared by eps margin (:func:`_closest`)."""
    tp1, name1, eps1 = min(scored, key=lambda r: r[0])

    def score(mu, name, eps):
        vv = replace(v, young=mu)
        t0 = time.perf_counter()
        tp, table = _theorem2_phase1(ctx, palm, Kz, Dz, eps, vv, solver)
        best.offer(tp, table, vv, eps, Kz, Dz)
        row(_weighted(name, mu), "Theorem 2 feasible" if tp < 0 else "Theorem 2 infeasible",
            tp, t0=t0)
        return tp

    def weights(name, eps, tried):
        """Scan the weights at one eps point; returns the best (mu, eig)."""
        for mu in YOUNG_GRID:
            if mu not in tried:
                tried[mu] = score(mu, name, eps)
                if tried[mu] < 0:
                    return mu, tried[mu]
        top = sorted((k for k in tried if k != 1.0), key=lambda k: tried[k])[:2]
        for nb in (f * w for w in top for f in (2.0, 0.5)):
            if nb not in tried:
                tried[nb] = score(nb, name, eps)
                if tried[nb] < 0:
                    return nb, tried[nb]
        mu = min(tried, key=lambda k: tried[k])
        return mu, tried[mu]

    mu, tp = weights(name1, eps1, {1.0: tp1})
    if mu == 1.0:
        return v, tp1, name1, eps1
    name, eps = name1, eps1
    if tp >= 0:
        out = [(tp, name1, eps1)]
        out += [(score(mu, nm, ep), nm, ep) for nm, ep in cands if nm != name1]
        tp, name, eps = min(out, key=lambda r: r[0])
        if tp >= 0 and name != name1:
            mu2, tp2 = weights(name, eps, {mu: tp})
            if tp2 < tp:
                mu, tp = mu2, tp2
    return replace(v, young=mu), tp, name, eps


def _search_partition(bounds: Bounds, o: _Opts, solver: _Solver, progress: Progress,
                      rows: list[Attempt], best: _Best, deadline: float | None):
    """The Lemma 1 variants x the eps points on one partition.

    Per normalisation variant, Lemma 1 is solved once with free gains; its fastest closed-loop
    eigenvalue F sets the searched input speed: the variant is tried with ``speed_limit`` F/4
    first (slower nominal loops were measured to enlarge the certified set 2-4x and the eps
    margin 3-5x on Chua), then with the free gains, then with F/16. A ``speed_limit`` or
    ``input_speed`` the spec sets is used as given. Without a budget (``deadline`` None) it
    returns at the first certified design.
    """
    palm = bounds.palm
    ctx = _context(palm, o.rows_mode)
    cands = _eps_candidates(bounds, o)
    found: list[Synthesis] = []
    fixed_speed = (o.speed_limit is not None or o.input_speed is not None
                   or "speed_limit" in o.given or o.coupling == "none")
    for v in _lemma1_options(o):
        if found and (deadline is None or time.perf_counter() > deadline):
            break
        if fixed_speed:
            tries = [(v, None)]
        else:
            l1 = _lemma1_stage(ctx, palm, v, solver)
            if not l1[0]:
                _try_variant(bounds, ctx, v, cands, solver, progress, rows, best, l1)
                continue
            Kz = [l1[3][i] @ np.linalg.inv(l1[2]) for i in range(len(palm.slabs))]
            F = float(euler_dt(_phys_K(ctx, Kz), palm)[0])
            tries = [(replace(v, speed_limit=_round_speed(F / 4)), None), (v, l1),
                     (replace(v, speed_limit=_round_speed(F / 16)), None)]
        first = len(rows)
        slow_failed = False
        for vv, l1 in tries:
            if found and (deadline is None or time.perf_counter() > deadline):
                break
            if slow_failed and vv.speed_limit is not None:
                continue    # a smaller disc than one Lemma 1 already failed in
            syn = _try_variant(bounds, ctx, vv, cands, solver, progress, rows, best, l1)
            if syn is not None:
                found.append(syn)
            elif vv.speed_limit is not None and rows[-1].result.startswith("Lemma 1"):
                slow_failed = True
        if found or fixed_speed or not _eps_insensitive(rows[first:]):
            continue
        for speed in (F / 4, F):            # a fast input loop (FACTS: Theorem 2's R2 term)
            syn = _try_variant(bounds, ctx, replace(v, input_speed=_round_speed(speed)), cands,
                               solver, progress, rows, best, None)
            if syn is not None:
                found.append(syn)
                break
    return found


def _eps_insensitive(rows: list[Attempt]) -> bool:
    """Theorem 2 failed on every eps point by nearly the same eigenvalue: the eps are not what
    stops it (it fails as eps -> 0), so the nominal loop must change, not the eps.

    Theorem 2's ``2 P R2 (R2^T P R2)^-1 R2^T P`` term needs a fast input loop (the
    ``u -> udot`` gain must dominate ``P_uu^-1``); the search then tries ``input_speed`` F/4
    and F (F the free Lemma 1 design's fastest closed-loop eigenvalue).
    """
    groups: dict[str, list[float]] = {}
    for r in rows:
        if r.result.startswith("Theorem 2") and r.max_eig is not None and "; mu = " not in r.eps:
            groups.setdefault(r.lemma1, []).append(float(r.max_eig))
    if not groups:
        return False
    return all(len(e) >= 2 and min(e) > 0.0 and max(e) - min(e) <= 0.25 * min(e)
               for e in groups.values())


def _round_speed(r: float) -> float:
    """A speed limit rounded to 3 significant digits (readable, and deterministic)."""
    return float(f"{r:.3g}")


def _search(bounds: Bounds, o: _Opts, solver: _Solver, progress: Progress, limit: int,
            t_start: float) -> Synthesis:
    """The design search (README, "Design search"): Lemma 1 variants x eps points, then
    adaptive refinement where the binding Theorem 2 LMI is; deterministic for a given spec."""
    rows: list[Attempt] = []
    deadline = t_start + o.budget if o.budget > 0 else None
    current = bounds
    designs: list[Synthesis] = []
    prev_k: float | None = None
    escalated = False
    for attempt in range(limit + 1):
        best = _Best()
        with progress.task(f"design search: {len(current.palm.slabs)} slabs", total=None):
            designs += _search_partition(current, o, solver, progress, rows, best, deadline)
        if designs and (deadline is None or time.perf_counter() > deadline):
            break
        if attempt == limit:
            break
        if best.lemma1_failed and not designs:
            break           # refinement does not help a Lemma 1 that fails everywhere
        split_all = False
        miss = best
        if not designs:
            miss = _closest(current, best, solver)
            why = _refinement_futile(current, miss.k, prev_k)
            escalate, why = _escalation(why, _off_theta(current.palm), escalated)
            if escalate:
                # the targeted split did not help: split every slab once before giving up
                escalated = split_all = True
                rows.append(Attempt(len(current.palm.slabs), "-", "-",
                                    f"refinement escalated to every slab: {why}",
                                    miss.max_eig, miss.k))
                progress.log("attempt: " + rows[-1].line())
                why = ""
            prev_k = miss.k if prev_k is None else max(prev_k, miss.k)
            if why:
                rows.append(Attempt(len(current.palm.slabs), "-", "-",
                                    f"refinement stopped: {why}", miss.max_eig, miss.k))
                progress.log("attempt: " + rows[-1].line())
                break
        current = _refine(current, miss, progress, split_all=split_all)
    if not designs:
        raise _infeasible(current, o, best, rows, solver, limit)
    syn = _settle(designs, o, solver, progress, rows)
    return replace(syn, attempts=tuple(r.line() for r in rows),
                   attempt_rows=tuple(rows))


def _settle(designs: list[Synthesis], o: _Opts, solver: _Solver, progress: Progress,
            rows: list[Attempt]) -> Synthesis:
    """gamma, delta and (when the loop is too fast for the sample time) a Lemma 1 speed limit
    chosen for the implemented loop at the spec's sample time (:mod:`ismpc_gen.switching`);
    one attempt row per design tuned, just before that design's "designed" row (so a table
    still ends with the chosen design's). A speed the spec sets is never retried."""
    from . import switching

    def note(syn: Synthesis, ch, seconds: float) -> None:
        L = len(syn.bounds.palm.slabs)
        row = Attempt(L, syn.lemma1_label or "-", syn.eps_label or "-",
                      "implemented loop: not derived" if ch is None else ch.text(),
                      seconds=round(seconds, 3))
        at = next((j for j in range(len(rows) - 1, -1, -1) if rows[j].result == "designed"
                   and (rows[j].slabs, rows[j].lemma1, rows[j].eps) == (row.slabs, row.lemma1,
                                                                         row.eps)), len(rows))
        rows.insert(at, row)
        progress.log("attempt: " + row.line())

    def retry(syn: Synthesis, speed: float) -> list[Synthesis]:
        """The design's own Lemma 1 variant and Young weight, with the speed limit."""
        progress.log(f"implemented loop too fast for the sample time: speed_limit {speed:g}")
        v = replace(o, speed_limit=speed)
        if syn.variant is not None:
            v = replace(v, condition_bound=syn.variant[0], decay_rate=syn.variant[1],
                        given=tuple(v.given) + ("condition_bound", "decay_rate"))
        if syn.theorem2.young not in (None, 1.0):
            v = replace(v, young=syn.theorem2.young)
        return _search_partition(syn.bounds, v, solver, progress, rows, _Best(), None)

    fixed = (o.speed_limit is not None or o.input_speed is not None
             or "speed_limit" in o.given or o.coupling == _opt.COUPLING_NONE)
    chosen = switching.settle(designs, size=_set_size, given=o.given, note=note,
                              retry=None if fixed else retry)
    _chosen_last(rows, chosen)
    return chosen


def _chosen_last(rows: list[Attempt], syn: Synthesis) -> None:
    """Move the chosen design's "designed" row (and its tuning row just before it) to the end
    of the table, after the speed retries' rows: the table ends with what was chosen."""
    key = (len(syn.bounds.palm.slabs), syn.lemma1_label or "-", syn.eps_label or "-")
    at = next((j for j in range(len(rows) - 1, -1, -1) if rows[j].result == "designed"
               and (rows[j].slabs, rows[j].lemma1, rows[j].eps) == key), None)
    if at is None or at == len(rows) - 1:
        return
    first = at - 1 if at > 0 and (rows[at - 1].slabs, rows[at - 1].lemma1,
                                  rows[at - 1].eps) == key and \
        str(rows[at - 1].result).startswith("implemented loop") else at
    moved = rows[first:at + 1]
    del rows[first:at + 1]
    rows.extend(moved)


def _closest(bounds: Bounds, best: _Best, solver: _Solver) -> _Best:
    """The closest miss: of the mu = 1 one (``best``) and the Young-weighted one
    (``best.weighted``), the one with the larger eps margin k (each computed once and kept;
    a tie keeps mu = 1). Phase 1's eigenvalue ranks rows at one weight but not across weights
    (it shrinks towards 0 as mu grows), so the two are compared by k: ranked by eigenvalue,
    cstr's and maglev's closest misses read 0 % of their eps."""
    out = []
    for b in (best, best.weighted):
        if b is None or b.Kz is None:
            continue
        if b.k is None:
            ctx = _context(bounds.palm, b.o.rows_mode)
            b.k = _eps_scale(ctx, bounds.palm, b.Kz, b.Dz, b.eps, b.o, solver, 0.0, 1.0)
        out.append(b)
    return max(out, key=lambda b: b.k)


def _refinement_futile(bounds: Bounds, k: float, prev_k: float | None) -> str:
    """Why more slabs cannot help, measured from the closest miss's eps margin ``k`` ("" when
    refining is worth a try)."""
    if bounds.mode == _opt.EXPLICIT:
        return "the eps are explicit: more slabs cannot shrink them"
    if prev_k is not None and k <= prev_k:
        return (f"the last refinement did not raise the eps margin ({prev_k:.3g} -> "
                f"{k:.3g})")
    off = _off_theta(bounds.palm)
    if off and k < 0.2:
        return (f"Theorem 2 tolerates {100 * k:.3g}% of the eps and f is nonlinear in "
                f"{', '.join(off)}, which theta does not split")
    return ""


def _escalation(why: str, off: list[str], escalated: bool) -> tuple[bool, str]:
    """After a targeted refinement that did not raise the eps margin (``why``): split every
    slab once (True), unless that was done already or f is nonlinear in variables ``off``
    that theta does not split -- splitting every slab cannot shrink that error (measured:
    quadtank 0.32 -> 0.109 at twice the slabs, most of its search time in their bounds)."""
    if not why.startswith("the last refinement"):
        return False, why
    if off:
        return False, (f"{why}, and f is nonlinear in {', '.join(off)}, which theta does not "
                       "split: splitting every slab cannot shrink that error")
    return not escalated, why


def _refine(bounds: Bounds, best: _Best, progress: Progress, *,
            split_all: bool = False) -> Bounds:
    """Split the slabs whose Theorem 2 LMI binds in the closest miss (and their mirrors), or
    every slab (``split_all``); new PALM and bounds (eq. ``pls``, ``erro1``)."""
    from . import bounds as bounds_mod
    from . import model as model_mod
    from . import spec as spec_mod

    table = best.table or []
    worst = max((r[2] for r in table if r[1] is not None), default=0.0)
    tol = 0.05 * max(abs(worst), 1e-9)
    binding = [r for r in table if r[1] is not None and r[2] >= worst - tol]
    if len(binding) > max(1, len(table) // 3):
        # phase 1 equalises many blocks: among them, split where the error bound is largest
        size = {r[1]: _error_size(bounds, r[1], best.eps) for r in binding}
        top = max(size.values())
        binding = [r for r in binding if size[r[1]] >= 0.5 * top]
    if split_all:
        binding = [("theorem2.slab", i, 0.0) for i in range(len(bounds.palm.slabs))]
    bps, ops = _refined_partition(bounds.palm, [(r[0], r[1], 0.0) for r in binding])
    progress.log(f"refine: {len(bounds.palm.slabs)} -> {len(ops)} slabs (split "
                 f"{sorted({r[1] for r in binding})}, where Theorem 2 binds)")
    new_spec = spec_mod.with_partition(bounds.palm.spec, bps, ops)
    # the unchanged slabs' sups come from bounds' per-slab cache (keyed by content); the
    # workers are those the first call ran with
    return bounds_mod.compute_bounds(model_mod.build_palm(new_spec), mode=bounds.mode,
                                     progress=progress,
                                     workers=getattr(bounds, "workers", None))


def _error_size(bounds: Bounds, j: int, eps) -> float:
    """eps_f,j r_max + eps_g,j: the largest error bound on slab j (r_max over the box)."""
    palm = bounds.palm
    rmax = float(np.linalg.norm(np.maximum(-np.asarray(palm.lower, float),
                                           np.asarray(palm.upper, float))))
    a, b = eps[j] if eps is not None else (0.0, 0.0)
    return a * rmax + b


def _dominant(bounds: Bounds, j: int | None, eps) -> str:
    """Which error term dominates on slab j: "eps_f ||xbar||" or "eps_g"."""
    palm = bounds.palm
    if j is None or eps is None:
        return "unknown"
    s = palm.slabs[j]
    if s.contains_origin:
        return "eps_f0 ||xbar|| (origin slab)"
    lower = np.asarray(palm.lower, float)
    upper = np.asarray(palm.upper, float)
    rmax = float(np.linalg.norm(np.maximum(-lower, upper)))
    a, b = eps[j]
    return "eps_f ||xbar||" if a * rmax >= b else "eps_g"


def _off_theta(palm) -> list[str]:
    """Variables f depends on nonlinearly that the partition direction theta does not see:
    refining the slabs cannot shrink the error they cause."""
    names = list(palm.spec.variables)
    syms = list(palm.spec.symbols)
    free = set()
    for v in palm.jacobian:
        free |= getattr(v, "free_symbols", set())
    theta = np.asarray(palm.theta, float)
    return [names[k] for k, sym in enumerate(syms) if sym in free and theta[k] == 0]


def _infeasible(bounds: Bounds, o: _Opts, best: _Best, rows: list[Attempt],
                solver: _Solver, limit: int) -> InfeasibleError:
    """The search's verdict: what was measured, and the next steps ranked by it."""
    palm = bounds.palm
    L = len(palm.slabs)
    table = best.table or [("theorem2.slab", None, float("inf"))]
    attempts = [r.line() for r in rows]
    if best.lemma1_failed:
        return InfeasibleError(
            f"Lemma 1 (eq. lemmaf) has no certified solution on {L} slabs for any of "
            f"{len(_lemma1_options(o))} variants", table=table,
            hint="The PALM has no common quadratic Lyapunov function with these slabs and "
                 "offsets. Consider: a smaller region; checking that every slab's (A_i, B_i) "
                 "is stabilisable; fixed `offsets`", attempts=attempts,
            attempt_rows=rows)
    best = _closest(bounds, best, solver)
    k = best.k
    table = best.table or table
    worst = max((r for r in table if r[1] is not None), key=lambda r: r[2], default=None)
    j = worst[1] if worst else None
    dom = _dominant(bounds, j, best.eps)
    off = _off_theta(palm)
    tips: list[tuple[float, str]] = []
    if bounds.mode == _opt.EXPLICIT:   # more slabs cannot shrink eps the spec fixes
        tips.append((1.0, f"Consider smaller explicit eps: Theorem 2 tolerates {100 * k:.3g}% "
                          "of them"))
    elif k >= 0.3:
        tips.append((k, f"more slabs where Theorem 2 binds (slab {j}): "
                        f"`--refine {limit + 2}`; it is within a factor {1 / max(k, 1e-9):.2g} "
                        "of its eps"))
    if off:
        tips.append((0.9 if k < 0.3 else 0.2,
                     f"a smaller region along {', '.join(off)}: f is nonlinear in "
                     f"{'it' if len(off) == 1 else 'them'} but theta does not split "
                     f"{'it' if len(off) == 1 else 'them'}, so more slabs cannot shrink that "
                     f"error; or a theta that includes {'it' if len(off) == 1 else 'them'}"))
    tips.append((0.5 if k < 0.3 else 0.1, "a smaller region (the eps shrink with the box)"))
    if o.form == _opt.PAPER_FORM and "young_weight" in o.given:
        tips.append((0.6, f"unset design.young_weight (fixed at {_young(o):g}): the search "
                          "then scans the weight of Theorem 2's cross-term bounds"))
    if o.form == _opt.PAPER_FORM and "sliding_form" not in o.given:
        tips.append((0.01, "design.sliding_form = 'exact' (extension: S_x = 0, no switching "
                           "action -- a robust PWA dynamic feedback, not ISMPC)"))
    tips.sort(key=lambda t: -t[0])
    weight = "" if best.o is None else f", Young weight mu = {_young(best.o):g}"
    msg = (f"Theorem 2 (eq. lmi2, form {o.form}) has no certified solution on {L} slabs "
           f"after {len(rows)} attempts: no certified ISMPC. The closest miss tolerates "
           f"{100 * k:.3g}% of its eps ({bounds.mode}; largest eigenvalue {best.max_eig:.3g}, "
           f"Lemma 1: {_l1_label(best.o)}{weight})")
    hint = (f"Binding: slab {j}, where {dom} dominates the error bound. Next steps, most "
            "promising first: " + "; ".join(f"({n + 1}) {t}" for n, (_, t) in enumerate(tips)))
    return InfeasibleError(msg, table=table, hint=hint, attempts=attempts, eps_margin=k,
                           attempt_rows=rows)



def synthesize(bounds: Bounds, *, progress: Progress = SILENT,
               refine: int | None = None) -> Synthesis:
    """Run Algorithm 2 on a PALM with its bounds; raise InfeasibleError with a per-LMI table.

    Parameters
    ----------
    bounds : the bounds stage's record (its ``palm.spec.design`` holds the options).
    progress : progress reporter.
    refine : maximum number of refinements (Algorithm 2, step 4); defaults to
        ``design.refine_limit``. Each refinement splits the failing slabs and recomputes the
        PALM (eq. ``pls``) and the bounds (eq. ``erro1``).

    Returns
    -------
    Synthesis
        Gains, offsets, surface, switching terms and the re-checked certificates (physical
        coordinates), with ``sdp_count`` and one line per attempt.

    Raises
    ------
    InfeasibleError
        With ``table`` = [(label, slab, max_eig), ...] (phase-1 eigenvalues: positive = the
        LMI that fails) and ``attempts``.
    """
    t0 = time.perf_counter()
    o = _options(bounds.palm.spec.design)
    limit = int(getattr(bounds.palm.spec.design, "refine_limit", 0) if refine is None
                else refine)
    solver = _Solver()
    if o.search:
        syn = _search(bounds, o, solver, progress, limit, t0)
        return replace(syn, sdp_count=solver.count,
                       solver="+".join(sorted(solver.used)) or "CLARABEL",
                       seconds=round(time.perf_counter() - t0, 3))
    log: list[str] = []
    current = bounds
    for attempt in range(limit + 1):
        try:
            syn = _coupled(current, o, solver, progress, log)
        except InfeasibleError as exc:
            if attempt == limit:
                raise InfeasibleError(exc.message, table=exc.table, hint=exc.hint,
                                      attempts=log) from None
            from . import bounds as bounds_mod
            from . import model as model_mod
            from . import spec as spec_mod

            bps, ops = _refined_partition(current.palm, exc.table)
            progress.log(f"refine: {len(current.palm.slabs)} -> {len(ops)} slabs")
            new_spec = spec_mod.with_partition(current.palm.spec, bps, ops)
            palm = model_mod.build_palm(new_spec)
            current = bounds_mod.compute_bounds(palm, mode=current.mode, progress=progress)
            if o.offsets is not None:
                o = _options(new_spec.design)
            continue
        solver_name = "+".join(sorted(solver.used)) or "CLARABEL"
        return Synthesis(**{**syn.__dict__, "sdp_count": solver.count, "solver": solver_name,
                            "attempts": tuple(log),
                            "seconds": round(time.perf_counter() - t0, 3)})
    raise AssertionError("unreachable")  # pragma: no cover
