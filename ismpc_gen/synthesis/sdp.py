"""The semidefinite programs' plumbing: the solver and its fallback policy (:class:`Solver`)
and the cvxpy helpers the Lemma 1 and Theorem 2 solves share (symmetric variables, affine
block maps, block matrices).

cvxpy is imported inside the functions only: importing this package loads no solver."""

from __future__ import annotations

import numpy as np


class Solver:
    """Clarabel by default, SCS as fallback; counts the SDPs it was asked to solve.

    Any status Clarabel returns (including the ``*_inaccurate`` ones) is final: the caller
    re-checks every LMI by eigenvalues, so a status is only a hint. SCS (fixed settings) is
    used when Clarabel raises a solver error or returns no status.
    """

    _DONE = ("optimal", "optimal_inaccurate", "infeasible", "infeasible_inaccurate",
             "unbounded", "unbounded_inaccurate")

    def __init__(self) -> None:
        self.count = 0
        self.used: set[str] = set()

    def solve(self, prob) -> str:
        import warnings

        import cvxpy as cp

        self.count += 1
        for name, kw in (("CLARABEL", {}), ("SCS", {"eps": 1e-8, "max_iters": 5000})):
            try:
                with warnings.catch_warnings():
                    warnings.simplefilter("ignore")
                    # no warm start: a reused problem (:class:`theorem2.Phase1Program`) would
                    # otherwise update the previous solver object, and the result would
                    # depend on what was solved before (the search must repeat exactly)
                    prob.solve(solver=name, warm_start=False, **kw)
            except (cp.error.SolverError, ArithmeticError, ValueError):
                continue
            if prob.status in self._DONE:
                self.used.add(name)
                return prob.status
        return prob.status or "solver_error"


def sym(M):
    """The symmetric part (M + M^T) / 2."""
    return 0.5 * (M + M.T)


def neg(M, margin: float):
    """The cvxpy constraint sym(M) <= -margin I."""
    return sym(M) << -margin * np.eye(M.shape[0])


def affine_map(fn, n: int):
    """``(F0, F)`` with ``vec(fn(x)) = F0 + F x`` (column-major vec) for a matrix function
    ``fn`` that is affine in ``x`` in R^n: exact, from n + 1 evaluations. The solves compile
    one matrix product per block instead of a tree of small cvxpy expressions (measured:
    cvxpy's compilation was over 90 % of the design search's time)."""
    F0 = np.asarray(fn(np.zeros(n)), float)
    cols = []
    for j in range(n):
        e = np.zeros(n)
        e[j] = 1.0
        cols.append((np.asarray(fn(e), float) - F0).reshape(-1, order="F"))
    return F0.reshape(-1, order="F"), np.column_stack(cols)


def sym_basis(N: int) -> list[np.ndarray]:
    """A basis of the symmetric N x N matrices: E_kk, and E_kl + E_lk for k < l."""
    out = []
    for k in range(N):
        for j in range(k, N):
            B = np.zeros((N, N))
            B[k, j] = B[j, k] = 1.0
            out.append(B)
    return out


def sym_of(x, basis) -> np.ndarray:
    """The symmetric matrix with coordinates x in ``basis``."""
    out = np.zeros_like(basis[0])
    for c, B in zip(np.asarray(x, float).tolist(), basis):
        if c:
            out = out + c * B
    return out


def sym_var(N: int):
    """(coordinates variable, its symmetric N x N matrix expression, the basis)."""
    import cvxpy as cp

    basis = sym_basis(N)
    v = cp.Variable(len(basis))
    M = cp.reshape(np.column_stack([B.reshape(-1, order="F") for B in basis]) @ v, (N, N),
                   order="F")
    return v, M, basis


def affine_block(F0, F, x):
    """The cvxpy matrix ``mat(F0 + F x)`` (square)."""
    import cvxpy as cp

    d = int(round(np.sqrt(F0.size)))
    return cp.reshape(F @ x + F0, (d, d), order="F")


def bmat(rows):
    """The block matrix of ``rows``: filled in place when every entry is a 2-D number array
    (the affine maps evaluate a block thousands of times per search; ``np.block`` was a
    quarter of the search's time), ``cp.bmat`` otherwise."""
    if all(isinstance(x, np.ndarray) and x.ndim == 2 for r in rows for x in r):
        hs = [r[0].shape[0] for r in rows]
        ws = [x.shape[1] for x in rows[0]]
        out = np.empty((sum(hs), sum(ws)))
        i = 0
        for r, h in zip(rows, hs):
            j = 0
            for x, w in zip(r, ws):
                if x.shape != (h, w):
                    raise ValueError(f"block of shape {x.shape} where ({h}, {w}) belongs")
                out[i:i + h, j:j + w] = x
                j += w
            i += h
        return out
    import cvxpy as cp

    return cp.bmat(rows)


def reshape11(x):
    import cvxpy as cp

    return cp.reshape(x, (1, 1), order="C")
