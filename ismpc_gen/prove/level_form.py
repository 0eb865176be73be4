"""The level form of :mod:`ismpc_gen.prove`'s branch and bound: ``g = ||e||^2 - (a ||xbar|| +
b)^2 <= 0`` on a box (no division; exact polynomials when e is polynomial) and the
monotonicity test, which moves the claim to a face of the box where the gradient of g has one
sign. Switched by :data:`ismpc_gen.prove.LEVEL_FORM`."""

from __future__ import annotations

import math
from typing import TYPE_CHECKING

import sympy as sp
from flint import arb

from .tape import _ball, _even_pow, _hi, _rat, _Tape

if TYPE_CHECKING:
    from .branch import _Forms

LEVEL_TERMS = 4000        # the level form's P is expanded when sum (terms of e_k)^2 is below


def _meet(x: arb, y: arb) -> arb:
    """The intersection of two enclosures of one quantity (either one if they do not meet in
    floating point, or when one is not finite)."""
    if not y.is_finite():
        return x
    if not x.is_finite():
        return y
    try:
        return x.intersection(y)
    except ValueError:
        return x


def _level_rel(gub: float, rmax: float) -> float:
    """The relative slack (<= 0, for the report) that ``g <= gub <= 0`` on a box gives:
    ||e|| <= sqrt(1 + gub / rhs^2) rhs <= sqrt(1 + gub / rmax^2) rhs, rmax >= rhs on the box."""
    if rmax <= 0:
        return -1.0
    return math.sqrt(max(0.0, 1.0 + gub / (rmax * rmax))) - 1.0


class LevelForm:
    """The level form of :class:`~ismpc_gen.prove.branch.Prover` (its methods on one box): ``g =
    ||e||^2 - (a ||xbar|| + b)^2 <= 0``, with the monotonicity test (see
    :mod:`ismpc_gen.prove`). Built by the prover's ``__init__`` (:meth:`_level_tapes`)."""

    def _level_tapes(self, e: list[sp.Expr]) -> None:
        """The level form g = ||e||^2 - (a ||xbar|| + b)^2 = P - 2 a b ||xbar|| with
        P = ||e||^2 - a^2 ||xbar||^2 - b^2: the claim holds at a point iff g <= 0 there (its
        right-hand side is >= 0), and g has no division. P and its gradient are expanded
        exactly when e is polynomial (the terms cancel before the interval evaluation);
        otherwise they are composed from the enclosures of e and J_e."""
        from . import LEVEL_FORM  # the package's switch, read by every new prover

        syms = self.t.symbols
        self.level = LEVEL_FORM
        self.a2, self.b2 = self.A * self.A, self.B * self.B
        self.ab2 = 2 * self.A * self.B
        self.tape_p = self.tape_pg = None
        if not all(ek.is_polynomial(*syms) for ek in e):
            return
        if sum(len(sp.Add.make_args(ek)) ** 2 for ek in e) > LEVEL_TERMS:
            return
        try:                        # exact rational polynomials (fast, no assumptions)
            polys = [sp.Poly(ek, *syms, domain="QQ") for ek in e]
        except (sp.PolynomialError, sp.CoercionFailed, sp.GeneratorsError):
            return
        a, b = _rat(self.t.a), _rat(self.t.b)
        P = sp.Poly(-(a * a) * sum((x * x for x in syms), sp.Integer(0)) - b * b, *syms,
                    domain="QQ")
        for q in polys:
            P = P + q * q
        grad = [P.diff(x) for x in syms]
        N = len(syms)
        hess = [grad[i].diff(syms[j]).as_expr() for i in range(N) for j in range(N)]
        first = [P.as_expr()] + [g.as_expr() for g in grad]
        self.tape_p = _Tape(first, syms)               # P and its gradient at the centre
        self.tape_pg = _Tape(first + hess, syms)       # ... and the Hessian, on the box

    def _g(self, fm: _Forms) -> tuple[float, list[arb]]:
        """An upper bound of g on the box of ``fm`` (the natural extension of P intersected with
        its mean-value form, minus 2 a b min ||xbar||) and an enclosure of its gradient there
        (for the b ||xbar|| term, of its generalised gradient: x_j / ||xbar|| has the sign of
        x_j and modulus <= 1, also where ||xbar|| = 0)."""
        N = self.N
        if self.tape_pg is not None:
            vals = self.tape_pg(fm.X)
            Pn, G, H = vals[0], list(vals[1:N + 1]), vals[N + 1:]
            cv = self.tape_p(fm.Xc)
            Pc = cv[0]
            for j in range(N):             # the gradient's mean-value form (exact Hessian)
                cen = cv[1 + j]
                for i in range(N):
                    if fm.lo[i] != fm.hi[i]:
                        cen = cen + H[j * N + i] * fm.D[i]
                G[j] = _meet(G[j], cen)
        else:
            JE = fm.JE
            Pn = -self.b2
            Pc = -self.b2
            for k in range(self.n):
                Pn = Pn + _even_pow(fm.E[k], 2)
                Pc = Pc + _even_pow(fm.ec[k], 2)
            G = []
            for j in range(N):
                Pn = Pn - self.a2 * _even_pow(fm.X[j], 2)
                Pc = Pc - self.a2 * fm.Xc[j] * fm.Xc[j]
                s = arb(0)
                for k in range(self.n):
                    s = s + fm.E[k] * JE[k * N + j]
                G.append(2 * s - 2 * self.a2 * fm.X[j])
        cen = Pc
        for j in range(N):
            if fm.lo[j] != fm.hi[j]:
                cen = cen + G[j] * fm.D[j]
        ub = min(_hi(Pn), _hi(cen))
        if self.t.a > 0 and self.t.b > 0:
            ub = _hi(arb(ub) - self.ab2 * fm.lbx) if math.isfinite(ub) else ub
            nx = arb(0)
            for x in fm.X:
                nx = nx + _even_pow(x, 2)
            nx = nx.sqrt()
            for j in range(N):
                lo, hi = float(fm.lo[j]), float(fm.hi[j])
                q = _ball(0.0 if lo >= 0 else -1.0, 0.0 if hi <= 0 else 1.0)
                if nx > 0:
                    try:
                        q = q.intersection(fm.X[j] / nx)
                    except ValueError:
                        pass
                G[j] = G[j] - self.ab2 * q
        return ub, G

    def _level(self, fm: _Forms) -> float | None:
        """The level form and the monotonicity test on the box of ``fm``: a relative slack
        (<= 0) when ``sup g <= 0`` on the box is proved, else None.

        Where the gradient enclosure of g over the whole box has one sign in x_j, g is largest
        on the face x_j = hi_j (>= 0) or lo_j (<= 0): ``sup_box g = sup_face g``, over the whole
        box, so proving the claim on the whole face (the direct, mean-value or level form, no
        slab pruning) proves it on the box, whatever the slab. The test repeats on the face.
        A coordinate of theta is fixed only when the slab is axis-aligned (the box is clipped
        to it, so the face stays on the slab's boundary) or the face is inside the slab; on an
        oblique slab a face outside it would carry error the slab does not have (a proof on
        such a face would still be sound, but would rarely succeed)."""
        lo0, hi0 = fm.lo, fm.hi
        ubx = math.sqrt(sum(max(abs(lo0[k]), abs(hi0[k])) ** 2 for k in range(self.N)))
        rmax = float(self.t.a) * ubx + float(self.t.b)
        for _ in range(self.N + 1):
            gub, G = self._g(fm)
            if gub <= 0:
                return _level_rel(gub, rmax)
            lo, hi = fm.lo.copy(), fm.hi.copy()
            moved = []
            for j in range(self.N):
                if lo[j] < hi[j]:
                    if G[j] >= 0:           # certain: every point of the ball is >= 0
                        lo[j] = hi[j]
                        moved.append(j)
                    elif G[j] <= 0:
                        hi[j] = lo[j]
                        moved.append(j)
            if self.oblique and any(self.t.theta[j] != 0 for j in moved):
                if not self._inside([_ball(float(lo[k]), float(hi[k])) for k in range(self.N)]):
                    for j in moved:
                        if self.t.theta[j] != 0:
                            lo[j], hi[j] = fm.lo[j], fm.hi[j]
                    moved = [j for j in moved if self.t.theta[j] == 0]
            if not moved:
                return None
            fm = self._forms(lo, hi)
            if fm.bound <= 0:               # the claim on the whole face (report: its slack)
                if fm.how == "mv":          # ||e|| <= (a + gap) ||xbar||, gap = rel * a
                    gap = fm.rel * float(self.t.a)
                    lb = float(fm.lbx.mid())
                    gub = gap * (2.0 * float(self.t.a) + gap) * lb * lb
                else:                       # ||e|| <= rhs + bound: g <= bound * min rhs
                    gub = fm.bound * (float(self.t.a) * float(fm.lbx.mid()) + float(self.t.b))
                return _level_rel(min(gub, 0.0), rmax)
        return None
