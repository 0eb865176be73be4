"""The continuous closed loop (eqs. ``nonl`` + ``cont`` + ``resurf``) over ``z = [x; u; I]`` and
its events (the faces of X x U, the tolerance levels, the slab boundaries), integrated by
``solve_ivp`` piece by piece between region switches."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.integrate import solve_ivp

from .. import reference
from ..design import Design
from .plant import Plant
from .trace import _box_bound, _finish, _Trace

#: The non-terminal level events of the continuous mode: ``||s||`` and ``||x||`` crossing
#: their tolerances, up (+1) and down (-1) separately.
_LEVELS = (("s", +1), ("s", -1), ("x", +1), ("x", -1))


@dataclass(frozen=True, eq=False)
class _Loop:
    """The continuous closed loop over ``z = [x; u; I]`` (plant, law and integral surface)."""

    c: reference.Constants
    plant: Plant
    xb0: np.ndarray          # [x0; u0]
    n: int
    m: int
    N: int

    def surface(self, z):
        """``s = S (xbar - xbar0) - I`` (eq. ``resurf``)."""
        return self.c.S @ (z[:self.N] - self.xb0) - z[self.N:]

    def rhs(self, t, z, slab):
        """``zdot`` on ``slab``: plant, input law (eq. ``cont``), integral term."""
        N = self.N
        xb = z[:N]
        s = self.c.S @ (xb - self.xb0) - z[N:]
        return np.concatenate([self.plant.f(xb), reference.udot(self.c, slab, xb, s),
                               reference.surface_rate(self.c, slab, xb)])

    def jac(self, t, z, slab):
        """Jacobian of :meth:`rhs`: the plant's exactly, the law's by forward differences."""
        n, m, N = self.n, self.m, self.N
        S, c, xb0 = self.c.S, self.c, self.xb0
        xb = z[:N]
        J = np.zeros((N + m, N + m))
        J[:n, :N] = self.plant.jacobian(xb)
        s = S @ (xb - xb0) - z[N:]
        base = reference.udot(c, slab, xb, s)
        for k in range(N + m):
            h = 1e-7 * max(1.0, abs(z[k]))
            zp = z.copy()
            zp[k] += h
            sp_ = S @ (zp[:N] - xb0) - zp[N:]
            J[n:N, k] = (reference.udot(c, slab, zp[:N], sp_) - base) / h
        J[N:, :N] = c.M[slab]
        return J


@dataclass(frozen=True, eq=False)
class _Piece:
    """The loop restricted to one slab, in the ``f(t, z)`` form ``solve_ivp`` calls."""

    loop: _Loop
    slab: int

    def rhs(self, t, z):
        return self.loop.rhs(t, z, self.slab)

    def jac(self, t, z):
        return self.loop.jac(t, z, self.slab)


def _face_event(design: Design, k: int, upper: bool):
    """Terminal event: ``xbar_k`` reaches its upper (or lower) face of X x U from inside."""
    if upper:
        def ev(t, z):
            return design.upper[k] - z[k]
    else:
        def ev(t, z):
            return z[k] - design.lower[k]
    ev.terminal = True
    ev.direction = -1
    return ev


def _face_events(design: Design) -> tuple[list, list[str]]:
    """Every face of X x U as a terminal event, and the faces' names (``"x1 upper"``)."""
    names = design.states + design.inputs
    N = design.N
    faces = [_face_event(design, k, up) for k in range(N) for up in (False, True)]
    face_names = [f"{names[k]} {'upper' if up else 'lower'}" for k in range(N)
                  for up in (False, True)]
    return faces, face_names


def _level_event(loop: _Loop, tol: dict, kind: str, direction: int):
    """Non-terminal event: ``||s||`` (kind ``"s"``) crossing its tolerance, or (``"x"``) the
    largest ``|x_k| / tol_k`` crossing 1 (every state against its own tolerance)."""
    if kind == "s":
        def ev(t, z):
            return float(np.linalg.norm(loop.surface(z))) - tol["s"]
    else:
        n, scale = loop.n, np.asarray(tol["x_abs"], float)

        def ev(t, z):
            return float(np.max(np.abs(z[:n]) / scale)) - 1.0
    ev.terminal = False
    ev.direction = direction
    return ev


def _boundary_events(c, slab: int, came_from: tuple[int, int] | None, N: int
                     ) -> tuple[list, list[tuple[int, int]]]:
    """Terminal events at the slab's breakpoints, and per event ``(boundary, next slab)``.

    Just after crossing a boundary the event on it is offset by a tiny hysteresis, so the
    integrator does not stop at once on the boundary it started from.
    """
    theta, bps, L = c.theta, c.breakpoints, c.slab_count
    hyst = 1e-10 * (1.0 + abs(bps).max())
    evs, bnd_idx = [], []
    if slab > 0:
        b = float(bps[slab])
        off = hyst if came_from == (slab, +1) else 0.0

        def lo_ev(t, z, b=b, off=off):
            return float(theta @ z[:N]) - b + off
        lo_ev.terminal = True
        lo_ev.direction = -1
        evs.append(lo_ev)
        bnd_idx.append((slab, slab - 1))
    if slab < L - 1:
        b = float(bps[slab + 1])
        off = hyst if came_from == (slab + 1, -1) else 0.0

        def hi_ev(t, z, b=b, off=off):
            return float(theta @ z[:N]) - b - off
        hi_ev.terminal = True
        hi_ev.direction = +1
        evs.append(hi_ev)
        bnd_idx.append((slab + 1, slab + 1))
    return evs, bnd_idx


def _cell_boundary_events(c, cell: int, came_from, N: int):
    """:func:`_boundary_events` for a partition into cells: the cell's two faces along theta
    and along each added direction (its coordinate), each with the cell across it. A
    boundary is ``(direction, breakpoint index)``, direction -1 for theta."""
    dirs = [(-1, np.asarray(c.breakpoints, float))] + [(int(j), np.asarray(b, float))
                                                        for j, b in c.directions]
    counts = [len(b) - 1 for _, b in dirs]
    idx, rest = [], cell
    for M in reversed(counts):
        rest, r = divmod(rest, M)
        idx.append(r)
    idx.reverse()
    hyst = 1e-10 * (1.0 + max(float(abs(b).max()) for _, b in dirs))
    evs, bnd_idx = [], []

    def index_with(d: int, r: int) -> int:
        k = 0
        for q, M in enumerate(counts):
            k = k * M + (r if q == d else idx[q])
        return k

    theta = np.asarray(c.theta, float)
    for d, (j, b) in enumerate(dirs):
        r = idx[d]

        def coord(z, j=j):
            return float(theta @ z[:N]) if j < 0 else float(z[j])
        if r > 0:
            off = hyst if came_from == ((d, r), +1) else 0.0

            def lo_ev(t, z, bv=float(b[r]), off=off, coord=coord):
                return coord(z) - bv + off
            lo_ev.terminal = True
            lo_ev.direction = -1
            evs.append(lo_ev)
            bnd_idx.append(((d, r), index_with(d, r - 1)))
        if r < counts[d] - 1:
            off = hyst if came_from == ((d, r + 1), -1) else 0.0

            def hi_ev(t, z, bv=float(b[r + 1]), off=off, coord=coord):
                return coord(z) - bv - off
            hi_ev.terminal = True
            hi_ev.direction = +1
            evs.append(hi_ev)
            bnd_idx.append(((d, r + 1), index_with(d, r + 1)))
    return evs, bnd_idx


def _record_piece(trace: _Trace, sol, te: np.ndarray, n_faces: int, slab: int) -> None:
    """Record one integrated piece: the solver's points, the requested extra times ``te``
    inside it, and the tolerance crossings (the level events after the ``n_faces`` faces)."""
    t_stop = float(sol.t[-1])
    pts_t = list(sol.t[1:])
    pts_z = [sol.y[:, k] for k in range(1, sol.y.shape[1])]
    te = te[te < t_stop]
    if te.size:
        pts_t += list(te)
        pts_z += [sol.sol(tk) for tk in te]
    for q, (kind, d) in enumerate(_LEVELS):
        store = trace.s_cross if kind == "s" else trace.x_cross
        for tk, zk in zip(sol.t_events[n_faces + q], sol.y_events[n_faces + q]):
            store.append((float(tk), d))
            pts_t.append(float(tk))
            pts_z.append(zk)
    order = np.argsort(pts_t, kind="stable")
    for k in order:
        trace.t.append(float(pts_t[k]))
        trace.z.append(np.asarray(pts_z[k], float))
        trace.region.append(slab)


def _terminal_hit(evs: list, sol) -> int | None:
    """Index of the terminal event that stopped the piece (None if none fired)."""
    for k, ev in enumerate(evs):
        if ev.terminal and len(sol.t_events[k]):
            return k
    return None


def _continuous(design, c, plant, x0, u0, t_end, tol, method, t_eval, max_switches):
    m, N = design.m, design.N
    xb0 = np.concatenate([x0, u0])
    loop = _Loop(c=c, plant=plant, xb0=xb0, n=design.n, m=m, N=N)
    bps = c.breakpoints
    half = (design.upper - design.lower) / 2.0
    iscale = np.abs(c.S) @ half
    atol_vec = tol["atol"] * np.concatenate([half, np.maximum(iscale, 1e-300)])
    trace = _Trace()
    extra_t = np.unique(np.clip(np.asarray(t_eval if t_eval is not None else [], float),
                                0.0, t_end))
    bound = _box_bound(design, xb0)
    i = reference.locate(c, xb0)[0]
    z0 = np.concatenate([xb0, np.zeros(m)])
    trace.t.append(0.0)
    trace.z.append(z0.copy())
    trace.region.append(i)
    if bound is not None:
        return _finish(design, "continuous", trace, {"time": 0.0, "bound": bound}, x0, u0,
                       t_end, None, tol, "left_region", f"the start is outside X x U ({bound})",
                       ())
    # Event functions over z = [x; u; I]. Box faces first (terminal), then the tolerance
    # levels, then the slab's boundaries.
    faces, face_names = _face_events(design)
    level_evs = [_level_event(loop, tol, k, d) for k, d in _LEVELS]
    t0 = 0.0
    status, message, left = "completed", "", None
    nfev = njev = steps = pieces = 0
    came_from: tuple[int, int] | None = None     # (boundary index, side) just crossed
    while True:
        pieces += 1
        slab = i
        bnd_evs, bnd_idx = (_cell_boundary_events if c.directions else _boundary_events)(
            c, slab, came_from, N)
        evs = list(faces) + level_evs + bnd_evs
        piece = _Piece(loop, slab)
        te = extra_t[(extra_t > t0) & (extra_t < t_end)]
        sol = solve_ivp(piece.rhs, (t0, t_end), z0, method=method, rtol=tol["rtol"],
                        atol=atol_vec, events=evs,
                        jac=piece.jac if method != "LSODA" else None, dense_output=True)
        nfev += sol.nfev
        njev += sol.njev
        steps += len(sol.t) - 1
        t_stop = float(sol.t[-1])
        _record_piece(trace, sol, te, len(faces), slab)
        if sol.status == -1:
            status, message = "failed", f"integrator failed at t={t_stop:.6g}: {sol.message}"
            break
        if sol.status == 0:
            break
        hit = _terminal_hit(evs, sol)
        if hit is None:                      # pragma: no cover - solve_ivp guarantees one
            break
        z0 = sol.y_events[hit][-1].copy()
        t0 = float(sol.t_events[hit][-1])
        if hit < len(faces):
            left = {"time": t0, "bound": face_names[hit]}
            status = "left_region"
            message = f"left X x U at t={t0:.6g} s ({face_names[hit]})"
            break
        # Region switch.
        bnd, new = bnd_idx[hit - len(faces) - len(_LEVELS)]
        if c.directions:        # a cell: the side along the boundary's own direction
            came_from = (bnd, +1 if bnd_evs[hit - len(faces) - len(_LEVELS)].direction > 0
                         else -1)
        else:
            came_from = (bnd, +1 if new > slab else -1)
        trace.switches.append({"time": t0, "from": int(slab), "to": int(new)})
        i = new
        if len(trace.switches) >= max_switches:
            status = "failed"
            where = f"breakpoint {bps[bnd]:.6g}" if not c.directions else (
                f"breakpoint {bps[bnd[1]]:.6g} of theta" if bnd[0] == 0 else
                f"breakpoint {float(c.directions[bnd[0] - 1][1][bnd[1]]):.6g} of "
                f"{(design.states + design.inputs)[c.directions[bnd[0] - 1][0]]}")
            message = (f"{max_switches} region switches by t={t0:.6g} s: the trajectory chatters "
                       f"across {where}. Consider a larger delta")
            break
        if t0 >= t_end:
            break
    stats = {"nfev": int(nfev), "njev": int(njev), "steps": int(steps), "pieces": pieces}
    return _finish(design, "continuous", trace, left, x0, u0, t_end, None, tol, status, message,
                   (), stats=stats, surface=loop.surface)
