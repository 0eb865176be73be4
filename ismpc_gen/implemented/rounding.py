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

    With ``R`` a proved bound of ``||s_k||``, ``dt`` the sample time and the switching pair
    ``(gamma, delta)`` the bounds are taken for (:meth:`at`; the search evaluates many pairs on
    one record, so they are arguments, never the record's): ``||ds|| <= || ds_a + gamma_k R ||``
    (the computed ``s``), ``||eu_k|| <= max_i || ua + dt ub_i || + dt (gamma + a_max) (sw
    sigma_hat + ||S_u^-1|| ||ds|| / delta)`` (the applied input) and ``||eI_k|| <= max_i || ia +
    gamma_k R + dt ib_i ||`` (the integral term, per step)."""

    precision: str
    unit: float              # u
    chain: int               # k: roundings per term, constants included
    gamma_k: float           # k u / (1 - k u)
    a_max: float             # the switching magnitude's sup on the set
    ua: np.ndarray           # (m,) gamma_k sup |u| on the set
    ub: np.ndarray           # (L, m) gamma_k (sup |K_i| |xbar| + |D_i|)
    sw: float                # gamma_k || |X| || + ||X - S_u^-1|| (per unit gamma + a_max)
    su_inv: float            # ||S_u^-1||, rounded up
    ds_a: np.ndarray         # (m,) gamma_k (sup |S| |xbar - xbar0| + sup |S (xbar - xbar0)|)
    ia: np.ndarray           # (m,) gamma_k sup |S (xbar - xbar0)|
    ib: np.ndarray           # (L, m) gamma_k (sup |M_i| |xbar| + |c_i|) + render-time error

    def at(self, dt: float, R: float, gamma: float,
           delta: float) -> tuple[float, float, float]:
        """``(eu, eI, ds)``: the bounds of ``||eu_k||``, ``||eI_k||`` and ``||ds||`` of the
        step with the switching pair ``(gamma, delta)``."""
        up = 1.0 + 1e-12                       # the float evaluation of these sums, outward
        ds = float(np.linalg.norm(self.ds_a + self.gamma_k * R)) * up
        sig = min(1.0, (R + ds) / (R + ds + delta))
        g_a = gamma + self.a_max
        eu = (float(np.max(np.linalg.norm(self.ua + dt * self.ub, axis=1)))
              + dt * g_a * (self.sw * sig + self.su_inv * ds / delta)) * up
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
    from .loopdata import input_hold, integrand_correction  # loopdata imports this module

    if precision not in ROUNDING_PRECISIONS:
        raise ValueError(f"unknown precision {precision!r} (single or double)")
    unit = ROUNDING_PRECISIONS[precision]
    rp = prove.palm_from_record(data)
    n, N = rp.n, rp.N
    m = N - n
    gains = data["gains"]
    S = np.asarray(gains["S"], float)
    chain = max(N + 2 * m + 14, reference.chain_length(n, m))
    gk = _gamma(chain, unit)
    gd = _gamma(N + 1, ROUNDING_PRECISIONS["double"])       # the render-time dot products
    ext = np.asarray(set_extent(P, c)) * (1.0 + 1e-9)
    ua = gk * ext[n:]
    aS = np.abs(S)
    ub, ib = [], []
    dM_all, dc_all = integrand_correction(gains, len(data["slabs"]), n, N)
    H_all = input_hold(gains, len(data["slabs"]), m)
    ud = ROUNDING_PRECISIONS["double"]
    for i, sl in enumerate(data["slabs"]):
        A = np.asarray(sl["A"], float).reshape(n, n)
        B = np.asarray(sl["B"], float).reshape(n, m)
        C = np.asarray(sl["C"], float).reshape(n)
        K = np.asarray(gains["K"][i], float).reshape(m, N)
        D = np.asarray(gains["D"][i], float).reshape(m)
        Ks, Ds = reference.step_gains(H_all[i], K, D)     # the step's gains, as rendered
        ub.append(gk * (_abs_sup(Ks, P, c) + np.abs(Ds)))
        rows = np.vstack([np.hstack([A, B]), K])
        Md = reference.matmul(S, rows) + dM_all[i]          # as reference.constants
        cd = reference.matvec(S, np.concatenate([C, D])) + dc_all[i]
        # the dot products, then the one addition of dM_i / dc_i (relative u of the sum)
        Mr = gd * (aS @ np.abs(rows)) * (1.0 + ud) + ud * np.abs(Md)
        cr = gd * (aS @ np.abs(np.concatenate([C, D]))) * (1.0 + ud) + ud * np.abs(cd)
        ib.append(gk * (_abs_sup(Md, P, c) + np.abs(cd)) + _abs_sup(Mr, P, c) + cr)
    S2 = _lin_sup(S, P, 4.0 * c)                  # xbar - xbar0 in {V <= 4 c}
    aS2 = _abs_sup(S, P, 4.0 * c)
    X = reference.inverse(S[:, n:])
    dX = Su_inv_norm * (1.0 + 1e-9) * _inverse_residual(S[:, n:], X)
    return RoundingData(
        precision=precision, unit=unit, chain=chain, gamma_k=gk, a_max=float(a_max), ua=ua,
        ub=np.asarray(ub), sw=gk * _norm(np.abs(X)) + dX,
        su_inv=Su_inv_norm * (1.0 + 1e-9), ds_a=gk * (aS2 + S2), ia=gk * S2,
        ib=np.asarray(ib))
