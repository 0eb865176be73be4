"""Box scaling: the solver works in ``xbar = T z``, ``T = diag(h)`` with ``h`` the box
half-widths. :class:`Context` is a PALM in those coordinates; ``phys_*`` and :func:`surface`
map a scaled solution back to physical coordinates (:mod:`ismpc_gen.certify` documents the
exact congruences). Also the per-slab eps, the nominal loops' speed (:func:`euler_dt`) and
the per-LMI table of a diagnosis (:func:`check_table`)."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .. import certify
from .. import options as _opt
from ..bounds import Bounds
from ..cells import extra_rows
from ..errors import InputError
from .records import Options
from .sdp import sym


@dataclass(frozen=True, eq=False)
class Context:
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
    #: a cell's other directions (ismpc_gen.cells.extra_rows), scaled: Theorem 2's extra
    #: S-procedure rows, (p_i, N) and (p_i,); p_i = 0 for a slab
    xq: tuple[np.ndarray, ...] = ()
    xf: tuple[np.ndarray, ...] = ()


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


def context(palm, rows_mode: str) -> Context:
    lower = np.asarray(palm.lower, float)
    upper = np.asarray(palm.upper, float)
    h = np.maximum(-lower, upper)
    if not np.all(h > 0) or np.any(lower > 0) or np.any(upper < 0):
        raise InputError("the box X x U must contain the origin with nonzero width",
                         field="region")
    n, m, N = palm.n, palm.m, palm.N
    Ab, Cz, q, f, xq, xf = [], [], [], [], [], []
    for s in palm.slabs:
        a, c, Q = certify._scaled_slab(h, n, s.A, s.B, s.C, np.zeros(m), s.Q)
        Ab.append(a)
        Cz.append(c[:n])
        q.append(Q.reshape(-1))
        f.append(float(s.f))
        Qx, fx = extra_rows(s.theta, s.lower, s.upper, s.cuts)
        xq.append(Qx * h[None, :])
        xf.append(fx)
    mirror: list[int | None] = [None] * len(palm.slabs)
    L = len(palm.slabs)
    for s in palm.slabs:
        j = L - 1 - s.index
        o = palm.slabs[j]
        if (np.allclose(s.A, o.A, atol=1e-9) and np.allclose(s.B, o.B, atol=1e-9)
                and np.allclose(s.C, -o.C, atol=1e-9)
                and np.isclose(s.lower, -o.upper) and j != s.index
                and len(s.cuts) == len(o.cuts)          # a cell's mirror: every cut mirrored
                and all(a[0] == b[0] and np.isclose(a[1], -b[2]) and np.isclose(a[2], -b[1])
                        for a, b in zip(s.cuts, o.cuts))):
            mirror[s.index] = j
    rows = _uncertain_rows(palm, rows_mode)
    E = np.eye(n) if rows is None else np.eye(n)[:, list(rows)]
    reach = np.minimum(-lower, upper) / h
    return Context(h=h, n=n, m=m, N=N, R1=np.eye(N)[:, :n], R2=np.eye(N)[:, n:], Abar=tuple(Ab),
                   Cz=tuple(Cz), q=tuple(q), f=tuple(f), origin=palm.origin_slab,
                   mirror=tuple(mirror), reach=reach, E=E, rows=rows, xq=tuple(xq),
                   xf=tuple(xf))


def slab_dicts(palm, K, D):
    return [{"A": s.A, "B": s.B, "C": s.C, "D": D[s.index], "Q": s.Q, "f": s.f,
             "contains_origin": s.contains_origin, "K": K[s.index],
             **({"cuts": [{"index": j, "lower": a, "upper": b} for j, a, b in s.cuts],
                 "theta": s.theta, "lower": s.lower, "upper": s.upper} if s.cuts else {})}
            for s in palm.slabs]


def eps_per_slab(bounds: Bounds, o: Options) -> tuple[tuple[float, float], ...]:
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


def check_table(checks) -> list[tuple[str, int | None, float]]:
    return [(c.label, c.slab, c.max_eig) for c in checks]


def phys_K(ctx: Context, Kz):
    return [ctx.h[ctx.n:, None] * np.asarray(k) / ctx.h[None, :] for k in Kz]


def phys_D(ctx: Context, Dz):
    return [ctx.h[ctx.n:] * np.asarray(d, float) for d in Dz]


def phys_P(ctx: Context, Pz):
    return sym(Pz / np.outer(ctx.h, ctx.h))


def surface(ctx: Context, Pz, o: Options) -> np.ndarray:
    """S = R2^T P (paper) or [0, I_m] (exact extension, L = 0), physical."""
    if o.form == _opt.PAPER_FORM:
        return phys_P(ctx, Pz)[ctx.n:, :].copy()
    return np.hstack([np.zeros((ctx.m, ctx.n)), np.eye(ctx.m)])
