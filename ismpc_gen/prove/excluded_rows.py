"""The rows of f left out of the error channel (``theorem2.rows``, :mod:`ismpc_gen.prove`):
their error vanishes identically, or is only the rounding of the stored coefficients and the
LMI margin and gamma absorb it."""

from __future__ import annotations

import math

import numpy as np
import sympy as sp

from .palm import RecordPalm
from .tape import _ball, _rat, _Tape

#: An excluded row's residual counts as the rounding of the stored coefficients (not as model
#: error) when every coefficient is within this relative size of the coefficient it rounds.
ROUNDING_RESIDUAL = 1e-12


def _affine_residual(ek: sp.Expr, symbols, Abar_row, C_k) -> tuple[float, float] | None:
    """``(delta, beta)`` with ``|e_k| <= delta ||xbar|| + beta`` when the residual is affine with
    coefficients at the level of the stored floats' rounding; None otherwise."""
    if not ek.is_polynomial(*symbols) or sp.Poly(ek, *symbols).total_degree() > 1:
        return None
    coeffs = [sp.Rational(ek.coeff(x)) for x in symbols]
    beta = abs(sp.Rational(ek.subs({x: 0 for x in symbols})))
    refs = [abs(float(v)) for v in Abar_row] + [abs(float(C_k))]
    for c, ref in zip(coeffs + [beta], refs):
        if abs(float(c)) > ROUNDING_RESIDUAL * max(1.0, ref):
            return None
    delta = math.sqrt(float(sum(c * c for c in coeffs))) * (1.0 + 1e-12)
    return delta, float(beta) * (1.0 + 1e-12)


def _zero_rows(rp: RecordPalm, i: int) -> tuple[list[int], tuple[float, float]]:
    """Rows outside ``theorem2.rows`` whose error e_i is not identically 0 (exactly), and the
    summed ``(delta, beta)`` of those whose residual is only the rounding of the stored A/B/C
    (an affine ``1/5`` stored as the double ``0.2``): :func:`_rounding_covered` decides those."""
    if rp.rows is None:
        return [], (0.0, 0.0)
    s = rp.stored[i]
    Abar = np.hstack([s["A"], s["B"]])
    bad = []
    delta = beta = 0.0
    for k in sorted(set(range(rp.n)) - set(rp.rows)):
        ek = rp.f[k] - sum((_rat(Abar[k, j]) * rp.symbols[j] for j in range(rp.N)),
                           sp.Integer(0)) - _rat(s["C"][k])
        ek = sp.expand(ek) if ek.is_polynomial(*rp.symbols) else ek
        if ek == 0 or sp.simplify(ek) == 0:
            continue
        try:
            X = [_ball(float(a), float(b)) for a, b in zip(rp.lower, rp.upper)]
            v = _Tape([ek], rp.symbols)(X)[0]
            if v.is_zero():
                continue
        except (ValueError, TypeError, ZeroDivisionError):
            pass
        rounding = _affine_residual(ek, rp.symbols, Abar[k], s["C"][k])
        if rounding is None:
            bad.append(k)
        else:
            delta, beta = math.hypot(delta, rounding[0]), beta + rounding[1]
    return bad, (delta, beta)


def _rounding_covered(data: dict, rp: RecordPalm, delta: float, beta: float) -> str | None:
    """Whether the LMI margin and gamma absorb a rounding residual ``|e| <= delta ||xbar|| +
    beta`` in the rows left out of the error channel; None if so, else why not.

    Theorem 2's blocks hold with ``block <= -margin I`` (scaled), so the sliding motion has
    ``Vdot <= -margin (||xbar_z||^2 + 1)`` (the Schur complement keeps the margin); the residual
    adds at most ``2 ||T P R1|| (delta ||T|| + beta) (||xbar_z||^2 + 1)``. In Theorem 1 it adds
    ``||S_x|| (delta r + beta)`` to ``sdot``, which gamma must dominate (r = max ||xbar||).
    """
    cert = data["certificate"]
    h = np.asarray(cert["scaling"], float)
    P = np.asarray(cert["theorem2"]["P"], float)
    S = np.asarray(data["gains"]["S"], float)
    margin, gamma = float(cert["margin"]), float(data["gains"]["gamma"])
    n = rp.n
    T = np.diag(h)
    lmi = 2.0 * float(np.linalg.norm(T @ P[:, :n], 2)) * (delta * float(np.max(h)) + beta)
    r = float(np.linalg.norm(np.maximum(np.abs(rp.lower), np.abs(rp.upper))))
    reach = float(np.linalg.norm(S[:, :n], 2)) * (delta * r + beta)
    if lmi < margin and reach < gamma:
        return None
    return (f"the residual adds {lmi:.3g} to the LMIs (margin {margin:.3g}) and {reach:.3g} to "
            f"sdot (gamma {gamma:g})")
