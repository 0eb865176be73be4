"""PALM construction: SymPy Jacobians per slab (paper eq. ``pls``, ``par1``-``par4``).

For slab i with operating point xbar* = [x*; u*]:

    A_i = df/dx (xbar*),  B_i = df/du (xbar*),  C_i = f(xbar*) - A_i x* - B_i u*

and the slab ``sigma_lo <= theta^T xbar <= sigma_hi`` as a degenerate ellipsoid (eq. ``par3``):

    Q_i = 2 theta^T / (sigma_hi - sigma_lo),  f_i = -(sigma_hi + sigma_lo) / (sigma_hi - sigma_lo)
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
import sympy as sp

from .cells import cells, cut_box, holds_origin, separating_slab
from .spec import Spec


@dataclass(frozen=True, eq=False)
class Slab:
    """One slab of the partition, with its local affine model.

    All vectors are over xbar = [x; u] (length N = n + m) unless stated.
    """

    index: int                      # position in ascending theta^T xbar order
    lower: float                    # sigma_lo
    upper: float                    # sigma_hi
    theta: np.ndarray               # (N,)
    operating_point: np.ndarray     # (N,) xbar*
    contains_origin: bool
    A: np.ndarray                   # (n, n)
    B: np.ndarray                   # (n, m)
    C: np.ndarray                   # (n,)   exactly 0 for the origin slab
    #: the region as a degenerate ellipsoid ``|Q xbar + f| <= 1`` (eq. ``par3``): the slab's
    #: own; a cell's is the slab of one of its directions that holds it, the one whose
    #: interval lies farthest from the origin (largest |f|; theta's on a tie), since the
    #: LMIs' S-procedure needs the region away from the origin
    Q: np.ndarray                   # (1, N)
    f: float
    #: a cell's added directions: (xbar index, lower, upper) each, in index order; () for
    #: the paper's slab. ``lower``/``upper``/``theta`` above are then theta's slab of the cell
    cuts: tuple[tuple[int, float, float], ...] = ()

    @property
    def Abar(self) -> np.ndarray:
        """[A_i, B_i], shape (n, N)."""
        return np.hstack([self.A, self.B])

    def box(self, lower, upper) -> tuple[np.ndarray, np.ndarray]:
        """The box X x U cut to the cell's added directions (the box itself for a slab)."""
        return cut_box(lower, upper, self.cuts)



@dataclass(frozen=True, eq=False)
class Palm:
    """A piecewise affine linear model of ``xdot = f(x, u)`` on the box X x U."""

    spec: Spec
    n: int
    m: int
    symbols: tuple[sp.Symbol, ...]          # xbar symbols, states then inputs
    f: sp.Matrix                            # (n, 1) in the xbar symbols, parameters substituted
    jacobian: sp.Matrix                     # (n, N) df/dxbar
    lower: np.ndarray                       # (N,) box lower bounds over xbar
    upper: np.ndarray                       # (N,) box upper bounds over xbar
    theta: np.ndarray                       # (N,) partition direction
    breakpoints: np.ndarray                 # (l+2,) ascending
    slabs: tuple[Slab, ...]
    origin_slab: int                        # index of the slab that contains the origin
    #: a partition into cells: the added directions as (xbar index, breakpoints); the cells
    #: are ordered theta's slab first, then each added direction's interval (row-major)
    directions: tuple[tuple[int, np.ndarray], ...] = ()
    _numeric: dict = field(default_factory=dict, repr=False, compare=False)

    @property
    def N(self) -> int:
        return self.n + self.m

    @property
    def names(self) -> tuple[str, ...]:
        return tuple(str(s) for s in self.symbols)

    def f_numeric(self, xbar: np.ndarray) -> np.ndarray:
        """f at one point (N,) or many points (K, N); returns (n,) or (K, n)."""
        fn = self._numeric.get("f")
        if fn is None:
            fn = sp.lambdify(self.symbols, list(self.f), modules="numpy")
            self._numeric["f"] = fn
        xb = np.asarray(xbar, dtype=float)
        if xb.ndim == 1:
            return np.array([float(v) for v in fn(*xb)])
        cols = fn(*xb.T)
        return np.stack([np.broadcast_to(np.asarray(c, dtype=float), (xb.shape[0],))
                         for c in cols], axis=1)

    def error(self, slab: Slab, xbar: np.ndarray) -> np.ndarray:
        """e_i(xbar) = f(x,u) - A_i x - B_i u - C_i (eq. ``erro1``); (N,)->(n,), (K,N)->(K,n)."""
        xb = np.asarray(xbar, dtype=float)
        return self.f_numeric(xb) - xb @ slab.Abar.T - slab.C

    def slab_of(self, sigma: float) -> int:
        """Index of theta's slab holding theta^T xbar = sigma (clamped to the outer slabs)."""
        k = int(np.searchsorted(self.breakpoints, sigma, side="right")) - 1
        return min(max(k, 0), len(self.breakpoints) - 2)

    def cell_of(self, xbar) -> int:
        """Index of the slab (or cell) that holds xbar: one search per direction, clamped to
        the outer intervals, combined row-major."""
        xb = np.asarray(xbar, dtype=float)
        k = self.slab_of(float(self.theta @ xb))
        for j, bps in self.directions:
            i = int(np.searchsorted(bps, xb[j], side="right")) - 1
            k = k * (len(bps) - 1) + min(max(i, 0), len(bps) - 2)
        return k


def _eval(M: sp.Matrix, subs: dict) -> np.ndarray:
    """Evaluate a SymPy matrix at a point to float64, exactly rounded from 30 digits."""
    return np.array(M.subs(subs).evalf(30).tolist(), dtype=float)


def build_palm(spec: Spec) -> Palm:
    """Linearise the spec's dynamics at each slab's operating point (eq. ``pls``).

    Parameters
    ----------
    spec : Spec
        A validated spec.

    Returns
    -------
    Palm
        One :class:`Slab` per partition interval, in ascending theta^T xbar order, with
        A_i = df/dx, B_i = df/du at the operating point, C_i = f(xbar*) - A_i x* - B_i u*
        (exactly 0 on the origin slab), and the slab as a degenerate ellipsoid (eq. ``par3``).
    """
    n, m = len(spec.states), len(spec.inputs)
    symbols = spec.symbols
    f = sp.Matrix(spec.dynamics)
    jac = f.jacobian(sp.Matrix(symbols))
    theta = np.array(spec.theta, dtype=float)
    bps = np.array(spec.breakpoints, dtype=float)
    slabs = []
    origin_slab = -1
    for k, (kt, cuts, op) in enumerate(_cells(spec)):
        lo, hi = float(bps[kt]), float(bps[kt + 1])
        contains = holds_origin(lo, hi, cuts)
        point = np.array(op, dtype=float)
        subs = dict(zip(symbols, (sp.Float(v, 30) if v != 0 else sp.Integer(0) for v in op)))
        J = _eval(jac, subs)
        A, B = J[:, :n], J[:, n:]
        if contains:
            origin_slab = k
            C = np.zeros(n)
        else:
            # C_i = f(xbar*) - J xbar*, computed in 30 digits before rounding
            Cs = f.subs(subs) - jac.subs(subs) * sp.Matrix([subs[s] for s in symbols])
            C = np.array(Cs.evalf(30).tolist(), dtype=float).reshape(n)
        Q, fq = separating_slab(theta, lo, hi, cuts)
        slabs.append(Slab(
            index=k, lower=lo, upper=hi, theta=theta.copy(), operating_point=point,
            contains_origin=contains, A=A, B=B, C=C, Q=Q, f=fq, cuts=cuts,
        ))
    return Palm(
        spec=spec, n=n, m=m, symbols=symbols, f=f, jacobian=jac,
        lower=np.array(spec.lower, dtype=float), upper=np.array(spec.upper, dtype=float),
        theta=theta, breakpoints=bps, slabs=tuple(slabs), origin_slab=origin_slab,
        directions=tuple((j, np.array(b, dtype=float)) for j, b in spec.directions),
    )


def _cells(spec: Spec):
    """``(theta's slab, cuts, operating point)`` per slab or cell, row-major. A cell's
    operating point is its theta slab's, with each added coordinate at the centre of its
    interval, or at 0 where the interval holds the origin."""
    if not spec.directions:
        return [(k, (), op) for k, op in enumerate(spec.operating_points)]
    out = []
    for k, cuts in cells(spec.directions, len(spec.operating_points)):
        pt = list(spec.operating_points[k])
        for j, a, b in cuts:
            pt[j] = 0.0 if a < 0.0 < b else 0.5 * (a + b)
        out.append((k, cuts, tuple(pt)))
    return out
