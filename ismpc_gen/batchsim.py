"""Many continuous-mode runs at once: :func:`ismpc_gen.simulate.simulate`'s loop over a batch.

The Monte Carlo's integrator. The closed loop is the one :mod:`ismpc_gen.simulate` integrates
(plant eq. ``nonl``, law eq. ``cont`` with the smoothed sign, integral surface eq. ``resurf``,
``z = [x; u; I]``), written over arrays of starts: the plant is lambdified once for NumPy and
every stage of the integrator evaluates it, the law and the surface rate for all the batch's
starts in a few array operations, instead of one Python call chain per start and stage.

The integrator is Dormand-Prince 5(4) (SciPy's ``RK45`` tableau, its 4th-order dense output
and its step-size rule), with **a step size per start**: each start is accepted, rejected and
advanced on its own error norm, so a start's trajectory does not depend on the other starts in
its batch (nor on the batch's size or order), only on the start. The events are those of the
per-start integration, located the same way (a sign change of the event function between the
ends of an accepted step, then a root of it on the dense output, here by bisection to 2^-32 of
the step): leaving X x U through a face (terminal, the run stops there), a slab boundary
(terminal, the piece ends and the next slab's law takes over, with the same hysteresis on the
boundary just crossed), ``||s||`` and every ``|x_k| / tol_k`` crossing their tolerances (the
sliding and convergence times). A start whose batch integration takes more than ``max_steps``
steps (an explicit method on a very stiff loop) is returned as ``"limit"``; the Monte Carlo
integrates such a start again with the per-start stiff solver.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from scipy.integrate import RK45

from . import reference
from .design import Design

#: Bisection steps of an event's root on the dense output (2^-32 of the step).
ROOT_STEPS = 32
#: Steps after which a start is handed back (outcome ``"limit"``).
MAX_STEPS = 200_000
_A, _B, _C, _E, _P = RK45.A, RK45.B, RK45.C, RK45.E, RK45.P
_STAGES = RK45.n_stages
#: SciPy's step-size rule for RK45 (``scipy.integrate._ivp.rk``).
_SAFETY, _MIN_FACTOR, _MAX_FACTOR = 0.9, 0.2, 10.0
_EXPONENT = -1.0 / (RK45.error_estimator_order + 1)


@dataclass(frozen=True)
class BatchRow:
    """The outcome of one start: what :class:`ismpc_gen.montecarlo.MonteCarloResult` keeps.

    ``outcome`` is ``"converged"``, ``"stayed"``, ``"left"``, ``"failed"`` or ``"limit"``
    (integrate it per start); times are NaN where not applicable.
    """

    outcome: str
    left_time: float
    left_bound: str
    converged_time: float
    sliding_time: float
    message: str
    steps: int


class VectorLoop:
    """The continuous closed loop of :class:`ismpc_gen.simulate.continuous._Loop`, over rows of
    starts.

    Parameters
    ----------
    design : Design
    plant : ismpc_gen.simulate.Plant
        Its :meth:`~ismpc_gen.simulate.Plant.f_rows` evaluates the plant on many points.
    tol : dict
        The tolerances of :func:`ismpc_gen.simulate.horizon_and_tolerances`.
    """

    def __init__(self, design: Design, plant, tol: dict):
        c = reference.constants(design, step=False)     # the continuous law, not the step
        self.c, self.plant, self.tol = c, plant, tol
        self.n, self.m, self.N = design.n, design.m, design.N
        self.names = list(design.states) + list(design.inputs)
        self.lower, self.upper = np.asarray(design.lower, float), np.asarray(design.upper, float)
        self.x_scale = np.asarray(tol["x_abs"], float)
        bps = np.asarray(c.breakpoints, float)
        L = c.slab_count
        # the partition's directions: theta (coordinate -1), then a cell's added ones
        self.dirs = [(-1, bps)] + [(int(j), np.asarray(b, float)) for j, b in c.directions]
        counts = [len(b) - 1 for _, b in self.dirs]
        #: per direction, the cell index step of one interval along it (row-major)
        self.stride = [int(np.prod(counts[d + 1:])) for d in range(len(counts))]
        # per slab (cell) and direction: the lower boundary (none for the first interval)
        # and the upper one (none for the last)
        self.b_lo = np.empty((L, len(self.dirs)))
        self.b_hi = np.empty((L, len(self.dirs)))
        for i in range(L):
            for d, (_, b) in enumerate(self.dirs):
                r = (i // self.stride[d]) % counts[d]
                self.b_lo[i, d] = -np.inf if r == 0 else b[r]
                self.b_hi[i, d] = np.inf if r == counts[d] - 1 else b[r + 1]
        self.hyst = 1e-10 * (1.0 + max(float(abs(b).max()) for _, b in self.dirs))
        half = (self.upper - self.lower) / 2.0
        iscale = np.abs(c.S) @ half
        self.atol = tol["atol"] * np.concatenate([half, np.maximum(iscale, 1e-300)])
        N = self.N
        self.KM = np.concatenate([c.K, c.M], axis=1)          # (L, 2m, N)
        self.DC = np.concatenate([c.D, c.c], axis=1)          # (L, 2m)
        self.gain0 = c.gamma + np.asarray(c.alpha, float)
        # event columns: faces (k lower, k upper), the four levels, then per direction the
        # slab's (cell's) lower and upper boundary along it
        D = len(self.dirs)
        self.directions = np.array([-1] * (2 * N) + [+1, -1, +1, -1] + [-1, +1] * D)
        self.terminal = np.array([True] * (2 * N) + [False] * 4 + [True, True] * D)
        self.face_names = [f"{self.names[k]} {side}" for k in range(N)
                           for side in ("lower", "upper")]

    def surface(self, z: np.ndarray, xb0: np.ndarray) -> np.ndarray:
        """``s = S (xbar - xbar0) - I`` per row, shape (b, m)."""
        N = self.N
        return _rowdot(self.c.S, z[:, :N] - xb0) - z[:, N:]

    def rhs(self, z: np.ndarray, slab: np.ndarray, xb0: np.ndarray) -> np.ndarray:
        """``zdot`` per row on its slab: plant, input law (eq. ``cont``), integral term."""
        n, N, m = self.n, self.N, self.m
        xb = z[:, :N]
        s = self.surface(z, xb0)
        # [K_i xb + D_i; M_i xb + c_i] in one product over the rows' slabs
        lin = _rowdot(self.KM[slab], xb) + self.DC[slab]
        gain = ((self.gain0[slab] + self.c.upsilon_coeff[slab] * np.sqrt((xb * xb).sum(1)))
                / (np.sqrt((s * s).sum(1)) + self.c.delta))
        out = np.empty_like(z)
        self.plant.f_rows(xb, out=out)
        out[:, n:N] = lin[:, :m] - gain[:, None] * _rowdot(self.c.Su_inv, s)
        out[:, N:] = lin[:, m:]
        return out

    def events(self, z: np.ndarray, slab: np.ndarray, xb0: np.ndarray,
               offs: np.ndarray) -> np.ndarray:
        """Every event function per row, shape (b, 2N + 4 + 2D) for D directions (theta and a
        cell's added ones), columns as :attr:`directions`.

        ``offs`` (b, 2D): the hysteresis on the slab's lower and upper boundary per direction.
        """
        N, N2 = self.N, 2 * self.N
        xb = z[:, :N]
        out = np.empty((len(z), N2 + 4 + 2 * len(self.dirs)))
        out[:, 0:N2:2] = xb - self.lower
        out[:, 1:N2:2] = self.upper - xb
        s = self.surface(z, xb0)
        out[:, N2] = np.sqrt((s * s).sum(1)) - self.tol["s"]
        out[:, N2 + 2] = (np.abs(z[:, :self.n]) / self.x_scale).max(1) - 1.0
        out[:, N2 + 1], out[:, N2 + 3] = out[:, N2], out[:, N2 + 2]
        sigma = (self.c.theta * xb).sum(1)
        for d, (j, _) in enumerate(self.dirs):
            v = sigma if j < 0 else xb[:, j]
            out[:, N2 + 4 + 2 * d] = v - self.b_lo[slab, d] + offs[:, 2 * d]
            out[:, N2 + 5 + 2 * d] = v - self.b_hi[slab, d] - offs[:, 2 * d + 1]
        return out


def _rowdot(A: np.ndarray, x: np.ndarray) -> np.ndarray:
    """``A @ x[b]`` (or ``A[b] @ x[b]`` for a stack ``A``) per row, each summed in the same
    order whatever the batch (no BLAS, whose kernels may differ with the batch's shape)."""
    return (A * x[:, None, :]).sum(2)


@dataclass
class _State:
    """The batch's per-start arrays (internal)."""

    z: np.ndarray
    f: np.ndarray
    g: np.ndarray
    t: np.ndarray
    h: np.ndarray
    slab: np.ndarray
    offs: np.ndarray
    xb0: np.ndarray
    steps: np.ndarray
    switches: np.ndarray
    active: np.ndarray
    status: list
    left: list
    message: list
    s_cross: list
    x_cross: list
    s_high: np.ndarray
    x_high: np.ndarray
    below0: np.ndarray


def run_batch(design: Design, plant, starts: np.ndarray, t_end: float, tol: dict, *,
              max_switches: int = 10000, max_steps: int = MAX_STEPS) -> list[BatchRow]:
    """Integrate the closed loop from every row of ``starts`` (``[x0; u0]``, deviations).

    Parameters
    ----------
    design : Design
    plant : ismpc_gen.simulate.Plant
    starts : numpy.ndarray, shape (K, N)
    t_end : float
    tol : dict
        As :func:`ismpc_gen.simulate.horizon_and_tolerances` returns (``s``, ``x_abs``,
        ``rtol``, ``atol``).
    max_switches, max_steps : int
        A start with more region switches fails (as in :func:`ismpc_gen.simulate.simulate`);
        one with more steps is returned as ``"limit"``.

    Returns
    -------
    list of BatchRow
        One per start, in start order.
    """
    loop = VectorLoop(design, plant, tol)
    st = _initial_state(loop, np.atleast_2d(np.asarray(starts, float)), t_end)
    with np.errstate(all="ignore"):
        while st.active.any():
            _iterate(loop, st, float(t_end), max_switches, max_steps)
    return [_row(loop, st, k, float(t_end)) for k in range(len(st.t))]


def _initial_state(loop: VectorLoop, starts: np.ndarray, t_end: float) -> _State:
    K, N, m = len(starts), loop.N, loop.m
    z = np.concatenate([starts, np.zeros((K, m))], axis=1)
    slab = np.array([reference.locate(loop.c, xb)[0] for xb in starts], int)
    offs = np.zeros((K, 2 * len(loop.dirs)))
    with np.errstate(all="ignore"):
        f = loop.rhs(z, slab, starts)
        g = loop.events(z, slab, starts, offs)
    st = _State(z=z, f=f, g=g, t=np.zeros(K), h=np.zeros(K), slab=slab, offs=offs,
                xb0=starts.copy(), steps=np.zeros(K, int), switches=np.zeros(K, int),
                active=np.ones(K, bool), status=["completed"] * K, left=[None] * K,
                message=[""] * K, s_cross=[[] for _ in range(K)],
                x_cross=[[] for _ in range(K)], s_high=np.full(K, -np.inf),
                x_high=np.full(K, -np.inf),
                below0=np.column_stack([g[:, 2 * N] < 0, g[:, 2 * N + 2] < 0]))
    for k in range(K):
        bad = np.flatnonzero((starts[k] < loop.lower) | (starts[k] > loop.upper))
        if bad.size:
            j = int(bad[0])
            bound = f"{loop.names[j]} {'lower' if starts[k, j] < loop.lower[j] else 'upper'}"
            st.active[k] = False
            st.status[k], st.left[k] = "left_region", (0.0, bound)
            st.message[k] = f"the start is outside X x U ({bound})"
    _track_high(loop, st, np.arange(K))
    with np.errstate(all="ignore"):
        st.h[:] = _initial_step(loop, st, t_end)
    return st


def _initial_step(loop: VectorLoop, st: _State, t_end: float) -> np.ndarray:
    """SciPy's ``select_initial_step`` per row (Hairer, Norsett & Wanner, II.4)."""
    rtol = loop.tol["rtol"]
    scale = loop.atol + np.abs(st.z) * rtol
    d0 = _rms(st.z / scale)
    d1 = _rms(st.f / scale)
    h0 = np.where((d0 < 1e-5) | (d1 < 1e-5), 1e-6, 0.01 * d0 / np.where(d1 > 0, d1, 1.0))
    h0 = np.minimum(h0, t_end)
    f1 = loop.rhs(st.z + h0[:, None] * st.f, st.slab, st.xb0)
    d2 = _rms((f1 - st.f) / scale) / h0
    big = np.maximum(d1, d2)
    h1 = np.where(big <= 1e-15, np.maximum(1e-6, h0 * 1e-3), (0.01 / big) ** (-_EXPONENT))
    h = np.minimum(np.minimum(100 * h0, h1), t_end)
    return np.where(np.isfinite(h) & (h > 0), h, 1e-6)


def _rms(a: np.ndarray) -> np.ndarray:
    return np.sqrt(np.mean(a * a, axis=1))


def _track_high(loop: VectorLoop, st: _State, rows: np.ndarray) -> None:
    """The last recorded time at which ``||s||`` or an ``|x_k| / tol_k`` was above its
    tolerance (the guard of :func:`ismpc_gen.simulate.trace._finish` against a missed crossing)."""
    g = st.g[rows]
    N2 = 2 * loop.N
    sn, xm = g[:, N2] + loop.tol["s"], g[:, N2 + 2] + 1.0
    t = st.t[rows]
    st.s_high[rows] = np.where(sn > loop.tol["s"] * (1 + 1e-6), t, st.s_high[rows])
    st.x_high[rows] = np.where(xm > 1.0 + 1e-6, t, st.x_high[rows])


def _iterate(loop: VectorLoop, st: _State, t_end: float, max_switches: int,
             max_steps: int) -> None:
    """One Dormand-Prince step of every active start (each with its own step size)."""
    a = np.flatnonzero(st.active)
    z, t, slab, xb0 = st.z[a], st.t[a], st.slab[a], st.xb0[a]
    h = np.minimum(st.h[a], t_end - t)
    Ks = np.empty((_STAGES + 1,) + z.shape)
    Ks[0] = st.f[a]
    for s in range(1, _STAGES):
        dz = sum(_A[s, j] * Ks[j] for j in range(s))
        Ks[s] = loop.rhs(z + h[:, None] * dz, slab, xb0)
    z_new = z + h[:, None] * sum(_B[j] * Ks[j] for j in range(_STAGES))
    Ks[-1] = loop.rhs(z_new, slab, xb0)
    err = h[:, None] * sum(_E[j] * Ks[j] for j in range(_STAGES + 1))
    scale = loop.atol + np.maximum(np.abs(z), np.abs(z_new)) * loop.tol["rtol"]
    en = _rms(err / scale)
    ok = np.isfinite(en) & np.all(np.isfinite(z_new), axis=1) & (en < 1.0)
    factor = np.where(en == 0, _MAX_FACTOR, _SAFETY * en ** _EXPONENT)
    factor = np.where(ok, np.minimum(_MAX_FACTOR, factor),
                      np.where(np.isfinite(factor), np.clip(factor, _MIN_FACTOR, 1.0),
                               _MIN_FACTOR))
    tiny = ~ok & (h * factor < 10 * np.spacing(np.maximum(t, 1.0)))
    for k in a[tiny]:
        st.active[k] = False
        st.status[k] = "failed"
        st.message[k] = (f"integrator failed at t={st.t[k]:.6g}: the required step size is "
                         "less than spacing between numbers")
    st.h[a] = h * factor
    acc = np.flatnonzero(ok)
    if not acc.size:
        return
    rows = a[acc]
    g_new = loop.events(z_new[acc], slab[acc], xb0[acc], st.offs[rows])
    fired = _fired(st.g[rows], g_new, loop.directions)
    plain = ~fired.any(axis=1)
    done = h[acc] >= t_end - t[acc]
    _commit(st, rows[plain], z_new[acc][plain], Ks[-1][acc][plain], g_new[plain],
            np.where(done[plain], t_end, t[acc][plain] + h[acc][plain]))
    _track_high(loop, st, rows[plain])
    st.active[rows[plain & done]] = False
    if not plain.all():
        ev = np.flatnonzero(~plain)
        _handle_events(loop, st, rows[ev], z[acc][ev], z_new[acc][ev], Ks[:, acc][:, ev],
                       h[acc][ev], g_new[ev], fired[ev], done[ev], t_end, max_switches)
    over = rows[st.steps[rows] >= max_steps]
    for k in over:
        if st.active[k]:
            st.active[k] = False
            st.status[k] = "limit"
            st.message[k] = f"{max_steps} batch steps by t={st.t[k]:.6g}"


def _fired(g: np.ndarray, g_new: np.ndarray, directions: np.ndarray) -> np.ndarray:
    """Which event functions change sign in their direction over the step (SciPy's rule)."""
    up = (g <= 0) & (g_new >= 0)
    down = (g >= 0) & (g_new <= 0)
    return np.where(directions > 0, up, down)


def _commit(st: _State, rows, z, f, g, t) -> None:
    st.z[rows], st.f[rows], st.g[rows], st.t[rows] = z, f, g, t
    st.steps[rows] += 1


def _dense(z_old: np.ndarray, Q: np.ndarray, h: np.ndarray, theta: np.ndarray) -> np.ndarray:
    """The dense output at fractions ``theta`` of the steps (rows of ``z_old``, ``Q``)."""
    p = np.cumprod(np.repeat(theta[:, None], _P.shape[1], axis=1), axis=1)
    return z_old + h[:, None] * np.sum(Q * p[:, None, :], axis=2)


def _roots(loop: VectorLoop, st: _State, rows, z_old, Q, h, pairs) -> np.ndarray:
    """Per fired ``(row, event)`` pair, the fraction of its step where the event crosses."""
    r, e = pairs
    lo, hi = np.zeros(len(r)), np.ones(len(r))
    d = loop.directions[e]
    for _ in range(ROOT_STEPS):
        mid = 0.5 * (lo + hi)
        zm = _dense(z_old[r], Q[r], h[r], mid)
        gm = loop.events(zm, st.slab[rows[r]], st.xb0[rows[r]], st.offs[rows[r]])
        gm = gm[np.arange(len(r)), e]
        before = np.where(d > 0, gm < 0, gm > 0)
        lo, hi = np.where(before, mid, lo), np.where(before, hi, mid)
    return hi


def _handle_events(loop, st, rows, z_old, z_new, Ks, h, g_new, fired, done, t_end,
                   max_switches) -> None:
    """Starts whose accepted step has events: record the level crossings up to the first
    terminal event, then stop there (a face), switch slabs (a boundary), or commit the step."""
    Q = np.einsum("sbd,sk->bdk", Ks, _P)
    pairs = np.nonzero(fired)
    theta = _roots(loop, st, rows, z_old, Q, h, pairs)
    N2 = 2 * loop.N
    for q, k in enumerate(rows):
        mine = pairs[0] == q
        ev, th = pairs[1][mine], theta[mine]
        term = loop.terminal[ev]
        stop = float(th[term].min()) if term.any() else None
        t0 = st.t[k]
        for e, x in sorted(zip(ev, th), key=lambda p: p[1]):
            if loop.terminal[e] or (stop is not None and x > stop):
                continue
            store = st.s_cross[k] if e < N2 + 2 else st.x_cross[k]
            store.append((float(t0 + x * h[q]), int(loop.directions[e])))
        if stop is None:
            _commit(st, [k], z_new[q], Ks[-1, q], g_new[q], t_end if done[q] else t0 + h[q])
            _track_high(loop, st, np.array([k]))
            st.active[k] = not done[q]
            continue
        e = int(ev[term][np.argmin(th[term])])
        zr = _dense(z_old[q:q + 1], Q[q:q + 1], h[q:q + 1], np.array([stop]))
        tr = float(t0 + stop * h[q])
        st.z[k], st.t[k] = zr[0], tr
        st.steps[k] += 1
        if e < N2:
            st.active[k] = False
            st.status[k], st.left[k] = "left_region", (tr, loop.face_names[e])
            st.message[k] = f"left X x U at t={tr:.6g} s ({loop.face_names[e]})"
            continue
        _switch(loop, st, k, (e - N2 - 4) // 2, (e - N2 - 4) % 2 == 1, tr, t_end,
                max_switches)


def _switch(loop: VectorLoop, st: _State, k: int, d: int, upward: bool, tr: float,
            t_end: float, max_switches: int) -> None:
    """Start ``k`` crossed its slab's (cell's) upper (``upward``) or lower boundary along
    direction ``d`` (0: theta) at ``tr``."""
    old = int(st.slab[k])
    step = loop.stride[d]
    new = old + step if upward else old - step
    st.slab[k] = new
    st.offs[k] = 0.0
    st.offs[k, 2 * d:2 * d + 2] = (loop.hyst, 0.0) if upward else (0.0, loop.hyst)
    st.switches[k] += 1
    rows = np.array([k])
    st.f[k] = loop.rhs(st.z[rows], st.slab[rows], st.xb0[rows])[0]
    st.g[k] = loop.events(st.z[rows], st.slab[rows], st.xb0[rows], st.offs[rows])[0]
    _track_high(loop, st, rows)
    if st.switches[k] >= max_switches:
        j, b = loop.dirs[d]
        r = (old // step) % (len(b) - 1)
        bnd = r + 1 if upward else r
        where = "" if j < 0 else f" of {loop.names[j]}"
        st.active[k] = False
        st.status[k] = "failed"
        st.message[k] = (f"{max_switches} region switches by t={tr:.6g} s: the trajectory "
                         f"chatters across breakpoint {b[bnd]:.6g}{where}. Consider "
                         "a larger delta")
    elif tr >= t_end:
        st.active[k] = False


def _row(loop: VectorLoop, st: _State, k: int, t_end: float) -> BatchRow:
    """Start ``k``'s outcome, its sliding and convergence times as
    :func:`ismpc_gen.simulate.trace._finish` derives them from the crossings."""
    from .simulate import _crossing_time

    status = st.status[k]
    left = st.left[k]
    steps = int(st.steps[k])
    if status in ("failed", "limit"):
        return BatchRow(status, math.nan, "", math.nan, math.nan, st.message[k], steps)
    N2 = 2 * loop.N
    g_end = st.g[k] if left is None else loop.events(
        st.z[k:k + 1], st.slab[k:k + 1], st.xb0[k:k + 1], st.offs[k:k + 1])[0]
    s_end, x_end = g_end[N2] < 0, g_end[N2 + 2] < 0
    sliding = _crossing_time(st.s_cross[k], bool(s_end), bool(st.below0[k, 0]))
    converged = _crossing_time(st.x_cross[k], bool(x_end), bool(st.below0[k, 1]))
    if sliding is not None and st.s_high[k] > sliding:
        sliding = None if not s_end else float(st.s_high[k])
    if converged is not None and st.x_high[k] > converged:
        converged = None if not x_end else float(st.x_high[k])
    st_time = math.nan if sliding is None else sliding
    if left is not None:
        return BatchRow("left", left[0], left[1], math.nan, st_time, st.message[k], steps)
    if converged is None:
        return BatchRow("stayed", math.nan, "", math.nan, st_time, st.message[k], steps)
    return BatchRow("converged", math.nan, "", converged, st_time, st.message[k], steps)
