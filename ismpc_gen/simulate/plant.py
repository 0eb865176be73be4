"""The plant ``xdot = f(x, u)`` of a design as fast numeric functions (:class:`Plant`): f, its
Jacobian, f over a batch of points, and a CasADi CVODES integrator with the input held."""

from __future__ import annotations

import math

import numpy as np
import sympy as sp

from ..design import Design
from ..spec import parse_dynamics

_CASADI_FUNCS = ("sin", "cos", "tan", "exp", "log", "sqrt", "tanh", "sinh", "cosh", "atan",
                 "asin", "acos")


class Plant:
    """``xdot = f(x, u)`` of a design (eq. ``nonl``), as fast numeric functions.

    Built from ``design.parameters`` and ``design.dynamics`` through
    :func:`ismpc_gen.spec.parse_dynamics`.
    """

    def __init__(self, design: Design):
        self.n, self.m = design.n, design.m
        symbols, exprs = parse_dynamics(design.states, design.inputs, design.parameters,
                                        design.dynamics)
        self.symbols = tuple(symbols)
        self.exprs = tuple(exprs)
        self._f = sp.lambdify(self.symbols, list(self.exprs), modules="math", cse=True)
        jac = sp.Matrix(self.exprs).jacobian(sp.Matrix(self.symbols))
        self._jac = sp.lambdify(self.symbols, jac.tolist(), modules="math", cse=True)
        self._integrators: dict[float, object] = {}
        self._f_rows = None

    def f(self, xbar) -> np.ndarray:
        """f at xbar = [x; u], shape (n,)."""
        return np.array(self._f(*xbar), dtype=float)

    def f_rows(self, xbars: np.ndarray, out: np.ndarray | None = None) -> np.ndarray:
        """f at every row of ``xbars`` (shape (b, N)), shape (b, n): the model lambdified
        once for NumPy, so that one call evaluates a whole batch of points. With ``out``
        (shape (b, >= n)), written into its first n columns (and ``out`` returned)."""
        if self._f_rows is None:
            self._f_rows = sp.lambdify(self.symbols, list(self.exprs), modules="numpy",
                                       cse=True)
        xb = np.asarray(xbars, dtype=float)
        if out is None:
            out = np.empty((len(xb), self.n))
        for k, v in enumerate(self._f_rows(*xb.T)):
            out[:, k] = v                  # a constant component broadcasts
        return out

    def jacobian(self, xbar) -> np.ndarray:
        """df/dxbar at xbar, shape (n, N)."""
        return np.array(self._jac(*xbar), dtype=float)

    def integrator(self, dt: float, rtol: float, atol: float):
        """A CasADi CVODES integrator over ``[0, dt]`` with ``u`` held (a parameter)."""
        key = (float(dt), float(rtol), float(atol))
        F = self._integrators.get(key)
        if F is None:
            import casadi as ca

            x = ca.SX.sym("x", self.n)
            u = ca.SX.sym("u", self.m)
            args = [x[k] for k in range(self.n)] + [u[k] for k in range(self.m)]
            mod = {name: getattr(ca, name) for name in _CASADI_FUNCS}
            mod.update({"pi": math.pi, "E": math.e})
            fcas = sp.lambdify(self.symbols, list(self.exprs), modules=[mod])
            ode = ca.vertcat(*[ca.SX(v) if isinstance(v, (int, float)) else v
                               for v in fcas(*args)])
            F = ca.integrator("plant", "cvodes", {"x": x, "p": u, "ode": ode}, 0.0, float(dt),
                              {"abstol": atol, "reltol": rtol, "max_num_steps": 100000})
            self._integrators[key] = F
        return F
