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
    Q: np.ndarray                   # (1, N)
    f: float

    @property
    def Abar(self) -> np.ndarray:
        """[A_i, B_i], shape (n, N)."""
        return np.hstack([self.A, self.B])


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
        """Index of the slab holding theta^T xbar = sigma (clamped to the outer slabs)."""
        k = int(np.searchsorted(self.breakpoints, sigma, side="right")) - 1
        return min(max(k, 0), len(self.slabs) - 1)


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
    for k, op in enumerate(spec.operating_points):
        lo, hi = float(bps[k]), float(bps[k + 1])
        contains = lo < 0.0 < hi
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
        width = hi - lo
        slabs.append(Slab(
            index=k, lower=lo, upper=hi, theta=theta.copy(), operating_point=point,
            contains_origin=contains, A=A, B=B, C=C,
            Q=(2.0 * theta / width).reshape(1, n + m), f=-(hi + lo) / width + 0.0,
        ))
    return Palm(
        spec=spec, n=n, m=m, symbols=symbols, f=f, jacobian=jac,
        lower=np.array(spec.lower, dtype=float), upper=np.array(spec.upper, dtype=float),
        theta=theta, breakpoints=bps, slabs=tuple(slabs), origin_slab=origin_slab,
    )
