"""The interval branch and bound of :mod:`ismpc_gen.prove` on one slab: the direct and
mean-value forms on a box, best-first bisection along the largest smear, the adaptive budget,
and the claim ``||e|| <= a ||xbar|| + b`` proved, disproved or left undecided
(:func:`prove_bound`)."""

from __future__ import annotations

import heapq
import math
import time
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
import sympy as sp
from flint import arb

from .level_form import LevelForm
from .tape import _ball, _const, _hi, _lo, _mag, _norm_up, _rat, _Tape, exact

DEFAULT_BUDGET = 20_000   # boxes per slab, first round
DEFAULT_MAX_BOXES = 1_000_000   # boxes per slab, the adaptive budget's cap (``certify``)
GROWTH = 4                # the budget's factor from one round to the next
STALL = 0.99              # a round must cut the undecided count or the worst bound by 1 %


@dataclass(frozen=True)
class BoundResult:
    """Outcome of one ``||e|| <= a ||xbar|| + b`` proof on one slab.

    ``status``: ``"proved"``, ``"disproved"`` (a rigorous counterexample: the claim is false)
    or ``"undecided"`` (budget spent, or a box too small to split: a failure).
    ``slack``: proved: the largest relative slack over the decided boxes (<= 0; ``||e|| <= (1
    + slack)(a ||xbar|| + b)`` on the slab); otherwise the relative bound of the worst box left.
    ``attained``: the largest ``||e|| / (a ||xbar|| + b)`` seen at a point of the slab (box
    centres; on failure also a sampled search), with its point.
    ``level_boxes``: proved: the boxes decided by the level form (with the monotonicity test).
    Undecided by the budget (the adaptive budget's last round): ``undecided`` boxes were left,
    ``upper`` bounds the sup of that ratio on the slab (1 + the largest relative bound of the
    boxes left; inf when a box left has no finite one), ``rounds`` holds ``(boxes, undecided,
    worst bound)`` at the end of each round, and ``stop`` says why it did not go on:
    ``"cap"`` (``max_boxes`` reached), ``"stalled"`` (neither the undecided count nor the
    worst bound shrank over a round) or ``"attained"`` (a sampled point exceeds the bound).
    """

    status: str
    boxes: int
    mean_value_boxes: int
    slack: float
    attained: float
    attained_at: tuple[float, ...] | None
    point: tuple[float, ...] | None          # counterexample or undecided box centre
    seconds: float
    reason: str = ""
    undecided: int = 0
    upper: float = math.nan
    rounds: tuple[tuple[int, int, float], ...] = ()
    stop: str = ""
    max_boxes: int = 0
    level_boxes: int = 0

    @property
    def proved(self) -> bool:
        return self.status == "proved"


@dataclass(frozen=True)
class SlabTask:
    """One slab to prove: a picklable work item (SymPy expressions, arrays, floats)."""

    f: tuple                     # SymPy rows of f, exact rationals
    jac: tuple                   # SymPy rows of df/dxbar, exact rationals (n x N)
    symbols: tuple
    Abar: np.ndarray             # (n, N) stored [A_i, B_i]
    C: np.ndarray                # (n,)
    lower: np.ndarray            # (N,) box
    upper: np.ndarray
    theta: np.ndarray
    sigma: tuple[float, float]
    a: float
    b: float
    origin: bool
    budget: int                  # boxes of the first round
    max_boxes: int = 0           # the adaptive budget's cap (<= budget: no second round)


def _residual(task: SlabTask) -> tuple[list[sp.Expr], list[list[sp.Expr]]]:
    """e_k = f_k - Abar_k xbar - C_k and J_e = J - Abar, exactly (rationals), expanded when
    polynomial (so that the affine parts cancel before the interval evaluation)."""
    syms = task.symbols
    n, N = task.Abar.shape
    e, je = [], []
    for k in range(n):
        ek = task.f[k] - sum((_rat(task.Abar[k, j]) * syms[j] for j in range(N)),
                             sp.Integer(0)) - _rat(task.C[k])
        if ek.is_polynomial(*syms):
            ek = sp.expand(ek)
        e.append(ek)
        row = []
        for j in range(N):
            d = task.jac[k][j] - _rat(task.Abar[k, j])
            if d.is_polynomial(*syms):
                d = sp.expand(d)
            row.append(d)
        je.append(row)
    return e, je


class _Forms:
    """The enclosures of one box (see :meth:`Prover._forms`)."""

    __slots__ = ("lo", "hi", "X", "Xc", "D", "ec", "E", "JE", "lbx", "bound", "rel", "how")

    def __init__(self, lo, hi, X, Xc, D, ec, E, JE, lbx, bound, rel, how):
        self.lo, self.hi, self.X, self.Xc, self.D = lo, hi, X, Xc, D
        self.ec, self.E, self.JE, self.lbx = ec, E, JE, lbx
        self.bound, self.rel, self.how = bound, rel, how


class Prover(LevelForm):
    """The branch and bound of one slab (:class:`SlabTask`): the forms on a box, the search,
    its result (:meth:`run`), and the largest ratio sampled on the slab (:meth:`sampled`)."""

    def __init__(self, task: SlabTask):
        self.t = task
        self.n, self.N = task.Abar.shape
        e, je = _residual(task)
        self.e_exprs = e
        flat = [d for row in je for d in row]
        self.tape_e = _Tape(e, task.symbols)
        self.tape_ej = _Tape(e + flat, task.symbols)
        self.tape_j = _Tape(flat, task.symbols)
        self.A = _const(_rat(task.a))
        self.B = _const(_rat(task.b))
        self.theta = [_const(_rat(v)) for v in task.theta]
        self.sig = (_const(_rat(task.sigma[0])), _const(_rat(task.sigma[1])))
        self.scale = np.asarray(task.upper, float) - np.asarray(task.lower, float)
        self.scale[self.scale <= 0] = 1.0
        self.zero_ok = False
        if task.origin:
            z = [sp.Integer(0)] * self.N
            vals = [ek.subs(dict(zip(task.symbols, z))) for ek in e]
            self.zero_ok = all(sp.simplify(v) == 0 for v in vals)
        self.best = (-math.inf, None)       # attained ratio at a box centre in the slab
        self.oblique = np.count_nonzero(task.theta) > 1
        self._level_tapes(e)

    # ------------------------------------------------------------------ geometry
    def initial_box(self) -> tuple[np.ndarray, np.ndarray] | None:
        lo = np.array(self.t.lower, float)
        hi = np.array(self.t.upper, float)
        nz = np.flatnonzero(self.t.theta)
        if nz.size == 1:                      # a slab on one coordinate: clip that axis
            k = int(nz[0])
            q1, q2 = self.sig[0] / self.theta[k], self.sig[1] / self.theta[k]
            e1, e2 = (q1, q2) if self.t.theta[k] > 0 else (q2, q1)
            lo[k] = max(lo[k], _lo(e1))
            hi[k] = min(hi[k], _hi(e2))
            if lo[k] > hi[k]:
                return None
        return lo, hi

    def contract(self, lo: np.ndarray, hi: np.ndarray):
        """The box shrunk to the slab's hull along each theta coordinate (one pass, outward
        rounded); None if it misses the slab. A no-op when theta has one nonzero entry (the
        initial box is clipped)."""
        nz = np.flatnonzero(self.t.theta)
        if nz.size <= 1:
            return lo, hi
        lo, hi = lo.copy(), hi.copy()
        X = [_ball(float(lo[k]), float(hi[k])) for k in range(self.N)]
        for k in nz:
            rest = arb(0)
            for j in nz:
                if j != k:
                    rest = rest + self.theta[j] * X[j]
            q1 = (self.sig[0] - rest) / self.theta[k]
            q2 = (self.sig[1] - rest) / self.theta[k]
            e1, e2 = (q1, q2) if self.t.theta[k] > 0 else (q2, q1)
            a, b = max(lo[k], _lo(e1)), min(hi[k], _hi(e2))
            if a > b:
                return None
            lo[k], hi[k] = a, b
            X[k] = _ball(float(a), float(b))
        return lo, hi

    def _theta_of(self, X: Sequence[arb]) -> arb:
        s = arb(0)
        for th, x, tv in zip(self.theta, X, self.t.theta):
            if tv != 0:
                s = s + th * x
        return s

    def _outside(self, X) -> bool:
        s = self._theta_of(X)
        return bool(s < self.sig[0]) or bool(s > self.sig[1])

    def _inside(self, X) -> bool:
        s = self._theta_of(X)
        return bool(s >= self.sig[0]) and bool(s <= self.sig[1])

    # ------------------------------------------------------------------ one box
    def _forms(self, lo: np.ndarray, hi: np.ndarray) -> _Forms:
        """The enclosures of e and J_e on the box and the bound of the direct form and (origin
        slab) the mean-value form: the claim holds on the *whole* box if ``bound <= 0`` (no
        slab pruning here)."""
        N = self.N
        X = [_ball(float(lo[k]), float(hi[k])) for k in range(N)]
        c = 0.5 * (lo + hi)
        Xc = [arb(float(v)) for v in c]
        vals = self.tape_ej(X)
        nat, JE = vals[:self.n], vals[self.n:]
        ec = self.tape_e(Xc)
        D = [X[j] - Xc[j] for j in range(N)]
        E = []
        for k in range(self.n):
            cen = ec[k]
            row = JE[k * N:(k + 1) * N]
            for j in range(N):
                if lo[j] != hi[j]:
                    cen = cen + row[j] * D[j]
            if nat[k].is_finite() and cen.is_finite():
                try:
                    E.append(nat[k].intersection(cen))
                    continue
                except ValueError:
                    pass
            E.append(cen if cen.is_finite() else nat[k])
        dist = [0.0 if lo[k] <= 0.0 <= hi[k] else min(abs(lo[k]), abs(hi[k])) for k in range(N)]
        lbx = arb(0)
        for d in dist:
            lbx = lbx + arb(d) * arb(d)
        lbx = lbx.sqrt()
        ub_e = _norm_up(E)
        bound = _hi(ub_e - self.A * lbx - self.B)
        rhs = float(self.t.a) * math.sqrt(sum(d * d for d in dist)) + float(self.t.b)
        rel = bound / rhs if rhs > 0 else (math.inf if bound > 0 else -math.inf)
        how = ""
        if bound > 0 and self.zero_ok:
            H = [_ball(min(float(lo[k]), 0.0), max(float(hi[k]), 0.0)) for k in range(N)]
            F = _norm_up(self.tape_j(H))
            gap = _hi(F - self.A)
            ubx = math.sqrt(sum(max(abs(lo[k]), abs(hi[k])) ** 2 for k in range(N)))
            mv_bound = gap * ubx if gap > 0 else gap
            mv_rel = gap / self.t.a if self.t.a > 0 else (math.inf if gap > 0 else -math.inf)
            if mv_bound <= 0 or mv_bound < bound:
                bound, rel, how = mv_bound, mv_rel, "mv"
        return _Forms(lo, hi, X, Xc, D, ec, E, JE, lbx, bound, rel, how)

    def evaluate(self, lo: np.ndarray, hi: np.ndarray):
        """None if the box misses the slab; else (bound, rel, how, split) with ``bound`` an
        upper bound of sup (||e|| - a||xbar|| - b) on the box (or a number <= 0 when the
        level form decided it), ``rel`` relative to the bound's right-hand side, ``how`` what
        decided it: "" (the direct form), "mv" (the mean-value form) or "level" (the level form
        with the monotonicity test, :meth:`_level`)."""
        N = self.N
        X = [_ball(float(lo[k]), float(hi[k])) for k in range(N)]
        if self._outside(X):
            return None
        fm = self._forms(lo, hi)
        bound, rel, how = fm.bound, fm.rel, fm.how
        ec, JE, Xc = fm.ec, fm.JE, fm.Xc
        c = 0.5 * (lo + hi)
        if bound > 0 and self.level:
            lv = self._level(fm)
            if lv is not None:
                bound, rel, how = lv, lv, "level"
        # the centre: a counterexample in rigorous arithmetic, or an attained ratio
        if self._inside(Xc):
            nc = math.sqrt(sum(float(v) ** 2 for v in c))
            ne = math.sqrt(sum(float(v.mid()) ** 2 for v in ec))
            den = self.t.a * nc + self.t.b
            r = ne / den if den > 0 else (math.inf if ne > 0 else 0.0)
            if r > self.best[0]:
                self.best = (r, tuple(float(v) for v in c))
            if bound > 0:
                lb_e = arb(0)
                for v in ec:
                    m = arb(v.abs_lower())
                    lb_e = lb_e + m * m
                ncx = arb(0)
                for v in Xc:
                    ncx = ncx + v * v
                if _lo(lb_e.sqrt() - self.A * ncx.sqrt() - self.B) > 0:
                    return bound, rel, how, -1       # counterexample
        # split: the coordinate of the largest smear
        best_k, best_s = -1, 0.0
        for k in range(N):
            w = float(hi[k] - lo[k])
            if w <= 0:
                continue
            col = [_mag(JE[r * N + k]) for r in range(self.n)]
            s = 0.0
            for m in col:
                mf = _hi(m)
                s += mf * mf
            s = math.sqrt(s) * w
            if not (lo[k] <= 0.0 <= hi[k]):
                s += float(self.t.a) * w
            if not math.isfinite(s):
                s = math.inf
            if s > best_s:
                best_k, best_s = k, s
        if best_k < 0:                           # flat: the widest scaled coordinate
            widths = (hi - lo) / self.scale
            best_k = int(np.argmax(widths)) if float(np.max(widths)) > 0 else -2
        return bound, rel, how, best_k

    # ------------------------------------------------------------------ branch and bound
    def run(self) -> BoundResult:
        t0 = time.perf_counter()
        box = self.initial_box()
        if box is None:
            return BoundResult("proved", 0, 0, -math.inf, -math.inf, None, None,
                               time.perf_counter() - t0, "the slab misses the box")
        heap: list = []
        count = 0
        mv_count = 0
        level_count = 0
        worst_rel = -math.inf
        seq = 0

        def push(lo, hi) -> BoundResult | None:
            nonlocal count, mv_count, level_count, worst_rel, seq
            count += 1
            box = self.contract(lo, hi)
            if box is None:
                return None
            lo, hi = box
            res = self.evaluate(lo, hi)
            if res is None:
                return None
            bound, rel, how, k = res
            if bound <= 0:
                mv_count += how == "mv"
                level_count += how == "level"
                worst_rel = max(worst_rel, rel)
                return None
            c = tuple(float(v) for v in 0.5 * (lo + hi))
            if k == -1:
                return self._result("disproved", count, mv_count, rel, c, t0,
                                    "a box centre violates the bound in rigorous arithmetic")
            if k == -2 or not _splittable(lo[k], hi[k]):
                return self._result("undecided", count, mv_count, rel, c, t0,
                                    "a box too small to split is not decided" + self._why())
            seq += 1
            heapq.heappush(heap, (-bound, seq, lo, hi, k, rel))
            return None

        out = push(*box)
        if out is not None:
            return out
        # the adaptive budget: rounds of GROWTH x the boxes while the boxes left shrink (in
        # number or in their worst bound); every round continues the same best-first search,
        # so a proof is a proof of the same claim and nothing is ever rounded up
        cap = max(int(self.t.budget), int(self.t.max_boxes or 0))
        limit = min(int(self.t.budget), cap)
        rounds: list[tuple[int, int, float]] = []
        last = (len(heap), -heap[0][0]) if heap else (0, 0.0)
        while heap:
            if count >= limit:
                und, worst = len(heap), -heap[0][0]
                stop = ""
                if count >= cap:
                    stop = "cap"
                elif not (und < last[0] or worst < STALL * last[1]):
                    stop = "stalled"
                elif self.best[0] > 1.0 or (not rounds and self.sampled()[0] > 1.0):
                    stop = "attained"
                rounds.append((count, und, float(worst)))
                if stop:
                    return self._undecided(heap, count, mv_count, t0, rounds, stop, cap)
                last = (und, worst)
                limit = min(cap, GROWTH * limit)
            _, _, lo, hi, k, _ = heapq.heappop(heap)
            mid = 0.5 * (lo[k] + hi[k])
            hi1, lo2 = hi.copy(), lo.copy()
            hi1[k] = mid
            lo2[k] = mid
            for a, b in ((lo, hi1), (lo2, hi)):
                out = push(a, b)
                if out is not None:
                    return out
        return BoundResult("proved", count, mv_count, worst_rel, self.best[0], self.best[1],
                           None, time.perf_counter() - t0, level_boxes=level_count)

    def _undecided(self, heap, count, mv_count, t0, rounds, stop, cap) -> BoundResult:
        """The budget's failure: the worst box left, how many are left, and the sup's bracket."""
        _, _, lo, hi, _, rel = heap[0]
        c = tuple(float(v) for v in 0.5 * (lo + hi))
        upper = 1.0 + max(e[5] for e in heap)
        why = {"cap": f"the cap of {cap} boxes reached",
               "stalled": "the boxes left stopped shrinking (neither fewer nor a smaller worst "
                          "bound over the last round)",
               "attained": "a point of the slab exceeds the bound in floating point"}[stop]
        grown = f" in {len(rounds)} rounds" if len(rounds) > 1 else ""
        res = self._result("undecided", count, mv_count, rel, c, t0,
                           f"budget of {count} boxes spent{grown}, {len(heap)} undecided "
                           f"({why})" + self._why())
        return BoundResult(res.status, res.boxes, res.mean_value_boxes, res.slack, res.attained,
                           res.attained_at, res.point, time.perf_counter() - t0, res.reason,
                           len(heap), float(upper), tuple(rounds), stop, int(cap))

    def _why(self) -> str:
        if self.t.origin and not self.zero_ok:
            return ("; f(0) - C_0 is not exactly 0, so ||e_0|| <= a ||xbar|| cannot hold at "
                    "xbar = 0 (no mean-value form)")
        return ""

    def _result(self, status, count, mv_count, rel, point, t0, reason) -> BoundResult:
        ratio, at = self.best
        r2, at2 = self.sampled()
        if r2 > ratio:
            ratio, at = r2, at2
        slack = ratio - 1.0 if ratio > 1.0 else rel
        return BoundResult(status, count, mv_count, float(slack), float(ratio), at, point,
                           time.perf_counter() - t0, reason)

    # ------------------------------------------------------------------ attained ratio
    def sampled(self, points: int = 4096, seed: int = 0) -> tuple[float, tuple | None]:
        """The largest ||e|| / (a ||xbar|| + b) at sampled points of the slab (floats; a
        lower bound of the sup, for the report), refined by a pattern search."""
        box = self.initial_box()
        if box is None:
            return -math.inf, None
        lo, hi = box
        N = self.N
        fn = sp.lambdify(self.t.symbols, self.e_exprs, modules="numpy")
        rng = np.random.default_rng(seed)
        pts = [lo + (hi - lo) * rng.random((points, N))]
        if N <= 10:
            corners = np.array([[hi[k] if (mask >> k) & 1 else lo[k] for k in range(N)]
                                for mask in range(2 ** N)])
            pts.append(corners)
            for k in range(N):      # the face centres and the centre
                p = np.tile(0.5 * (lo + hi), (2, 1))
                p[0, k], p[1, k] = lo[k], hi[k]
                pts.append(p)
            # along the axes (the ratio is often worst where the other coordinates vanish)
            ax = np.clip(np.zeros(N), lo, hi)
            for k in range(N):
                p = np.tile(ax, (65, 1))
                p[:, k] = np.linspace(lo[k], hi[k], 65)
                pts.append(p)
        P = np.vstack(pts)
        th = np.asarray(self.t.theta, float)
        a, b = float(self.t.a), float(self.t.b)

        def ratio(Z):
            s = Z @ th
            ok = (s >= self.t.sigma[0]) & (s <= self.t.sigma[1])
            with np.errstate(all="ignore"):
                cols = fn(*Z.T)
                E = np.stack([np.broadcast_to(np.asarray(v, float), (Z.shape[0],))
                              for v in cols], axis=1)
                ne = np.linalg.norm(E, axis=1)
                den = a * np.linalg.norm(Z, axis=1) + b
                r = np.where(den > 0, ne / np.where(den > 0, den, 1.0),
                             np.where(ne > 0, np.inf, 0.0))
            r = np.where(ok & np.isfinite(ne), r, -np.inf)
            return r

        r = ratio(P)
        order = np.argsort(-r)[:5]
        best_r, best_p = -math.inf, None
        for i in order:
            p, v = P[i].copy(), float(r[i])
            step = 0.25 * (hi - lo)
            for _ in range(40):
                cand = []
                for k in range(N):
                    for sgn in (-1.0, 1.0):
                        q = p.copy()
                        q[k] = min(max(q[k] + sgn * step[k], lo[k]), hi[k])
                        cand.append(q)
                C = np.array(cand)
                rc = ratio(C)
                j = int(np.argmax(rc))
                if rc[j] > v:
                    p, v = C[j], float(rc[j])
                else:
                    step = 0.5 * step
            if v > best_r:
                best_r, best_p = v, tuple(float(x) for x in p)
        return best_r, best_p


def _splittable(lo: float, hi: float) -> bool:
    mid = 0.5 * (lo + hi)
    return lo < mid < hi


def _run_task(task: SlabTask) -> BoundResult:
    """Module-level entry point (picklable by reference) for one slab."""
    if not (math.isfinite(task.a) and math.isfinite(task.b) and task.a >= 0 and task.b >= 0):
        # the forms bound sup (||e|| - a ||xbar||) with min ||xbar|| (a >= 0) and the level
        # form squares the right-hand side (>= 0): a negative or NaN pair is never decided
        return BoundResult("undecided", 0, 0, math.inf, math.nan, None, None, 0.0,
                           f"the pair (a, b) = ({task.a:.6g}, {task.b:.6g}) is not finite and "
                           ">= 0: the interval proof decides ||e|| <= a ||xbar|| + b only then")
    try:
        return Prover(task).run()
    except (ValueError, TypeError, ZeroDivisionError) as exc:
        return BoundResult("undecided", 0, 0, math.inf, math.nan, None, None, 0.0,
                           f"cannot evaluate the error in interval arithmetic: {exc}")


def prove_bound(f: Sequence[sp.Expr], symbols: Sequence[sp.Symbol], Abar, C, lower, upper,
                theta, sigma: tuple[float, float], a: float, b: float, *,
                origin: bool = False, budget: int = DEFAULT_BUDGET,
                max_boxes: int | None = None) -> BoundResult:
    """Prove ``||f(xbar) - Abar xbar - C||_2 <= a ||xbar||_2 + b`` on the slab
    ``sigma[0] <= theta^T xbar <= sigma[1]`` of the box ``[lower, upper]``.

    ``budget`` boxes first; with ``max_boxes`` above it, the adaptive budget goes on in rounds
    of :data:`GROWTH` x the boxes while the boxes left shrink, up to ``max_boxes`` (None: one
    round of ``budget``).

    ``origin``: the slab holds the origin and ``b = 0`` (the mean-value form is used near 0;
    it needs ``f(0) - C = 0`` exactly). Floats (in ``f`` and the arrays) are taken as the exact
    binary values they hold.
    """
    syms = tuple(symbols)
    fx = tuple(exact(sp.sympify(e)) for e in f)
    jac = tuple(tuple(sp.diff(e, s) for s in syms) for e in fx)
    task = SlabTask(fx, jac, syms, np.atleast_2d(np.asarray(Abar, float)),
                    np.atleast_1d(np.asarray(C, float)), np.asarray(lower, float),
                    np.asarray(upper, float), np.asarray(theta, float),
                    (float(sigma[0]), float(sigma[1])), float(a), float(b), bool(origin),
                    int(budget), int(max_boxes or 0))
    return _run_task(task)
