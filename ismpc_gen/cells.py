"""A partition into cells: theta's slabs (eq. ``par2``) times the intervals of added
directions, each one state or input that theta does not involve.

Cell ``i`` is row-major, theta's slab first: ``i = (k_theta M_1 + k_1) M_2 + k_2 ...`` for
``M_j`` intervals along added direction j. The LMIs see a cell as one degenerate ellipsoid
(eq. ``par3``) that holds it: the slab of the direction whose interval lies farthest from the
origin (largest ``|f|``; theta's on a tie). Lemma 1's S-procedure (eq. ``lemmaf``, the form
of Rodrigues and Boyd) takes one such slab; its ``lambda (I - f f^T)`` corner cannot be
negative definite for an ellipsoid of two or more rows, so the cell's own box is not used.
A cell that meets the origin along every direction is the origin cell (C = D = 0).

Pure numpy: the model, ``certify`` and the interval prover re-derive a record's cells here.
"""

from __future__ import annotations

import numpy as np

from .errors import DesignFileError


def cell_count(directions) -> int:
    """The number of cells per slab of theta: the product of the added interval counts."""
    out = 1
    for _, b in directions:
        out *= len(b) - 1
    return out


def cell_cuts(directions, i: int) -> tuple[int, tuple[tuple[int, float, float], ...]]:
    """``(theta's slab, cuts)`` of cell ``i``: cuts ``(xbar index, lower, upper)`` per added
    direction, in the directions' order."""
    cuts = []
    for j, b in reversed(tuple(directions)):
        M = len(b) - 1
        i, r = divmod(int(i), M)
        cuts.append((int(j), float(b[r]), float(b[r + 1])))
    return i, tuple(reversed(cuts))


def cells(directions, slabs: int):
    """``(theta's slab, cuts)`` of every cell, row-major."""
    per = cell_count(directions)
    return [cell_cuts(directions, i) for i in range(slabs * per)]


def _par3_rows(theta, lo: float, hi: float, cuts) -> list[tuple[np.ndarray, float]]:
    """Eq. ``par3`` of theta's slab and of each cut, ``(row (N,), f)``, in that order."""
    theta = np.asarray(theta, dtype=float)
    width = hi - lo
    rows = [(2.0 * theta / width, -(hi + lo) / width + 0.0)]
    for j, a, b in cuts:
        r = np.zeros(theta.size)
        r[j] = 2.0 / (b - a)
        rows.append((r, -(b + a) / (b - a) + 0.0))
    return rows


def _farthest(rows) -> int:
    """The row whose slab lies farthest from the origin: the largest |f|, the first on a tie."""
    return max(range(len(rows)), key=lambda k: (abs(rows[k][1]), -k))


def separating_slab(theta, lo: float, hi: float, cuts) -> tuple[np.ndarray, float]:
    """``(Q (1, N), f)`` of the degenerate ellipsoid the LMIs use for a slab (eq. ``par3``:
    ``Q = 2 theta^T / (hi - lo)``, ``f = -(hi + lo) / (hi - lo)``) or a cell (the slab of its
    direction farthest from the origin, see the module docstring)."""
    rows = _par3_rows(theta, lo, hi, cuts)
    r, f = rows[_farthest(rows)]
    return r.reshape(1, -1), f


def extra_rows(theta, lo: float, hi: float, cuts) -> tuple[np.ndarray, np.ndarray]:
    """``(Q (p, N), f (p,))``: the ``par3`` rows of a cell's other directions, each a slab
    that holds the cell besides :func:`separating_slab`'s. Theorem 2 (and the sampled-data
    argument) give each its own S-procedure multiplier (eq. ``par4`` per direction), so its
    LMI need hold only on the cell's box, not on the one slab; ``p = 0`` for a slab."""
    N = np.asarray(theta).size
    if not cuts:
        return np.zeros((0, N)), np.zeros(0)
    rows = _par3_rows(theta, lo, hi, cuts)
    k = _farthest(rows)
    rest = rows[:k] + rows[k + 1:]
    return np.array([r for r, _ in rest]), np.array([f for _, f in rest])


def holds_origin(lo: float, hi: float, cuts) -> bool:
    """Does the slab (or cell) hold the origin in its interior along every direction?"""
    return lo < 0.0 < hi and all(a < 0.0 < b for _, a, b in cuts)


def cut_box(lower, upper, cuts) -> tuple[np.ndarray, np.ndarray]:
    """The box cut to a cell's added intervals."""
    lo = np.array(lower, dtype=float)
    hi = np.array(upper, dtype=float)
    for j, a, b in cuts:
        lo[j], hi[j] = max(lo[j], a), min(hi[j], b)
    return lo, hi


def record_directions(raw, N: int) -> tuple[tuple[int, np.ndarray], ...]:
    """A record's ``partition.directions``: per added direction its xbar index and
    increasing breakpoints; () when there is none. DesignFileError names what is wrong."""
    if raw is None:
        return ()
    if not isinstance(raw, list):
        raise DesignFileError("partition.directions must be a list", field="design.json")
    out = []
    for k, d in enumerate(raw):
        j = d.get("index") if isinstance(d, dict) else None
        if isinstance(j, bool) or not isinstance(j, int) or not 0 <= j < N:
            raise DesignFileError(f"partition.directions[{k}].index must be an xbar index",
                                  field="design.json")
        try:
            b = np.array(d.get("breakpoints"), dtype=float)
        except (TypeError, ValueError):
            b = np.zeros(0)
        if b.ndim != 1 or b.size < 2 or not np.all(np.isfinite(b)) or \
                not np.all(np.diff(b) > 0):
            raise DesignFileError(f"partition.directions[{k}].breakpoints must be at least 2 "
                                  "increasing finite numbers", field="design.json")
        out.append((j, b))
    return tuple(out)
