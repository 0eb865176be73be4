"""The record checks of :mod:`ismpc_gen.certify` that need no eps: the margin and decay rate,
the uncertain rows, the origin slab's offset, the partition the controller runs on (eq.
``par3``) and Theorem 1's gains (eqs. ``cont``, ``errd``); and the row helpers every record
check shares."""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

from ..cells import cell_count, cell_cuts, holds_origin, separating_slab
from ..checks import LmiCheck
from ..design import lookup, lookup_or
from .blocks import _selector

MARGIN_FLOOR = 1e-9      # strict LMIs are checked as max_eig <= -margin: margin must be > 0
RTOL = 1e-9              # relative tolerance of the record checks (rounding of stored floats)


def _row(label: str, slab: int | None, value: float, ok: bool, detail: str = "",
         warning: str | None = None) -> LmiCheck:
    return LmiCheck(label, slab, float(value), bool(ok), warning, detail)


def _short(need: float, have: float) -> float:
    """Relative shortfall of ``have`` below ``need`` (positive = below)."""
    return (need - have) / max(abs(need), 1e-300)


def _rel_gap(a, b) -> float:
    a = np.asarray(a, float)
    b = np.asarray(b, float)
    if a.shape != b.shape:
        return float("inf")
    if a.size == 0:
        return 0.0
    return float(np.max(np.abs(a - b)) / max(1.0, float(np.max(np.abs(b)))))


def _scalar_checks(margin: float, decay: float) -> list[LmiCheck]:
    """``certificate.margin`` >= MARGIN_FLOOR and ``lemma1.decay_rate`` >= 0."""
    return [
        _row("certificate.margin", None, margin,
             bool(np.isfinite(margin) and margin >= MARGIN_FLOOR),
             f"margin {margin:.3g} must be >= {MARGIN_FLOOR:g} (strict LMIs are checked as "
             "max eig <= -margin)"),
        _row("lemma1.decay_rate", None, decay, bool(np.isfinite(decay) and decay >= 0.0),
             f"decay rate {decay:.3g} must be >= 0 (Vdot <= -2 a V, eq. lemmaf)"),
    ]


def _partition_checks(data: dict, raw: list, lower: np.ndarray,
                      upper: np.ndarray) -> list[LmiCheck]:
    """The partition the controller runs on (``partition.theta``, ``partition.breakpoints``
    and, for cells, ``partition.directions``) is the one the LMIs certify: eq. ``par3`` for
    every slab's (Q_i, f_i) (a cell's: that of its direction farthest from the origin)."""
    theta = np.asarray(lookup(data, "partition.theta"), float)
    bps = np.asarray(lookup(data, "partition.breakpoints"), float).ravel()
    dirs = [(int(d["index"]), np.asarray(d["breakpoints"], float).ravel())
            for d in lookup_or(data, "partition.directions", None) or ()]
    cells = cell_count(dirs)
    L = len(raw)
    Lt = L // cells
    out = []
    # the partition covers the box along theta (the bounds were computed slab by slab)
    lo_box = float(np.sum(np.minimum(theta * lower, theta * upper)))
    hi_box = float(np.sum(np.maximum(theta * lower, theta * upper)))
    scale = max(1.0, abs(lo_box), abs(hi_box))
    ok = (L % cells == 0 and bps.size == Lt + 1 and bool(np.all(np.isfinite(bps)))
          and bool(np.all(np.diff(bps) > 0))
          and theta.shape == lower.shape and bool(np.any(theta != 0)))
    gap = float("inf")
    if ok:
        gap = max(bps[0] - lo_box, hi_box - bps[-1]) / scale
        ok = gap <= RTOL
    out.append(_row("partition.breakpoints", None, gap, ok,
                    f"{Lt + 1} strictly increasing breakpoints covering theta^T xbar over the box "
                    f"[{lo_box:.6g}, {hi_box:.6g}]"))
    names = list(lookup_or(data, "system.states", [])) + list(lookup_or(data, "system.inputs", []))
    for k, (j, b) in enumerate(dirs):
        okd = bool(0 <= j < lower.size and theta[j] == 0 and b.size >= 2
                   and np.all(np.isfinite(b)) and np.all(np.diff(b) > 0)
                   and j < len(names) and lookup(data, "partition.directions")[k].get("along")
                   == names[j])
        sc = max(1.0, abs(float(lower[j])), abs(float(upper[j]))) if okd else 1.0
        g = max(b[0] - lower[j], upper[j] - b[-1]) / sc if okd else float("inf")
        out.append(_row("partition.direction", k, g, okd and g <= RTOL,
                        f"partition.directions[{k}]: strictly increasing breakpoints covering "
                        f"xbar[{j}] over the box, a coordinate theta does not involve, named by "
                        "its along"))
    if bps.size != Lt + 1 or L % cells:
        return out
    for i, s in enumerate(raw):
        kt, cuts = cell_cuts(dirs, i)
        lo, hi = float(bps[kt]), float(bps[kt + 1])
        g = max(_rel_gap(s["lower"], lo), _rel_gap(s["upper"], hi), _rel_gap(s["theta"], theta))
        stored = [(int(c["index"]), float(c["lower"]), float(c["upper"]))
                  for c in s.get("cuts") or ()]
        if len(stored) != len(cuts) or any(a[0] != c[0] for a, c in zip(stored, cuts)):
            g = float("inf")
        else:
            for a, c in zip(stored, cuts):
                g = max(g, _rel_gap(a[1], c[1]), _rel_gap(a[2], c[2]))
        out.append(_row("partition.slab", i, g, g <= RTOL,
                        f"slabs[{i}] lower/upper/theta must be breakpoints [{kt}], [{kt + 1}] and "
                        "partition.theta" + (", its cuts the directions' intervals" if dirs
                                             else "")))
        Q, f = separating_slab(theta, lo, hi, cuts)
        g = max(_rel_gap(np.asarray(s["Q"], float).reshape(1, -1), Q), _rel_gap(s["f"], f))
        out.append(_row("partition.par3", i, g, g <= RTOL,
                        f"slabs[{i}] Q, f must be 2 theta^T/(hi - lo), -(hi + lo)/(hi - lo) "
                        "(eq. par3) of the partition" + (
                            " (a cell: of its direction farthest from the origin, which holds "
                            "it)" if dirs else "")))
        inside = holds_origin(lo, hi, cuts)
        out.append(_row("partition.origin", i, 0.0 if bool(s["contains_origin"]) == inside
                        else 1.0, bool(s["contains_origin"]) == inside,
                        f"slabs[{i}].contains_origin must be {inside} (lower < 0 < upper)"))
    return out


def _origin_offset_checks(slabs: Sequence[dict]) -> list[LmiCheck]:
    """The origin slab's blocks (eqs. ``lemmaf``, ``lmi2``) assume Cbar_0 = [C_0; D_0] = 0."""
    out = []
    for i, s in enumerate(slabs):
        if s["contains_origin"]:
            c = np.concatenate([np.asarray(s["C"], float).ravel(),
                                np.asarray(s["D"], float).ravel()])
            v = float(np.max(np.abs(c))) if c.size else 0.0
            out.append(_row("slab.origin_offset", i, v, v == 0.0,
                            "the origin slab needs C_0 = 0 and D_0 = 0 (its LMI blocks have no "
                            "affine term)"))
    return out


def _rows_check(rows, n: int, slabs: Sequence[dict]) -> tuple[LmiCheck, tuple[int, ...] | None]:
    """``theorem2.rows``: the rows of f left out of the error channel carry no PALM error.

    A row k not in ``rows`` must have the same A_i, B_i rows on every slab and C_i[k] = 0: then
    (f(0) = 0, the PALM linearises f) the row is affine and e_i's row k vanishes. Necessary
    only: that the row of f itself is affine is the model's business (``uncertain_rows``).
    Returns the row and the rows to use for the Theorem 2 blocks (None if malformed).
    """
    if rows is None:
        return _row("theorem2.rows", None, 0.0, True, "all rows of f are uncertain"), None
    try:
        idx = [int(r) for r in rows]
    except (TypeError, ValueError):
        idx = []
    if (not idx or len(set(idx)) != len(idx) or any(r < 0 or r >= n for r in idx)
            or any(isinstance(r, bool) or float(r) != int(r) for r in rows)):
        return _row("theorem2.rows", None, float("inf"), False,
                    f"rows {rows!r} must be distinct row indices in [0, {n}), at least one"), None
    worst = 0.0
    bad = []
    for k in sorted(set(range(n)) - set(idx)):
        A0 = np.asarray(slabs[0]["A"], float)[k]
        B0 = np.asarray(slabs[0]["B"], float)[k]
        for s in slabs:
            g = max(_rel_gap(np.asarray(s["A"], float)[k], A0),
                    _rel_gap(np.asarray(s["B"], float)[k], B0),
                    abs(float(np.asarray(s["C"], float).ravel()[k])))
            if g > RTOL:
                bad.append(k)
            worst = max(worst, g)
    bad = sorted(set(bad))
    detail = (f"rows {sorted(idx)} uncertain; " + (
        f"row(s) {bad} of f carry PALM error (A/B rows differ across slabs or C != 0) but are "
        "left out of the error channel" if bad else "the others are affine and exact"))
    return _row("theorem2.rows", None, worst, not bad, detail), tuple(sorted(idx))


def _theorem1_checks(data: dict, S: np.ndarray, n: int, rows, eps: list,
                     L: int) -> list[LmiCheck]:
    """Theorem 1 (eqs. ``cont``, ``errd``): gamma, delta > 0, alpha_i >= eps_g,i ||S_x E||_2,
    upsilon_coeff_i >= eps_f,i ||S_x E||_2."""
    gamma = float(lookup(data, "gains.gamma"))
    delta = float(lookup(data, "gains.delta"))
    alpha = [float(v) for v in lookup(data, "gains.alpha")]
    ups = [float(v) for v in lookup(data, "gains.upsilon_coeff")]
    out = [_row("theorem1.gamma", None, gamma, bool(np.isfinite(gamma) and gamma > 0),
                f"gamma {gamma:.3g} must be > 0 (eq. cont)"),
           _row("theorem1.delta", None, delta, bool(np.isfinite(delta) and delta > 0),
                f"delta {delta:.3g} must be > 0 (s/(||s|| + delta), eq. cont)")]
    if len(alpha) != L or len(ups) != L or len(eps) != L:
        out.append(_row("theorem1.alpha", None, float("inf"), False,
                        "gains.alpha, gains.upsilon_coeff need one entry per slab"))
        return out
    Sx = S[:, :n] @ _selector(n, rows)
    nS = float(np.linalg.norm(Sx, 2)) if Sx.size else 0.0
    for i in range(L):
        ef, eg = (float(v) for v in eps[i])
        for label, have, e, what in (("theorem1.alpha", alpha[i], eg, "eps_g"),
                                     ("theorem1.upsilon", ups[i], ef, "eps_f")):
            need = e * nS
            sh = _short(need, have) if need > 0 else (0.0 if have >= 0 else np.inf)
            out.append(_row(label, i, sh, bool(np.isfinite(have)) and sh <= RTOL,
                            f"{label.split('.')[1]} {have:.6g} must be >= {what} ||S_x E|| = "
                            f"{need:.6g} (eq. errd)"))
    return out
