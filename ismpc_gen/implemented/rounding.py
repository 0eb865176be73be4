"""Step 2' of :mod:`ismpc_gen.implemented`: the rounding of the step in the precision it is
rendered in, as bounded disturbances of the sampled recursion (Higham's ``gamma_k``, the
render-time constants in double, ``S_u^-1``'s residual evaluated exactly)."""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from .. import prove
from .ellipsoid import _abs_sup, _lin_sup, _norm, set_extent

#: Unit roundoff of each precision the generated step is rendered in (round to nearest).
ROUNDING_PRECISIONS = {"single": 2.0 ** -24, "double": 2.0 ** -53}


@dataclass(frozen=True, eq=False)
class RoundingData:
    """Step 2' (module docstring): the record-derived magnitudes of the rounding bounds.

    With ``R`` a proved bound of ``||s_k||`` and ``dt`` the sample time (:meth:`at`):
    ``||ds|| <= || ds_a + gamma_k R ||`` (the computed ``s``), ``||eu_k|| <= max_i || ua + dt
    ub_i || + dt (sw sigma_hat + ds_gain ||ds||)`` (the applied input) and ``||eI_k|| <= max_i
    || ia + gamma_k R + dt ib_i ||`` (the integral term, per step)."""

    precision: str
    unit: float              # u
    chain: int               # k: roundings per term, constants included
    gamma_k: float           # k u / (1 - k u)
    delta: float
    ua: np.ndarray           # (m,) gamma_k sup |u| on the set
    ub: np.ndarray           # (L, m) gamma_k (sup |K_i| |xbar| + |D_i|)
    sw: float                # (gamma + a_max) (gamma_k || |X| || + ||X - S_u^-1||)
    ds_gain: float           # (gamma + a_max) ||S_u^-1|| / delta
    ds_a: np.ndarray         # (m,) gamma_k (sup |S| |xbar - xbar0| + sup |S (xbar - xbar0)|)
    ia: np.ndarray           # (m,) gamma_k sup |S (xbar - xbar0)|
    ib: np.ndarray           # (L, m) gamma_k (sup |M_i| |xbar| + |c_i|) + render-time error

    def at(self, dt: float, R: float) -> tuple[float, float, float]:
        """``(eu, eI, ds)``: the bounds of ``||eu_k||``, ``||eI_k||`` and ``||ds||``."""
        up = 1.0 + 1e-12                       # the float evaluation of these sums, outward
        ds = float(np.linalg.norm(self.ds_a + self.gamma_k * R)) * up
        sig = min(1.0, (R + ds) / (R + ds + self.delta))
        eu = (float(np.max(np.linalg.norm(self.ua + dt * self.ub, axis=1)))
              + dt * (self.sw * sig + self.ds_gain * ds)) * up
        eI = float(np.max(np.linalg.norm(self.ia + self.gamma_k * R + dt * self.ib,
                                         axis=1))) * up
        return eu, eI, ds


def _gamma(k: int, unit: float) -> float:
    if k * unit >= 0.5:
        raise ValueError(f"{k} roundings of unit roundoff {unit:g} are too many to bound")
    return k * unit / (1.0 - k * unit)


def _inverse_residual(Su: np.ndarray, X: np.ndarray) -> float:
    """``||S_u X - I||_F`` evaluated exactly (rationals), rounded up."""
    from fractions import Fraction

    m = Su.shape[0]
    a = [[Fraction(float(v)) for v in row] for row in Su]
    x = [[Fraction(float(v)) for v in row] for row in X]
    sq = Fraction(0)
    for i in range(m):
        for j in range(m):
            e = sum((a[i][t] * x[t][j] for t in range(m)), Fraction(0)) - (1 if i == j else 0)
            sq += e * e
    return math.sqrt(float(sq) * (1.0 + 1e-15)) * (1.0 + 1e-15)


def rounding_data(data: dict, precision: str, P: np.ndarray, c: float, a_max: float,
                  Su_inv_norm: float) -> RoundingData:
    """Step 2': the magnitudes of the rounding bounds of the step rendered in ``precision``."""
    from .. import reference

    if precision not in ROUNDING_PRECISIONS:
        raise ValueError(f"unknown precision {precision!r} (single or double)")
    unit = ROUNDING_PRECISIONS[precision]
    rp = prove.palm_from_record(data)
    n, N = rp.n, rp.N
    m = N - n
    gains = data["gains"]
    S = np.asarray(gains["S"], float)
    gamma, delta = float(gains["gamma"]), float(gains["delta"])
    chain = max(N + 2 * m + 14, reference.chain_length(n, m))
    gk = _gamma(chain, unit)
    gd = _gamma(N + 1, ROUNDING_PRECISIONS["double"])       # the render-time dot products
    ext = np.asarray(set_extent(P, c)) * (1.0 + 1e-9)
    ua = gk * ext[n:]
    aS = np.abs(S)
    ub, ib = [], []
    for i, sl in enumerate(data["slabs"]):
        A = np.asarray(sl["A"], float).reshape(n, n)
        B = np.asarray(sl["B"], float).reshape(n, m)
        C = np.asarray(sl["C"], float).reshape(n)
        K = np.asarray(gains["K"][i], float).reshape(m, N)
        D = np.asarray(gains["D"][i], float).reshape(m)
        ub.append(gk * (_abs_sup(K, P, c) + np.abs(D)))
        rows = np.vstack([np.hstack([A, B]), K])
        Md = reference.matmul(S, rows)                      # as reference.constants
        cd = reference.matvec(S, np.concatenate([C, D]))
        Mr = gd * (aS @ np.abs(rows))
        cr = gd * (aS @ np.abs(np.concatenate([C, D])))
        ib.append(gk * (_abs_sup(Md, P, c) + np.abs(cd)) + _abs_sup(Mr, P, c) + cr)
    S2 = _lin_sup(S, P, 4.0 * c)                  # xbar - xbar0 in {V <= 4 c}
    aS2 = _abs_sup(S, P, 4.0 * c)
    X = reference.inverse(S[:, n:])
    dX = Su_inv_norm * (1.0 + 1e-9) * _inverse_residual(S[:, n:], X)
    g_a = gamma + a_max
    return RoundingData(
        precision=precision, unit=unit, chain=chain, gamma_k=gk, delta=delta, ua=ua,
        ub=np.asarray(ub), sw=g_a * (gk * _norm(np.abs(X)) + dX),
        ds_gain=g_a * Su_inv_norm * (1.0 + 1e-9) / delta, ds_a=gk * (aS2 + S2), ia=gk * S2,
        ib=np.asarray(ib))
