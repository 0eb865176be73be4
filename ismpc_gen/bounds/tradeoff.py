"""The (eps_f, eps_g) trade-off curve by cutting planes, and the certification of a pair."""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from ..model import Palm, Slab
from .branch import branch_and_bound
from .enclosure import Enclosure
from .local import Maximiser
from .objectives import make_objective
from .records import DEFAULT_ENCLOSURES, MAX_SPLITS


def lp_pair(rs: np.ndarray, es: np.ndarray, w: float, amax: float, bmax: float,
             ) -> tuple[float, float]:
    """min w a + b s.t. a r_k + b >= E_k, 0 <= a <= amax, 0 <= b <= bmax (piqp)."""
    import piqp

    if len(rs) == 0:
        return 0.0, 0.0
    sc = np.maximum(rs, 1.0)
    G = np.asfortranarray(np.column_stack([-rs / sc, -1.0 / sc]))
    hu = -es / sc
    hl = np.full_like(hu, -1e30)
    s = piqp.DenseSolver()
    s.settings.verbose = False
    s.settings.eps_abs = 1e-10
    s.settings.eps_rel = 1e-10
    reg = 1e-12 * max(1.0, w)
    s.setup(np.asfortranarray(np.diag([reg * w, reg])), np.array([w, 1.0]), None, None, G, hl,
            hu, np.zeros(2), np.array([max(amax, 0.0), max(bmax, 0.0)]))
    status = s.solve()
    if status != piqp.PIQP_SOLVED:   # pragma: no cover - bounded, feasible LP
        return float(max(amax, 0.0)), float(max(bmax, 0.0))
    a, b = (float(v) for v in s.result.x)
    a = min(max(a, 0.0), amax)
    # exact feasibility for the known points (piqp tolerances)
    b = min(max(b, float(np.max(es - a * rs)) if len(rs) else 0.0, 0.0), max(bmax, b))
    return a, b


@dataclass
class PairPoints:
    """Known (||xbar||, ||e||) points per slab: the cuts of the LP."""

    xs: dict

    def arrays(self, slabs: Sequence[int]) -> tuple[np.ndarray, np.ndarray]:
        rs, es = [], []
        for j in slabs:
            for r, e, _ in self.xs[j]:
                rs.append(r)
                es.append(e)
        return np.array(rs), np.array(es)

    def add(self, j: int, palm: Palm, slab: Slab, x: np.ndarray) -> None:
        r = float(np.linalg.norm(x))
        e = float(np.linalg.norm(palm.error(slab, x)))
        self.xs[j].append((r, e, np.asarray(x, dtype=float)))


def certify_pair(palm: Palm, enc: Enclosure, regions: dict, mx: Maximiser,
                  pts: PairPoints, slabs: Sequence[int], w: float, amax: float, bmax: float,
                  tol: float, budget: int = MAX_SPLITS, enclosures: str = DEFAULT_ENCLOSURES,
                  ) -> tuple[float, float, float, int] | None:
    """Cutting planes then a certified pair on the given slabs: (a, b_lower, b_certified, evals).

    ``b_lower`` is max over every known point of ||e|| - a ||xbar||: no valid pair with this
    ``a`` has a smaller b. ``b_certified`` passed the interval branch and bound on every slab.
    None when the certification fails within its budget (the caller falls back to the paper's
    split of the certified sups, which is always valid). On one slab, a run that ran out of
    budget still bounds the excess from above by U: ``b + U`` is certified with no further run,
    so the margin grows only while its next trial is below the best such ``b + U`` (measured on
    maglev: its per-slab pairs took 1 to 5 runs each, 123 s in all).

    When ``bmax`` (the certified sup of ||e|| over these slabs) is itself at the rounding level
    of the slabs' objectives (their ``atol``: e.g. a slab where the PALM is exact up to
    rounding), the pair is ``(0, bmax)`` at once: valid, and no branch and bound could certify
    a smaller b there (measured on dc_motor: 8 such slabs took 168 s of failing certifications).
    """
    ev0 = mx.evaluations
    floor = min((make_objective(palm, enc, regions[j], "pair").atol for j in slabs),
                default=0.0)
    if 0.0 <= bmax <= floor:
        rs, es = pts.arrays(slabs)
        return 0.0, min(max(float(np.max(es)) if len(es) else 0.0, 0.0), bmax), bmax, 0
    a = b = 0.0
    for _ in range(30):                         # cutting-plane rounds
        rs, es = pts.arrays(slabs)
        a, b = lp_pair(rs, es, w, amax, bmax)
        worst = 0.0
        for j in slabs:
            reg = regions[j]
            obj = make_objective(palm, enc, reg, "pair", a, b, enclosures)
            known = sorted(pts.xs[j], key=lambda t: -(t[1] - a * t[0]))[:3]
            starts = np.array([t[2] for t in known])
            for x in mx.maximise("pair", reg.slab, reg, starts, a, b):
                v = obj.value(x)
                if v > 1e-9 * (w * a + b + 1e-300):
                    pts.add(j, palm, reg.slab, x)
                worst = max(worst, v)
        if worst <= 0.1 * tol * (w * a + b):
            break
    margin = max(0.5 * tol * (w * a + b), 1e-12 * (1.0 + bmax))
    lifted = math.inf       # one slab: b + U of a run that ran out of budget (certified)
    b_lo = 0.0
    for _ in range(8):                          # certification, growing the margin if needed
        rs, es = pts.arrays(slabs)
        b_lo = max(float(np.max(es - a * rs)) if len(rs) else 0.0, 0.0)
        bc = b_lo + margin
        if bc >= lifted:
            break
        ok = True
        for j in slabs:
            obj = make_objective(palm, enc, regions[j], "pair", a, bc, enclosures)
            res = branch_and_bound(obj, tol, -math.inf, None, target=0.0, budget=budget)
            if not res.converged:
                ok = False
                if res.lower > 0 and res.argmax is not None:
                    pts.add(j, palm, regions[j].slab, res.argmax)
                if len(slabs) == 1 and 0 < res.upper < math.inf:
                    # the unfinished run still bounds the excess: ||e|| - a ||xbar|| - bc <= U
                    # on the slab, so (a, bc + U) is valid (the sum rounded up)
                    lifted = min(lifted, math.nextafter(bc + res.upper, math.inf))
                break
        if ok:
            return a, b_lo, bc, mx.evaluations - ev0
        margin *= 2
    if lifted < math.inf:
        return a, min(b_lo, lifted), lifted, mx.evaluations - ev0
    return None


def tradeoff_weight(opts, amax: float, bmax: float) -> float:
    """R in "minimise eps_f R + eps_g": ``DesignOptions.eps_weight`` if set, else bmax / amax.

    With R = sup||e|| / sup(||e||/||xbar||) the objective is a / amax + b / bmax (up to a
    factor), so the chosen pair is never worse in it than the paper's split (amax/2, bmax/2),
    which lies on the line a / amax + b / bmax = 1.
    """
    w = getattr(opts, "eps_weight", None)
    if w is not None:
        return float(w)
    return bmax / amax if amax > 0 else 1.0


def trace_curve(pts: PairPoints, slabs: Sequence[int], w: float, amax: float, bmax: float,
           ) -> tuple[tuple[float, float], ...]:
    """Pareto points of the outer trade-off curve from the known cuts, for weights around w.

    Every valid pair lies on or above this curve (it is the lower envelope of cuts through
    points that were actually evaluated); the certified pair is one of its points lifted by the
    certification margin.
    """
    rs, es = pts.arrays(slabs)
    cand = set()
    for k in range(-8, 9):
        a, b = lp_pair(rs, es, w * 4.0 ** k, amax, bmax)
        cand.add((a, b))
    out: list[tuple[float, float]] = []
    for a, b in sorted(cand):
        if out and a - out[-1][0] <= 1e-9 * (1 + amax):
            if b < out[-1][1]:
                out[-1] = (out[-1][0], b)
            continue
        if not out or b < out[-1][1] - 1e-12 * (1 + bmax):
            out.append((a, b))
    return tuple((float(a), float(b)) for a, b in out)
