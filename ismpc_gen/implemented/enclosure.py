"""The enclosure of ``f`` and its Jacobian on a grid of the certified set's bounding box, and
the PALM error's Lipschitz constants near one slab read from it (steps 2 and 3' of
:mod:`ismpc_gen.implemented`): outward-rounded arb arithmetic on :mod:`ismpc_gen.prove`'s
tape."""

from __future__ import annotations

import functools
import itertools
import math
from dataclasses import dataclass

import numpy as np

from .. import prove

#: Sub-boxes of the grid on which f and its Jacobian are enclosed.
GRID_BOXES = 4096


@dataclass(frozen=True, eq=False)
class Enclosure:
    """Upper bounds over a box (X x U, or the certified set's bounding box): ``sup ||f||``,
    ``sup ||df/dx||_F``, ``sup ||df/du||_F`` and ``sup |f_j|``.

    Per grid box it keeps the box (``lo``, ``hi``, shape ``(boxes, N)``) and outward float
    bounds of every Jacobian entry (``jlo``, ``jhi``, shape ``(boxes, n, N)``), from which
    :meth:`error_lipschitz` bounds the Jacobian of one slab's PALM error near that slab.
    """

    f_max: float
    L_x: float
    L_u: float
    boxes: int
    f_abs: np.ndarray        # per row of f, sup |f_j|
    lo: np.ndarray
    hi: np.ndarray
    jlo: np.ndarray
    jhi: np.ndarray
    mid: np.ndarray | None = None      # a point of each box (its float midpoint)
    fm_lo: np.ndarray | None = None    # outward bounds of f at that point, (boxes, n)
    fm_hi: np.ndarray | None = None

    def error_lipschitz(self, n: int, A: np.ndarray, B: np.ndarray, Q: np.ndarray, f: float,
                        pad: float) -> tuple[float, float]:
        """``(sup ||df/dx - A||_F, sup ||df/du - B||_F)`` over the grid boxes that meet the slab
        widened to ``|Q xbar + f| <= 1 + pad``: outward in floats."""
        lx, lu, _ = self.error_columns(n, A, B, Q, f, pad)
        return lx, lu

    def error_columns(self, n: int, A: np.ndarray, B: np.ndarray, Q: np.ndarray, f: float,
                      pad: float) -> tuple[float, float, np.ndarray]:
        """:meth:`error_lipschitz` and, per state ``j``, ``sup ||(df/dx - A)[:, j]||`` over the
        same boxes (so ``||e(x + y, u) - e(x, u)|| <= sum_j cols_j |y_j|`` on a segment there)."""
        return _near_query(*_slab_profile(self, n, _Key(A), _Key(B), _Key(Q),
                                          float(f)), n, pad)


def error_sup(enc: Enclosure, M: np.ndarray, A: np.ndarray, B: np.ndarray, C: np.ndarray,
              Q: np.ndarray, f: float) -> float:
    """An upper bound of ``sup ||M e(xbar)||`` (``e = f(x, u) - A x - B u - C`` the slab's PALM
    error) over the grid boxes that meet the slab ``|Q xbar + f| <= 1``: ``inf`` without the
    midpoint values.

    On each box, by the mean-value theorem row by row, ``M e(xbar) = M e(c) + sum_j M (J(xi) -
    [A B])[:, j] (xbar_j - c_j)`` with ``c`` the box's point and ``J`` the Jacobian of ``f``
    somewhere in the box; ``|row . (J - [A B])[:, j]|`` is bounded from the Jacobian's interval
    enclosure (centre and radius), ``M e(c)`` from the interval of ``f(c)``, and every float
    operation is covered by a relative ``1e-12`` outward (the terms are few and of one
    magnitude). The boxes cover the certified set's bounding box, so the bound holds on the
    slab inside the set."""
    if enc.mid is None or enc.fm_lo is None or enc.fm_hi is None:
        return math.inf
    n = A.shape[0]
    Qv = np.asarray(Q, float).reshape(-1)
    lo_s = enc.lo @ np.where(Qv > 0, Qv, 0.0) + enc.hi @ np.where(Qv < 0, Qv, 0.0) + f
    hi_s = enc.hi @ np.where(Qv > 0, Qv, 0.0) + enc.lo @ np.where(Qv < 0, Qv, 0.0) + f
    slack = 1e-12 * (1.0 + np.abs(lo_s) + np.abs(hi_s))
    on = (hi_s + slack >= -1.0) & (lo_s - slack <= 1.0)
    if not np.any(on):
        return 0.0
    M = np.asarray(M, float).reshape(-1, n)
    AB = np.hstack([A, B])
    c = enc.mid[on]
    fc, fr = 0.5 * (enc.fm_lo[on] + enc.fm_hi[on]), 0.5 * (enc.fm_hi[on] - enc.fm_lo[on])
    lin = c @ AB.T + C
    ec = fc - lin                                               # (boxes, n)
    scale = np.abs(fc) + np.abs(c) @ np.abs(AB).T + np.abs(C)
    at_c = np.abs(ec @ M.T) + (fr + 1e-12 * scale) @ np.abs(M).T    # |M e(c)|, (boxes, m)
    rad = np.maximum(c - enc.lo[on], enc.hi[on] - c) * (1.0 + 1e-15)   # |xbar - c| per axis
    jc = 0.5 * (enc.jlo[on] + enc.jhi[on]) - AB                 # (boxes, n, N)
    jr = 0.5 * (enc.jhi[on] - enc.jlo[on])
    Ma = np.abs(M)
    # per output row i and column j: |M_i . jc[:, :, j]| + |M_i| . jr[:, :, j]
    cen = np.abs(np.einsum("in,bnj->bij", M, jc))
    wid = np.einsum("in,bnj->bij", Ma, jr)
    rest = np.einsum("bij,bj->bi", (cen + wid) * (1.0 + 1e-12), rad)
    rows = (at_c + rest) * (1.0 + 1e-12)
    top = float(np.max(np.sqrt(np.sum(rows * rows, axis=1)))) * (1.0 + 1e-12)
    return top if math.isfinite(top) else math.inf       # an unbounded (nan) enclosure


def _near_query(lo_s, hi_s, lx_box, lu_box, col_box, n: int,
                pad: float) -> tuple[float, float, np.ndarray]:
    """The maxima of :meth:`Enclosure.error_columns` over the boxes near the slab."""
    pad = 1.0 + pad
    slack = 1e-12 * (1.0 + np.abs(lo_s) + np.abs(hi_s))
    near = (hi_s + slack >= -pad) & (lo_s - slack <= pad)
    cols = (np.max(col_box[near], axis=0) if np.any(near) else np.zeros(n))
    return (float(np.max(lx_box[near], initial=0.0)),
            float(np.max(lu_box[near], initial=0.0)), cols)


class _Key:
    """An array as an lru_cache key (by value: its bytes and shape)."""

    __slots__ = ("a", "h")

    def __init__(self, a: np.ndarray):
        self.a = np.ascontiguousarray(np.asarray(a, float))
        self.h = hash((self.a.shape, self.a.tobytes()))

    def __hash__(self) -> int:
        return self.h

    def __eq__(self, other) -> bool:
        return (isinstance(other, _Key) and self.a.shape == other.a.shape
                and self.a.tobytes() == other.a.tobytes())


@functools.lru_cache(maxsize=1024)
def _slab_profile(enc: Enclosure, n: int, A: _Key, B: _Key, Q: _Key, f: float):
    """Per grid box: the range of ``Q xbar + f`` and the outward sups of ``||df/dx - A||_F``
    and ``||df/du - B||_F`` (what :meth:`Enclosure.error_lipschitz` maximises over the boxes
    near the slab; it depends on the sample time only through ``pad``)."""
    Qv = Q.a.reshape(-1)
    lo_s = enc.lo @ np.where(Qv > 0, Qv, 0.0) + enc.hi @ np.where(Qv < 0, Qv, 0.0) + f
    hi_s = enc.hi @ np.where(Qv > 0, Qv, 0.0) + enc.lo @ np.where(Qv < 0, Qv, 0.0) + f
    ref = np.hstack([A.a.reshape(n, n), B.a.reshape(n, -1)])
    dev = np.maximum(np.abs(enc.jlo - ref), np.abs(enc.jhi - ref))
    dev = dev * (1.0 + 1e-15) + 1e-300               # the float subtraction, outward
    up = 1.0 + 1e-14
    lx = np.sqrt(np.sum(dev[:, :, :n] ** 2, axis=(1, 2))) * up
    lu = np.sqrt(np.sum(dev[:, :, n:] ** 2, axis=(1, 2))) * up
    cols = np.sqrt(np.sum(dev[:, :, :n] ** 2, axis=1)) * up          # (boxes, n)
    for a in (lo_s, hi_s, lx, lu, cols):
        a.setflags(write=False)
    return lo_s, hi_s, lx, lu, cols


def enclose(rp: prove.RecordPalm, boxes: int = GRID_BOXES, lower=None, upper=None) -> Enclosure:
    """Enclose ``f`` and its Jacobian on a grid of ``[lower, upper]`` (default: the box X x U),
    kept per grid box."""
    n, N = rp.n, rp.N
    lower = rp.lower if lower is None else lower
    upper = rp.upper if upper is None else upper
    per = max(1, int(math.floor(boxes ** (1.0 / N) + 1e-9)))
    exprs = list(rp.f) + [e for row in rp.jacobian for e in row]
    tape = prove._Tape(exprs, rp.symbols)
    point = prove._Tape(list(rp.f), rp.symbols)
    mids, fmlo, fmhi = [], [], []
    edges = [np.linspace(lower[k], upper[k], per + 1) for k in range(N)]
    f_max = lx = lu = 0.0
    f_abs = np.zeros(n)
    los, his, jlos, jhis = [], [], [], []
    for idx in itertools.product(range(per), repeat=N):
        bl = [float(edges[k][j]) for k, j in enumerate(idx)]
        bh = [float(edges[k][j + 1]) for k, j in enumerate(idx)]
        vals = tape([prove._ball(a, b) for a, b in zip(bl, bh)])
        fv, jv = vals[:n], vals[n:]
        jx = [jv[r * N + c] for r in range(n) for c in range(n)]
        ju = [jv[r * N + c] for r in range(n) for c in range(n, N)]
        f_max = max(f_max, prove._hi(prove._norm_up(fv)))
        f_abs = np.maximum(f_abs, [prove._hi(prove._mag(v)) for v in fv])
        lx = max(lx, prove._hi(prove._norm_up(jx)))
        lu = max(lu, prove._hi(prove._norm_up(ju)))
        los.append(bl)
        his.append(bh)
        mid = [min(max(0.5 * (a + b), a), b) for a, b in zip(bl, bh)]
        fm = point([prove._ball(v, v) for v in mid])
        mids.append(mid)
        fmlo.append([prove._lo(v) for v in fm])
        fmhi.append([prove._hi(v) for v in fm])
        jlos.append([prove._lo(v) for v in jv])
        jhis.append([prove._hi(v) for v in jv])
    return Enclosure(f_max, lx, lu, len(los), f_abs, np.asarray(los), np.asarray(his),
                     np.asarray(jlos).reshape(-1, n, N), np.asarray(jhis).reshape(-1, n, N),
                     np.asarray(mids), np.asarray(fmlo), np.asarray(fmhi))
