"""The ``[partition]`` of a spec: theta, and the slabs from ``slabs = N`` (uniform) or from
explicit breakpoints and operating points, each checked against the box (a mixin of
:class:`~ismpc_gen.spec.Validator`)."""

from __future__ import annotations

import numpy as np
import sympy as sp

from ..errors import SpecError, did_you_mean
from .keys import DIRECTION_KEYS, PARTITION_KEYS


class _PartitionSection:
    """The ``[partition]`` checks of :class:`~ismpc_gen.spec.Validator` (they use its
    :meth:`~ismpc_gen.spec.Validator.table`, ``number``, ``quantity``, ``exact`` and
    ``eq_exact``)."""

    def partition(self, variables, symmap, pvals, lo, hi):
        """``[partition]``: (theta, breakpoints, operating points, added directions), from
        ``slabs = N`` (uniform) or from explicit breakpoints and operating points; the added
        directions of a partition into cells from ``[[partition.directions]]``."""
        part = self.table("partition")
        extra = sorted(set(part) - PARTITION_KEYS)
        if extra:
            raise SpecError(f"unknown key {extra[0]!r}", field="partition",
                            hint=did_you_mean(extra[0], PARTITION_KEYS, known="Known keys"))
        theta = self.theta(part, variables, symmap, pvals)
        self.theta_values = tuple(float(t) for t in theta)
        smin = float(np.sum(np.where(theta > 0, theta * lo, theta * hi)))
        smax = float(np.sum(np.where(theta > 0, theta * hi, theta * lo)))
        tol = 1e-9 * max(1.0, abs(smin), abs(smax))

        has_bp = "breakpoints" in part or "operating_points" in part
        if "slabs" in part and has_bp:
            raise SpecError("give either slabs or breakpoints/operating_points, not both",
                            field="partition.slabs")
        if "slabs" in part:
            bps, ops = _uniform_slabs(part["slabs"], theta, smin, smax, tol, lo, hi)
        else:
            bps = self.breakpoints(part, pvals, smin, smax, tol)
            ops = self.operating_points(part, variables, symmap, pvals, theta, bps, lo, hi, tol)
        added = self.directions(part, variables, theta, pvals, lo, hi)
        return (tuple(map(float, theta)), tuple(map(float, bps)),
                tuple(tuple(map(float, o)) for o in ops), added)

    def directions(self, part: dict, variables, theta, pvals, lo, hi):
        """``[[partition.directions]]``: the added directions of a partition into cells, each
        ``along = "x2"`` (one state or input that theta does not involve) with ``slabs = M``
        or ``breakpoints``; returns ``((xbar index, breakpoints), ...)``, ``()`` without."""
        raw = part.get("directions")
        if raw is None:
            return ()
        if not isinstance(raw, list) or not raw or not all(isinstance(d, dict) for d in raw):
            raise SpecError("must be a list of tables, e.g. [[partition.directions]] with "
                            'along = "x2" and slabs = 3', field="partition.directions")
        out, used = [], set()
        for k, d in enumerate(raw):
            field = f"partition.directions[{k}]"
            extra = sorted(set(d) - DIRECTION_KEYS)
            if extra:
                raise SpecError(f"unknown key {extra[0]!r}", field=field,
                                hint=did_you_mean(extra[0], DIRECTION_KEYS, known="Known keys"))
            var = d.get("along")
            if not isinstance(var, str) or var not in variables:
                raise SpecError(f"along must name a state or input, got {var!r}",
                                field=f"{field}.along",
                                hint=did_you_mean(str(var), variables,
                                                  known="States and inputs"))
            j = variables.index(var)
            if theta[j] != 0:
                raise SpecError(f"theta already cuts along {var}", field=f"{field}.along",
                                hint="An added direction splits a variable theta does not "
                                     "involve; refine theta's slabs instead")
            if j in used:
                raise SpecError(f"{var} is cut twice", field=f"{field}.along")
            used.add(j)
            tol = 1e-9 * max(1.0, abs(lo[j]), abs(hi[j]))
            if ("slabs" in d) == ("breakpoints" in d):
                raise SpecError("give either slabs or breakpoints", field=field)
            if "slabs" in d:
                bps = _uniform_breakpoints(d["slabs"], float(lo[j]), float(hi[j]), tol,
                                           f"{field}.slabs")
            else:
                bps = self.direction_breakpoints(d, var, pvals, float(lo[j]), float(hi[j]),
                                                 tol, f"{field}.breakpoints")
            out.append((j, tuple(float(b) for b in bps)))
        return tuple(sorted(out))

    def direction_breakpoints(self, d: dict, var: str, pvals, lo: float, hi: float,
                              tol: float, field: str) -> np.ndarray:
        """An added direction's explicit breakpoints: increasing, covering the variable's
        range, none at the origin (physical values with an [equilibrium])."""
        raw = d.get("breakpoints")
        if not isinstance(raw, list) or len(raw) < 2:
            raise SpecError("must be a list of at least 2 numbers (or give slabs = M)",
                            field=field)
        bps = np.array([self.quantity(v, var, f"{field}[{k}]", pvals)
                        for k, v in enumerate(raw)])
        for k in range(1, len(bps)):
            if not bps[k] > bps[k - 1]:
                raise SpecError(f"not strictly increasing: {bps[k]:.6g} after "
                                f"{bps[k - 1]:.6g}", field=f"{field}[{k}]")
        if bps[0] > lo + tol or bps[-1] < hi - tol:
            raise SpecError(f"[{bps[0]:.6g}, {bps[-1]:.6g}] does not cover {var}'s range "
                            f"[{lo:.6g}, {hi:.6g}]", field=field)
        for k in range(1, len(bps) - 1):
            if abs(bps[k]) <= tol:
                raise SpecError("the origin lies on a boundary", field=f"{field}[{k}]",
                                hint="Move the breakpoint so one interval holds the origin "
                                     "inside")
        bps[0], bps[-1] = max(bps[0], lo), min(bps[-1], hi)
        return bps

    def theta(self, part: dict, variables, symmap, pvals) -> np.ndarray:
        """``partition.theta``: the coefficients over xbar, not all zero."""
        th = part.get("theta")
        if not isinstance(th, dict) or not th:
            raise SpecError("must be a table of coefficients, e.g. { x1 = 1 }",
                            field="partition.theta")
        theta = np.zeros(len(variables))
        for key, val in th.items():
            if key not in symmap:
                raise SpecError(f"{key!r} is not a state or input", field=f"partition.theta.{key}",
                                hint=did_you_mean(key, variables, known="States and inputs"))
            theta[variables.index(key)] = self.number(val, f"partition.theta.{key}", pvals)
        if not np.any(theta != 0):
            raise SpecError("theta is all zero", field="partition.theta")
        return theta

    def breakpoints(self, part: dict, pvals, smin: float, smax: float,
                    tol: float) -> np.ndarray:
        """``partition.breakpoints``: increasing, covering [smin, smax], none at the origin."""
        raw_bp = part.get("breakpoints")
        if not isinstance(raw_bp, list) or len(raw_bp) < 2:
            raise SpecError("must be a list of at least 2 numbers (or give slabs = N)",
                            field="partition.breakpoints")
        bps = np.array([self.quantity(v, None, f"partition.breakpoints[{k}]", pvals)
                        for k, v in enumerate(raw_bp)])
        if self.eq_exact is not None:      # physical theta^T xbar: shift by theta^T xbar_eq
            sig = sum((sp.Rational(float(t)) * self.eq_exact[v]
                       for t, v in zip(self.theta_values, self.eq_exact)), sp.Integer(0))
            bps = np.array([float(sp.N(self.exact(v, "partition.breakpoints") - sig, 30))
                            for v in raw_bp])
        for k in range(1, len(bps)):
            if not bps[k] > bps[k - 1]:
                raise SpecError(f"not strictly increasing: {bps[k]:.6g} after {bps[k - 1]:.6g}",
                                field=f"partition.breakpoints[{k}]")
        if bps[0] > smin + tol or bps[-1] < smax - tol:
            raise SpecError(f"[{bps[0]:.6g}, {bps[-1]:.6g}] does not cover theta^T xbar over the "
                            f"box, which ranges over [{smin:.6g}, {smax:.6g}]",
                            field="partition.breakpoints")
        for k in range(1, len(bps) - 1):
            if abs(bps[k]) <= tol:
                raise SpecError("the origin lies on a slab boundary",
                                field=f"partition.breakpoints[{k}]",
                                hint="Move the breakpoint so one slab holds the origin inside")
        return bps

    def operating_points(self, part: dict, variables, symmap, pvals, theta, bps, lo, hi,
                         tol: float) -> list[np.ndarray]:
        """``partition.operating_points``: one point per slab, in the box and in its slab (the
        origin for the slab that holds it)."""
        L = len(bps) - 1
        raw_op = part.get("operating_points")
        if not isinstance(raw_op, list):
            raise SpecError(f"must be a list with one table per slab ({L})",
                            field="partition.operating_points")
        if len(raw_op) != L:
            raise SpecError(f"has {len(raw_op)} entries for {L} slabs",
                            field="partition.operating_points")
        ops = []
        for k, op in enumerate(raw_op):
            field = f"partition.operating_points[{k}]"
            if not isinstance(op, dict):
                raise SpecError("must be a table such as { x1 = 0.5 }", field=field)
            pt = np.zeros(len(variables))
            for key, val in op.items():
                if key not in symmap:
                    raise SpecError(f"{key!r} is not a state or input", field=f"{field}.{key}",
                                    hint=did_you_mean(key, variables,
                                                      known="States and inputs"))
                pt[variables.index(key)] = self.quantity(val, key, f"{field}.{key}", pvals)
            _check_operating_point(pt, k, field, variables, theta, bps, lo, hi, tol)
            ops.append(pt)
        return ops


def _uniform_slabs(L, theta, smin: float, smax: float, tol: float, lo, hi):
    """``partition.slabs = L``: L equal slabs over [smin, smax] (exactly antisymmetric on a
    symmetric box) and their operating points."""
    if not isinstance(L, int) or isinstance(L, bool) or not 1 <= L <= 1000:
        raise SpecError(f"must be a whole number from 1 to 1000, got {L!r}",
                        field="partition.slabs")
    ks = np.arange(L + 1, dtype=float)
    if abs(smin + smax) <= tol:     # symmetric box: exactly antisymmetric breakpoints
        bps = smax * ((2.0 * ks - L) / L)
    else:
        bps = smin + (smax - smin) * (ks / L)
    bps[0], bps[-1] = smin, smax
    if np.any(np.abs(bps[1:-1]) <= tol):
        raise SpecError(f"with {L} uniform slabs the origin lies on a slab boundary",
                        field="partition.slabs", hint="Consider an odd number of slabs")
    # operating point: the point of the slab's centre plane closest to the origin in the
    # norm scaled by the box half-widths (on the theta axis when theta is one coordinate)
    w = theta * (0.5 * (hi - lo)) ** 2
    tt = float(theta @ w)
    ops = []
    for k in range(L):
        a, b = bps[k], bps[k + 1]
        if a < 0 < b:
            ops.append(np.zeros(len(theta)))
        else:
            op = w * (0.5 * (a + b)) / tt
            if np.any(op < lo - tol) or np.any(op > hi + tol):
                raise SpecError(f"the centre of slab {k} lies outside the box",
                                field="partition.slabs",
                                hint="Give breakpoints and operating_points explicitly")
            ops.append(op)
    return bps, ops


def _uniform_breakpoints(M, lo: float, hi: float, tol: float, field: str) -> np.ndarray:
    """``slabs = M`` of an added direction: M equal intervals over [lo, hi] (exactly
    antisymmetric on a symmetric range); the origin on none of the inner breakpoints."""
    if not isinstance(M, int) or isinstance(M, bool) or not 1 <= M <= 1000:
        raise SpecError(f"must be a whole number from 1 to 1000, got {M!r}", field=field)
    ks = np.arange(M + 1, dtype=float)
    bps = hi * ((2.0 * ks - M) / M) if abs(lo + hi) <= tol else lo + (hi - lo) * (ks / M)
    bps[0], bps[-1] = lo, hi
    if np.any(np.abs(bps[1:-1]) <= tol):
        raise SpecError(f"with {M} uniform intervals the origin lies on a boundary",
                        field=field, hint="Consider an odd number")
    return bps


def _check_operating_point(pt, k: int, field: str, variables, theta, bps, lo, hi,
                           tol: float) -> None:
    """Slab k's operating point lies in the box and in its slab; the origin slab's is 0."""
    for j, v in enumerate(variables):
        if not lo[j] - tol <= pt[j] <= hi[j] + tol:
            raise SpecError(f"{v} = {pt[j]:.6g} lies outside the box "
                            f"[{lo[j]:.6g}, {hi[j]:.6g}]", field=field)
    sig = float(theta @ pt)
    a, b = bps[k], bps[k + 1]
    if not a - tol <= sig <= b + tol:
        if np.count_nonzero(theta) == 1:
            j = int(np.flatnonzero(theta)[0])
            what = f"{variables[j]} = {pt[j]:.4g}"
            lo_s, hi_s = sorted((a / theta[j], b / theta[j]))
            raise SpecError(f"{what} lies outside its slab [{lo_s:.4g}, {hi_s:.4g}]",
                            field=field)
        raise SpecError(f"theta^T xbar = {sig:.4g} lies outside its slab "
                        f"[{a:.4g}, {b:.4g}]", field=field)
    if a < 0 < b and np.any(pt != 0):
        raise SpecError("the slab that holds the origin must have the origin as its "
                        "operating point (C_0 = 0)", field=field)
