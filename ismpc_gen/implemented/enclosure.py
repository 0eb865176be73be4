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
        jlos.append([prove._lo(v) for v in jv])
        jhis.append([prove._hi(v) for v in jv])
    return Enclosure(f_max, lx, lu, len(los), f_abs, np.asarray(los), np.asarray(his),
                     np.asarray(jlos).reshape(-1, n, N), np.asarray(jhis).reshape(-1, n, N))
