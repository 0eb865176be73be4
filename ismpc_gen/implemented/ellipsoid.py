"""The certified set ``{V <= c}`` (``V = xbar^T P xbar``) and the norms the argument takes:
spectral norms, ``P^1/2``, the set's extent and axis intercepts, and sups of linear forms and
of ``sum_j |a_j| |y_j|`` over it (step 2' of :mod:`ismpc_gen.implemented`)."""

from __future__ import annotations

import itertools
import math

import numpy as np


def _norm(M) -> float:
    M = np.atleast_2d(np.asarray(M, float))
    return float(np.linalg.norm(M, 2)) if M.size else 0.0


def _sqrt_p(P: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    w, V = np.linalg.eigh(P)
    if np.min(w) <= 0.0:
        raise ValueError("P is not positive definite")
    return V @ np.diag(np.sqrt(w)) @ V.T, V @ np.diag(1.0 / np.sqrt(w)) @ V.T


def set_extent(P: np.ndarray, level: float) -> list[float]:
    """Per axis, the extent of the set ``{xbar : xbar^T P xbar <= level}``: the largest
    ``|xbar_k|`` on it (its projection on the axis), ``sqrt(level (P^-1)_kk)``.

    Parameters
    ----------
    P : numpy.ndarray, shape (N, N)
        Symmetric positive definite.
    level : float
        The level of the set; a negative one counts as 0 (the set is the origin).

    Returns
    -------
    list of float
        One extent per axis, each a bound of ``|xbar_k|`` over the set (unlike the axis
        intercepts, where the set meets the axis with the other coordinates 0).
    """
    Pinv = np.linalg.inv(P)
    return [float(math.sqrt(max(level, 0.0) * Pinv[j, j])) for j in range(P.shape[0])]


def _axis_widths(P: np.ndarray, level: float) -> list[float]:
    """Per axis, where ``{V <= level}`` meets the axis (the other coordinates 0): the axis
    intercepts, as ``certificate.invariant_set.axis_intercepts`` gives them for the ideal
    loop. Not a bound on |xbar_k| over the set (that is the extent)."""
    return [float(math.sqrt(max(level, 0.0) / P[j, j])) for j in range(P.shape[0])]


def _abs_sup(A: np.ndarray, P: np.ndarray, level: float) -> np.ndarray:
    """Per row ``a`` of ``A``: an upper bound of ``sum_j |a_j| |y_j|`` over ``{y^T P y <= level}``
    (the max over sign patterns of ``sqrt(level b^T P^-1 b)``, ``b = a o sign``; for large
    ``N`` the sum of the row times the extents)."""
    A = np.abs(np.atleast_2d(np.asarray(A, float)))
    Pinv = np.linalg.inv(P)
    Pinv = 0.5 * (Pinv + Pinv.T)
    lv = max(float(level), 0.0)
    crude = A @ np.sqrt(lv * np.maximum(np.diag(Pinv), 0.0))
    N = A.shape[1]
    if N > 14:
        return crude * (1.0 + 1e-9)
    signs = np.array(list(itertools.product((1.0, -1.0), repeat=N - 1))).reshape(-1, N - 1)
    signs = np.hstack([np.ones((signs.shape[0], 1)), signs])
    out = []
    for a, cr in zip(A, crude):
        V = signs * a
        q = float(np.max(np.einsum("ij,jk,ik->i", V, Pinv, V)))
        out.append(min(cr, math.sqrt(lv * max(q, 0.0))))
    return np.asarray(out) * (1.0 + 1e-9)


def _lin_sup(A: np.ndarray, P: np.ndarray, level: float) -> np.ndarray:
    """Per row ``a``: ``sup |a^T y|`` over ``{y^T P y <= level}`` (``sqrt(level a^T P^-1 a)``)."""
    A = np.atleast_2d(np.asarray(A, float))
    q = np.einsum("ij,jk,ik->i", A, np.linalg.inv(P), A)
    return np.sqrt(max(float(level), 0.0) * np.maximum(q, 0.0)) * (1.0 + 1e-9)
