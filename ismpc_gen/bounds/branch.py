"""Interval branch and bound of one sup, and its bracket (local-search lower bound, branch-and-
bound upper bound)."""

from __future__ import annotations

import heapq
import math
import time
from dataclasses import dataclass

import numpy as np

from ..executor import report
from .local import Maximiser, casadi_lower, start_points
from .objectives import ErrorRatio, Objective
from .records import ASPECT, MAX_SPLITS, TINY_BOX, Bracket


@dataclass
class BnbResult:
    lower: float
    upper: float
    argmax: np.ndarray | None
    splits: int
    boxes: int
    converged: bool
    singular: np.ndarray | None = None     # centre of a tiny box whose enclosure stays inf


def _child(obj: Objective, lo: np.ndarray, hi: np.ndarray) -> tuple:
    """A node: its upper bound on box ∩ slab, the box (shrunk to an outer box of box ∩ slab
    for a mixed theta, or to a face by :func:`monotone_face`), for a mixed theta the
    influence of each coordinate (or None), and the guide of the bisection rule (the classic
    forms' bound, :attr:`Objective.guide`)."""
    if obj.mixed:
        sh = obj.shrink(lo, hi)
        if sh is None:
            return -math.inf, lo, hi, None, -math.inf
        lo, hi = sh
    u = obj.upper(lo, hi)
    g = obj.guide
    if not obj.mixed:
        u, lo, hi, g = monotone_face(obj, u, lo, hi, g)
    return u, lo, hi, obj.influence, g


def monotone_face(obj: Objective, u: float, lo: np.ndarray, hi: np.ndarray,
                  g: float | None = None) -> tuple:
    """The monotonicity test of interval branch and bound (axis-aligned slab: box ∩ slab is
    the box). Where the enclosure of d objective / dx_j over the box is >= 0 (<= 0), the sup
    over the box is its sup over the face x_j = hi_j (lo_j): the node becomes that face, with
    the smaller of the two bounds. A flat maximum on an edge (e.g. a bilinear error, largest
    along a whole side) is then searched in fewer dimensions.

    Parameters
    ----------
    obj : Objective
        The sup's objective, just evaluated on the box (its ``monotone`` signs and ``guide``
        are the box's).
    u : float
        The objective's upper bound on the box.
    lo, hi : numpy.ndarray
        The box.
    g : float, optional
        The node's guide (default ``u``).

    Returns
    -------
    tuple
        ``(u, lo, hi, g)``: the smaller bound, the face (the box itself when no coordinate is
        monotone or ``u`` is not finite) and the smaller of the two guides.
    """
    g = u if g is None else g
    sg = obj.monotone
    if not math.isfinite(u) or sg is None or not any(sg):
        return u, lo, hi, g
    lo2, hi2 = lo.copy(), hi.copy()
    for j, s in enumerate(sg):
        if hi[j] > lo[j] and s:
            if s > 0:
                lo2[j] = hi[j]
            else:
                hi2[j] = lo[j]
    if np.array_equal(lo2, lo) and np.array_equal(hi2, hi):
        return u, lo, hi, g
    uf = obj.upper(lo2, hi2)
    return min(u, uf), lo2, hi2, min(g, obj.guide)


def _bisect(obj: Objective, lo: np.ndarray, hi: np.ndarray, j: int) -> tuple:
    """The two children of the box bisected along coordinate j (see :func:`_child`)."""
    m = 0.5 * (lo[j] + hi[j])
    h1 = hi.copy()
    h1[j] = m
    l2 = lo.copy()
    l2[j] = m
    return _child(obj, lo, h1), _child(obj, l2, hi)


def _split_node(obj: Objective, lo: np.ndarray, hi: np.ndarray, infl: np.ndarray | None,
                scale: np.ndarray, U: float, thresh: float) -> tuple | None:
    """The two children of the node [lo, hi] (guide U) to keep, or None when no coordinate
    can be split: the bisection rules of :func:`branch_and_bound` (``thresh`` the level to
    beat: the target, or the best value so far), on the children's guides."""
    choice = None
    rel = (hi - lo) / scale
    smear = None
    if infl is not None and np.all(np.isfinite(infl)) and infl.max() > 0:
        # mixed theta: bisect the coordinate of largest influence (the "smear" rule: the
        # spread of the mean-value form it causes; a coordinate the objective does not see
        # is never cut), 2 evaluations instead of 2N
        ok = (hi > lo) & (rel > 1e-12)
        if np.any(ok):
            smear = int(np.argmax(np.where(ok, infl, -1.0)))
    for j in range(len(lo)):
        if smear is not None:
            if j != smear:
                continue
        elif hi[j] <= lo[j] or rel[j] <= 1e-12 or rel[j] * ASPECT < rel.max():
            continue
        c1, c2 = _bisect(obj, lo, hi, j)
        u1, u2 = c1[4], c2[4]
        key = (max(u1, u2), u1 + u2 if math.isfinite(u1 + u2) else math.inf,
               -(hi[j] - lo[j]) / scale[j])
        if choice is None or key < choice[0]:
            choice = (key, (c1, c2))
    if choice is None:      # a box too small to split
        return None
    if smear is None and U - choice[0][0] < 0.05 * (U - thresh):
        # myopic choice barely helps (e.g. the bound needs several cuts along one
        # coordinate before it moves): bisect the widest coordinate, relative to the slab
        j = int(np.argmax((hi - lo) / scale))
        choice = (None, _bisect(obj, lo, hi, j))
    return choice[1]


#: a running branch and bound reports its state (:func:`ismpc_gen.executor.report`) at most
#: once per REPORT_SECONDS, checking the clock every REPORT_EVERY bisections
REPORT_SECONDS = 1.0
REPORT_EVERY = 16


def _report(obj: Objective, target, best: float, U: float, splits: int, secs: float,
            done: bool = False) -> None:
    """The state of a running branch and bound, for the progress display: the slab, the sup,
    its bracket (or, certifying a pair, the excess bound against the target 0), the boxes
    and their rate."""
    report({"event": "bnb", "slab": int(obj.slab.index), "sup": obj.kind,
            "certifying": target is not None, "lower": float(best), "upper": float(U),
            "splits": int(splits), "boxes": int(obj.boxes), "seconds": float(secs),
            "done": done})


def _settled(U: float, best: float, target: float | None, tol: float,
             atol: float) -> tuple[bool, bool]:
    """``(stop, converged)``: the test at the top of :func:`branch_and_bound`'s loop."""
    if target is not None:
        if U <= target or best > target:
            return True, U <= target
        return False, False
    if math.isfinite(U) and (U <= best or U - best <= max(tol * abs(U), atol)):
        return True, True
    return False, False


def _push_children(heap: list, children, thresh: float, count: int,
                   pruned: float) -> tuple[int, float]:
    """Push the children whose bound exceeds ``thresh``; the others are pruned (their bound
    kept in ``pruned``). Returns the new ``(count, pruned)``."""
    for u, bl, bh, inf_, g in children:
        if u == -math.inf:
            continue
        if u <= thresh:
            pruned = max(pruned, u)
        else:
            # infinite bounds are explored newest first (a depth-first dive): either the
            # enclosure becomes finite on smaller boxes, or a box TINY_BOX small is reached
            # quickly and the singularity is located
            heapq.heappush(heap, (-u, count if math.isfinite(u) else -count, bl, bh, inf_, g))
            count += 1
    return count, pruned


def branch_and_bound(obj: Objective, tol: float, lower: float, argmax: np.ndarray | None,
                      *, target: float | None = None, budget: int = MAX_SPLITS) -> BnbResult:
    """Best-first interval branch and bound of sup obj over the slab box.

    Without ``target``: stop when (U - L) <= max(tol * U, obj.atol), U the largest box upper
    bound (``atol`` is a rounding-level absolute floor, for errors that vanish); an infinite U
    never passes this test. With ``target``: stop as soon as U <= target (certified) or
    L > target (refuted). When the largest bound is still infinite on a box ``TINY_BOX`` of the
    slab box per side, that box's centre is returned as ``singular`` (upper = inf); boxes with
    an infinite bound are split newest first, so that such a box is reached in a few dozen
    bisections rather than after the whole budget.
    The sup is over box ∩ slab: nodes that miss the slab are pruned and, for a slab cut by
    several coordinates (mixed theta), every child is shrunk to an outer box of box ∩ slab.
    At each split every coordinate is tried and the bisection with the smallest child upper
    bound is kept, unless it lowers the bound by less than 5% of the remaining gap: then the
    widest coordinate (relative to the slab box) is bisected. Coordinates already ``ASPECT``
    times thinner (relative to the slab box) than the widest one are not candidates: a box
    whose bound is dominated by one long side would otherwise be sliced thinner forever.
    For a mixed theta, where each node carries the influence of its coordinates (gradient
    enclosure times width), the coordinate of largest influence is bisected instead (2 bound
    evaluations per split rather than 2N). For an axis-aligned slab every node passes the
    monotonicity test (:func:`monotone_face`). The ratio sups also test each node against the
    level ``best * (1 + tol / 2)`` (``ErrorRatio.probe``).
    """
    reg = obj.region
    lo0, hi0 = obj.root()
    scale = np.where(hi0 > lo0, hi0 - lo0, 1.0)
    # ratio: boxes are also tested against the level best * (1 + tol / 2), which settles the
    # many boxes near a flat maximum (see ErrorRatio._ratio_mv)
    probing = isinstance(obj, ErrorRatio) and target is None
    if probing and lower > 0:
        obj.probe = lower * (1 + 0.5 * tol)
    u0 = obj.upper(lo0, hi0)
    g0 = obj.guide
    infl0 = obj.influence
    if not obj.mixed:
        u0, lo0, hi0, g0 = monotone_face(obj, u0, lo0, hi0, g0)
    heap = [(-u0, 0, lo0, hi0, infl0, g0)]
    count = 1
    pruned = -math.inf
    splits = 0
    best, best_x = lower, argmax
    converged = False
    singular = None
    t_start = t_last = time.perf_counter()
    while heap:
        U = -heap[0][0]
        if splits % REPORT_EVERY == 0 and splits:
            now = time.perf_counter()
            if now - t_last >= REPORT_SECONDS:
                t_last = now
                _report(obj, target, best, U, splits, now - t_start)
        stop, converged = _settled(U, best, target, tol, obj.atol)
        if stop:
            break
        if splits >= budget:
            break
        _, _, lo, hi, infl, G = heapq.heappop(heap)
        if not math.isfinite(U) and float(((hi - lo) / scale).max()) < TINY_BOX:
            # the enclosure stays infinite on a box a millionth of the slab that meets the
            # slab: a singularity of f (e.g. a pole on the box edge); the sup is unbounded,
            # stop here (upper = inf)
            singular = obj.to_x((lo + hi) / 2)
            heapq.heappush(heap, (-U, count, lo, hi, infl, G))
            break
        splits += 1
        c = obj.to_x((lo + hi) / 2)
        if not reg.inside(c) and obj.mixed:
            c = obj.to_x(obj.centre(lo, hi)[0])
        if reg.inside(c):
            v = obj.value(c)
            if v > best:
                best, best_x = v, c
        if probing and best > 0:
            obj.probe = best * (1 + 0.5 * tol)
        children = _split_node(obj, lo, hi, infl, scale, G,
                               target if target is not None else best)
        if children is None:    # a box too small to split: keep its bound
            pruned = max(pruned, U)
            continue
        count, pruned = _push_children(heap, children, target if target is not None else best,
                                       count, pruned)
    obj.probe = None
    if time.perf_counter() - t_start >= REPORT_SECONDS:
        _report(obj, target, best, -heap[0][0] if heap else pruned, splits,
                time.perf_counter() - t_start, done=True)
    upper = max(-heap[0][0] if heap else -math.inf, pruned)
    if not heap:                # everything pruned: the bound holds on the whole box
        converged = (math.isfinite(upper) or upper == -math.inf) if target is None \
            else (best <= target and upper <= target)
    if target is None:
        upper = max(upper, best) if math.isfinite(upper) else upper
    return BnbResult(best, upper, best_x, splits, obj.boxes, converged, singular)



def bracket(obj: Objective, mx: Maximiser, tol: float, seed: int,
             ) -> tuple[Bracket, list[np.ndarray], np.ndarray | None]:
    """Bracket sup obj on its slab: CasADi lower bound, interval B&B upper bound.

    Returns the bracket, the candidate points (cuts for the trade-off curve) and, when the sup
    is unbounded, the point where the enclosure stays infinite.
    """
    t0 = time.perf_counter()
    ev0 = mx.evaluations
    lo, x, pts = casadi_lower(obj, mx, start_points(obj.palm, obj.region, seed, obj))
    res = branch_and_bound(obj, tol, lo, x)
    lower = -math.inf
    if res.argmax is not None:
        lower = obj.exact_lower(res.argmax)
    lower = max(lower, 0.0)
    upper = max(res.upper, lower)
    gap = 0.0 if upper == 0 else (upper - lower) / upper
    br = Bracket(lower, upper, None if res.argmax is None else tuple(float(v) for v in res.argmax),
                 time.perf_counter() - t0, mx.evaluations - ev0, res.boxes,
                 res.converged and (gap <= tol * (1 + 1e-9) or upper - lower <= obj.atol))
    if res.argmax is not None:
        pts.append(res.argmax)
    return br, pts, res.singular
