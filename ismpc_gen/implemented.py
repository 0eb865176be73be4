"""A certificate of the loop as the generated code implements it (design.json
``certificate.implemented``).

Theorem 2 (with the box-inscribed level set of the invariant-set extension) certifies the *ideal*
sliding motion, ``s == 0``. The generated controller differs from it in two ways, and this module
proves a level set of the same ``V = xbar^T P xbar`` for the loop it really closes:

- ``sgn(s)`` is smoothed to ``s / (||s|| + delta)``;
- ``u`` is integrated by forward Euler at ``dt``: at ``t_k`` the step reads ``x_k``, computes
  ``udot_k`` from ``xbar_k = [x_k; u_k]`` and ``u_{k+1} = u_k + dt udot_k``, and the plant runs
  with ``u_{k+1}`` held until ``t_{k+1}`` (zero-order hold, as ``simulate --sampled`` and a
  firmware loop that applies the step's output at once).

Rounding of the step in the precision it is rendered in (single by default: the firmware
build) is covered as bounded disturbances of the sampled recursion (step 2'); what is not
covered is listed there and in the record.

The argument (paper form, ``S = R2^T P``; ``T = diag(h)`` the box scaling, ``xbar_z = T^-1 xbar``)
-------------------------------------------------------------------------------------------------
1. **Decrease of the sliding motion, with a number.** The proof of Theorem 2 bounds ``Vdot`` of
   the sliding motion (eq. ``eqslm``) on slab ``i`` by ``[xbar_z; 1]^T N_i [xbar_z; 1]``
   (``xbar_z^T N_i xbar_z`` on the origin slab), ``N_i`` the Schur complement of the block's
   auxiliary rows. ``mu_i`` (:func:`decay_rate`) is the largest number with
   ``N_i + mu_i diag(P_z, 0) <= 0``, so ``Vdot_slide(xbar) <= -mu_i V(xbar)`` on the slab inside
   the box (checked against the plant's sliding motion in ``tests/test_implemented.py``).
2. **A bound on s** (Theorem 1's reaching argument with the smoothed sign). With
   ``a(xbar) = alpha_i + upsilon_i ||xbar|| >= ||S_x e_i(xbar)||`` and ``a_max`` its sup over the
   certified set, ``d||s||/dt <= (a delta - gamma ||s||) / (||s|| + delta)``; from ``s(0) = 0``,
   ``||s|| <= s_max = delta a_max / gamma`` (the continuous-time limit, exact arithmetic).
   Sampled at ``dt`` (the step's rectangle rule ``I += dt (M_i xbar_k + c_i)`` and its law
   ``u_k+1 = u_k + dt (K_i xbar_k + D_i - (gamma + a_k) S_u^-1 sgn_delta(s_k))``), exactly
   ``s_{k+1} = s_k - dt (gamma + a_k) sgn_delta(s_k) + dt w_k`` with
   ``dt w_k = S_x [x_{k+1} - x_k - dt (A_i x_k + B_i u_k + C_i)]``. Slab ``i``'s PALM over the
   held input (variation of constants, ``Phi = e^{A_i dt}``, ``Gamma = int_0^dt e^{A_i t} dt``):
   ``w_k = S_x e_i(xbar_k) + L_i xbar_k + l_i + S_x (Gamma/dt - I) e_i(xbar_k)
   - Q_i (gamma + a_k) sgn_delta(s_k) + S_x r_k / dt`` with the **exact** one-sample linear map
   ``L_i = S_x [(Phi - I - dt A_i) R1^T + (Gamma - dt I) B_i R2^T] / dt + S_x Gamma B_i K_i``,
   ``l_i = S_x (Gamma - dt I) C_i / dt + S_x Gamma B_i D_i``, ``Q_i = S_x Gamma B_i S_u^-1``
   (:func:`s_step`), and the **bounded** rest: ``||S_x e_i(xbar_k)|| <= a_k`` (what the switching
   gain dominates); ``||E^T e_i(xbar_k)|| <= eps_f ||xbar_k|| + eps_g`` (the stored PALM-error
   bounds); ``||sgn_delta(s_k)|| <= sigma``; and ``r_k = int_0^dt e^{A_i (dt - t)} (e_i(x(t),
   u_k+1) - e_i(xbar_k)) dt``, ``||r_k|| <= e^{||A_i|| dt} dt^2 (Le_x sup||xdot|| / 2 + Le_u
   ||udot||)`` with the PALM error's own Lipschitz constants near the slab (``Le_x``, ``Le_u``,
   as in step 3'), not ``f``'s. So ``||w_k - S_x e_i(xbar_k)|| <= d_i`` (:class:`SampleS`, at
   ``v = sqrt(c)``); the older bound ``d_i = ||S_x|| sup ||f(x(t), u_k+1) - f(x_k, u_k)||`` (via
   ``L_x``, ``L_u``) is kept and the smaller is used (each is sound), ``d = max_i d_i``. Then
   ``||s_k|| <= max(delta (a_max + d)/(gamma - d), (sqrt(dt (gamma + a_max)) -
   sqrt(delta))_+^2 + dt (a_max + d))`` at every sample (needs ``d < gamma``; the second term is
   the overshoot past 0 when ``dt (gamma + a) > delta``). ``_s_bound`` iterates it with the
   bound ``sigma = ||s||/(||s|| + delta)`` of the switching term (each pass assumes only what the
   previous one proved). **The switching step through the plant kept exact:** the term
   ``-Q_i (gamma + a_k) sgn_delta(s_k)`` of ``w_k`` (the input's jump moves the plant within
   the sample, and s sees it) is proportional to gamma; instead of a disturbance it may be kept
   in the recursion as ``s_{k+1} = s_k - dt (gamma + a_k) (I + Q_i) sgn_delta(s_k) + dt w'_k``
   with ``||(I - tau (I + Q_i)) s|| <= (|1 - tau b_i| + tau kappa_i) ||s||``
   (:func:`switching_gain`; exact for one input), and the invariant bound of ``||s||`` is the
   least ``R`` the worst case of this map keeps (:func:`_invariant_s`); per slab the option
   with the smaller ``R`` is used. The kernel ``||S_x e^{A_i tau}||`` of ``r_k`` is bounded on a
   grid (:func:`kernel_sup`) rather than by ``||S_x|| e^{||A_i|| dt}``, and the state part of
   the PALM error's change within the sample also by ``sum_j cols_j sup |f_j|`` with
   ``cols_j = sup ||(df/dx - A_i)[:, j]||`` near the slab (:meth:`Enclosure.error_columns`): a
   state the error does not depend on weighs nothing, however fast it moves.
2'. **Rounding** (:class:`RoundingData`, ``precision`` single ``u = 2^-24`` or double
   ``u = 2^-53``, round to nearest). Every output of the step is a sum of terms, each through at
   most ``k = max(N + 2m + 14, reference.chain_length(n, m))`` roundings in any evaluation order
   (FMA contraction and ``x/y = x (1/y)`` included), counting the rounding of every printed
   constant to the precision (relative ``u``; ``dt``, ``gamma + alpha_i`` once more for its
   render-time double sum), so it errs by at most ``gamma_k = k u/(1 - k u)`` times the sum of
   the terms' magnitudes (Higham, Lemma 3.1); ``M_i``, ``c_i`` are computed at render time in
   double (``+ gamma_{N+1}^double |S| |[Abar_i; K_i]|``, ``|S| |[C_i; D_i]|``) and ``S_u^-1``
   by an inversion whose residual ``S_u X - I`` is evaluated exactly (rationals). Let ``s_k``
   be the exact ``S (xbar_k - xbar0) - I_k`` of the stored state; with the magnitudes on the
   certified set (``xbar_k``, ``xbar0`` in ``{V <= c}``, ``||s_k|| <= s_bar``, sups of
   ``sum_j |a_j||xbar_j|`` over the ellipsoid):
   - the computed ``s`` errs by ``||ds|| <= gamma_k || |S| |xbar - xbar0| + |I| ||``;
   - the applied input ``u_k+1 = u_k + dt udot(xbar_k, s_k) + eu_k`` with ``||eu_k|| <= eu =
     gamma_k || |u| + dt (|K_i| |xbar| + |D_i|) || + dt (gamma + a_max) [(gamma_k || |X| || +
     ||X - S_u^-1||) sigma_hat + ||S_u^-1|| ||ds|| / delta]`` (``1/delta`` is the Lipschitz
     constant of ``sgn_delta``);
   - the integral term ``I_k+1 = I_k + dt (M_i xbar_k + c_i) + eI_k``, ``||eI_k|| <= eI``.
   In the s recursion ``dt w_k`` gains ``S_u eu_k - eI_k`` (``d += (||S_u|| eu + eI)/dt``) and,
   through the plant, ``eu_k`` wherever ``udot`` enters (``||udot|| += eu/dt``); in step 3'
   ``z_k+1`` gains ``Pi Gamma B_i eu_k + R2 S_u^-1 eI_k`` (``z`` does not depend on ``u``), and
   between samples ``xbar(t)`` moves by ``||R2 eu_k||_P`` more. The continuous-time limit
   (``dt = 0``) is exact arithmetic (the per-step rounding does not vanish with ``dt``). **Not
   covered:** the conversion of the sensor value (``x_k`` is the plant's state exactly), the
   slab lookup when ``theta^T xbar`` is within rounding of a breakpoint (the slab's bounds are
   used as if ``xbar`` were on it), subnormal or flushed-to-zero intermediate results, and the
   hold time (exactly ``dt``).
3. **The state, continuous time (``dt = 0``).** ``z = xbar - R2 S_u^-1 s`` obeys
   ``zdot = F_i(xbar)``, ``F_i`` the sliding-motion field of slab ``i``. With ``W = V(z)``,
   ``v = sqrt(V(xbar))`` and ``S F_i(xbar) = M_i xbar + c_i`` (the step's integrand):
   ``Wdot <= -mu_i v^2 + 2 s_t (G_i v + g_i)`` (:class:`SlabRates`), so ``Wdot < 0`` once
   ``v > v*``; ``c_ult = (v* + rho)^2``, ``c_impl = (sqrt(c) - rho)^2`` with
   ``rho = ||P^1/2 R2 S_u^-1|| s_t``.
3'. **The state, sampled at dt > 0** (:func:`sampled_bounds`). The step's integral is the
   rectangle rule, so exactly ``z_{k+1} = z_k + Pi (x_{k+1} - x_k) + dt R2 S_u^-1 S (Abar_cl,i
   xbar_k + Cbar_i)`` (``Pi = R1 - R2 S_u^-1 S_x``). Variation of constants on slab ``i``'s PALM
   over the held input gives ``z_{k+1} = Psi_i(xbar_k) - R2 S_u^-1 s_k + eps_k`` with
   ``Psi_i(xbar) = Phi_i xbar + phi_i + Pi Gamma_i e_i(xbar)``: the one-sample linear map
   ``Phi_i`` (``e^{A_i dt}``, ``Gamma_i = int_0^dt e^{A_i t} dt``, the Euler update of u) is
   exact, and ``eps_k`` holds only what is not: the change of the PALM error within the sample
   (``||e_i(x(t), u_k+1) - e_i(xbar_k)|| <= Le_x ||x(t) - x_k|| + Le_u ||u_k+1 - u_k||``, the
   sups of ``||df/dx - A_i||`` and ``||df/du - B_i||`` near the slab) and the switching term
   through the held input, ``||eps_k||_P <= dt^2 (eps1 v + eps0)``.
   - ``V(Psi_i(xbar)) <= (1 - dt mu_d,i) V(xbar)`` on the slab for every admissible ``e_i``:
     the S-procedure of the slab's Theorem 2 block with its stored multipliers times ``dt``
     (:func:`discrete_decay`, eigenvalues only).
   - ``W_{k+1} - W_k = V(Psi) - V(xbar_k) - 2 s_k^T S_u^-T R2^T P (Psi - xbar_k) + 2 (Psi -
     R2 S_u^-1 s_k)^T P eps_k + V(eps_k)`` exactly, so ``(W_{k+1} - W_k)/dt <= -qa v^2 + qb v +
     qc`` (:class:`SampledRate`); when ``v <= v*``, ``sqrt(W_{k+1}) <= edge``.
   - Between samples ``||xbar(t) - xbar_k||_P <= dt (w1 v + w0)`` (:class:`_Motion`), so
     ``v <= vmax = (sqrt(c) - dt w0)/(1 + dt w1)`` keeps ``xbar(t)`` in ``{V <= c}``; or, by
     the held input (:func:`_held_room`), ``xbar(t) = [x(t); u_k+1]`` is within ``dt
     box_reach`` of ``[x_k; u_k+1] = z_k + R2 S_u^-1 s~_k + dt R2 (K_i xbar_k + D_i)``, where
     the input's jump and the boundary layer's offset combine into ``s~_k = s_k - dt (gamma +
     a_k) sgn_delta(s_k)``, no larger than the bound of ``s``; the larger room is used. The
     same kernel and per-variable bounds as in step 2 bound ``eps_k``, and per slab the one
     with the smaller edge is kept.
   ``c_ult = max edge^2`` and ``c_impl = (vmax - rho)^2``. ``tests/test_implemented.py`` checks
   the one-sample inequality on the true plant with the generated step.
4. **Conclusion.** If ``c_ult < c_impl``, every start with ``V(xbar(0)) <= c_impl`` (and the step's
   ``init``, so ``s(0) = 0``) keeps ``W <= c_impl``, hence ``V(xbar(t)) <= c`` and ``xbar(t)``
   in X x U for all t (between samples too), and ``z`` enters ``{W <= c_ult}``: practical, not
   asymptotic, stability (the boundary layer of the smoothed sign).

Every sup of ``f`` and its Jacobian (``f_max``, ``|f_j|``, ``L_x = sup ||df/dx||``,
``L_u = sup ||df/du||``, ``Le_x``, ``Le_u``) is needed only on ``{V <= c}`` (the states between
samples stay there, and it is convex), so it is enclosed on a grid of that set's bounding box in
outward-rounded arb arithmetic (:mod:`ismpc_gen.prove`'s tape); every other number is a norm or
an eigenvalue of stored matrices. :func:`checks` recomputes everything from the record (the
dynamics text, the matrices, the LMI blocks) and compares it with what the record claims.
"""

from __future__ import annotations

import functools
import itertools
import math
from dataclasses import dataclass

import numpy as np
from scipy.linalg import expm

from . import certify, prove
from .certify import LmiCheck

#: What the certificate covers, word for word in design.json, report.md and the headers.
LOOP = ("the generated step: sgn(s) smoothed to s/(||s|| + delta), u by forward Euler, the "
        "plant input held between samples (zero-order hold)")
#: The record's text when the precision is not known (no certificate could be derived).
ROUNDING = ("rounding is not covered: neither of the step's single- or double-precision "
            "operations nor of its precomputed constants (M_i = S [A_i B_i; K_i], c_i, S_u^-1)")
#: Unit roundoff of each precision the generated step is rendered in (round to nearest).
ROUNDING_PRECISIONS = {"single": 2.0 ** -24, "double": 2.0 ** -53}
#: What the rounding claim does not cover, word for word in the summary.
NOT_COVERED = ("not covered: the conversion of the sensor value to that precision, the slab "
               "lookup when theta^T xbar is within rounding of a breakpoint, subnormal or "
               "flushed-to-zero intermediate results, the continuous-time limit (exact "
               "arithmetic)")
#: Sub-boxes of the grid on which f and its Jacobian are enclosed.
GRID_BOXES = 4096


@dataclass(frozen=True, eq=False)
class Enclosure:
    """Upper bounds over a box (X x U, or the certified set's bounding box): ``sup ||f||``,
    ``sup ||df/dx||_F``, ``sup ||df/du||_F`` and ``sup |f_j|``.

    Per grid box it keeps the box (``lo``, ``hi``, shape ``(boxes, N)``) and outward float
    bounds of every Jacobian entry (``jlo``, ``jhi``, shape ``(boxes, n, N)``), from which
    :meth:`error_lipschitz` bounds the Jacobian of one slab's PALM error near that slab.
    """

    f_max: float
    L_x: float
    L_u: float
    boxes: int
    f_abs: np.ndarray        # per row of f, sup |f_j|
    lo: np.ndarray
    hi: np.ndarray
    jlo: np.ndarray
    jhi: np.ndarray

    def error_lipschitz(self, n: int, A: np.ndarray, B: np.ndarray, Q: np.ndarray, f: float,
                        pad: float) -> tuple[float, float]:
        """``(sup ||df/dx - A||_F, sup ||df/du - B||_F)`` over the grid boxes that meet the slab
        widened to ``|Q xbar + f| <= 1 + pad``: outward in floats."""
        lx, lu, _ = self.error_columns(n, A, B, Q, f, pad)
        return lx, lu

    def error_columns(self, n: int, A: np.ndarray, B: np.ndarray, Q: np.ndarray, f: float,
                      pad: float) -> tuple[float, float, np.ndarray]:
        """:meth:`error_lipschitz` and, per state ``j``, ``sup ||(df/dx - A)[:, j]||`` over the
        same boxes (so ``||e(x + y, u) - e(x, u)|| <= sum_j cols_j |y_j|`` on a segment there)."""
        return _near_query(*_slab_profile(self, n, _Key(A), _Key(B), _Key(Q),
                                          float(f)), n, pad)


def _near_query(lo_s, hi_s, lx_box, lu_box, col_box, n: int,
                pad: float) -> tuple[float, float, np.ndarray]:
    """The maxima of :meth:`Enclosure.error_columns` over the boxes near the slab."""
    pad = 1.0 + pad
    slack = 1e-12 * (1.0 + np.abs(lo_s) + np.abs(hi_s))
    near = (hi_s + slack >= -pad) & (lo_s - slack <= pad)
    cols = (np.max(col_box[near], axis=0) if np.any(near) else np.zeros(n))
    return (float(np.max(lx_box[near], initial=0.0)),
            float(np.max(lu_box[near], initial=0.0)), cols)


class _Key:
    """An array as an lru_cache key (by value: its bytes and shape)."""

    __slots__ = ("a", "h")

    def __init__(self, a: np.ndarray):
        self.a = np.ascontiguousarray(np.asarray(a, float))
        self.h = hash((self.a.shape, self.a.tobytes()))

    def __hash__(self) -> int:
        return self.h

    def __eq__(self, other) -> bool:
        return (isinstance(other, _Key) and self.a.shape == other.a.shape
                and self.a.tobytes() == other.a.tobytes())


@functools.lru_cache(maxsize=1024)
def _slab_profile(enc: Enclosure, n: int, A: _Key, B: _Key, Q: _Key, f: float):
    """Per grid box: the range of ``Q xbar + f`` and the outward sups of ``||df/dx - A||_F``
    and ``||df/du - B||_F`` (what :meth:`Enclosure.error_lipschitz` maximises over the boxes
    near the slab; it depends on the sample time only through ``pad``)."""
    Qv = Q.a.reshape(-1)
    lo_s = enc.lo @ np.where(Qv > 0, Qv, 0.0) + enc.hi @ np.where(Qv < 0, Qv, 0.0) + f
    hi_s = enc.hi @ np.where(Qv > 0, Qv, 0.0) + enc.lo @ np.where(Qv < 0, Qv, 0.0) + f
    ref = np.hstack([A.a.reshape(n, n), B.a.reshape(n, -1)])
    dev = np.maximum(np.abs(enc.jlo - ref), np.abs(enc.jhi - ref))
    dev = dev * (1.0 + 1e-15) + 1e-300               # the float subtraction, outward
    up = 1.0 + 1e-14
    lx = np.sqrt(np.sum(dev[:, :, :n] ** 2, axis=(1, 2))) * up
    lu = np.sqrt(np.sum(dev[:, :, n:] ** 2, axis=(1, 2))) * up
    cols = np.sqrt(np.sum(dev[:, :, :n] ** 2, axis=1)) * up          # (boxes, n)
    for a in (lo_s, hi_s, lx, lu, cols):
        a.setflags(write=False)
    return lo_s, hi_s, lx, lu, cols


def enclose(rp: prove.RecordPalm, boxes: int = GRID_BOXES, lower=None, upper=None) -> Enclosure:
    """Enclose ``f`` and its Jacobian on a grid of ``[lower, upper]`` (default: the box X x U),
    kept per grid box."""
    n, N = rp.n, rp.N
    lower = rp.lower if lower is None else lower
    upper = rp.upper if upper is None else upper
    per = max(1, int(math.floor(boxes ** (1.0 / N) + 1e-9)))
    exprs = list(rp.f) + [e for row in rp.jacobian for e in row]
    tape = prove._Tape(exprs, rp.symbols)
    edges = [np.linspace(lower[k], upper[k], per + 1) for k in range(N)]
    f_max = lx = lu = 0.0
    f_abs = np.zeros(n)
    los, his, jlos, jhis = [], [], [], []
    for idx in itertools.product(range(per), repeat=N):
        bl = [float(edges[k][j]) for k, j in enumerate(idx)]
        bh = [float(edges[k][j + 1]) for k, j in enumerate(idx)]
        vals = tape([prove._ball(a, b) for a, b in zip(bl, bh)])
        fv, jv = vals[:n], vals[n:]
        jx = [jv[r * N + c] for r in range(n) for c in range(n)]
        ju = [jv[r * N + c] for r in range(n) for c in range(n, N)]
        f_max = max(f_max, prove._hi(prove._norm_up(fv)))
        f_abs = np.maximum(f_abs, [prove._hi(prove._mag(v)) for v in fv])
        lx = max(lx, prove._hi(prove._norm_up(jx)))
        lu = max(lu, prove._hi(prove._norm_up(ju)))
        los.append(bl)
        his.append(bh)
        jlos.append([prove._lo(v) for v in jv])
        jhis.append([prove._hi(v) for v in jv])
    return Enclosure(f_max, lx, lu, len(los), f_abs, np.asarray(los), np.asarray(his),
                     np.asarray(jlos).reshape(-1, n, N), np.asarray(jhis).reshape(-1, n, N))


def _norm(M) -> float:
    M = np.atleast_2d(np.asarray(M, float))
    return float(np.linalg.norm(M, 2)) if M.size else 0.0


def decay_rate(block: np.ndarray, Pz: np.ndarray, origin: bool, r: int) -> float:
    """The largest ``nu`` with ``Vdot <= -nu V`` on the slab, from its Theorem 2 block.

    The proof of Theorem 2 bounds ``Vdot`` of the sliding motion by ``[xbar_z; 1]^T N [xbar_z; 1]``
    (just ``xbar_z^T N xbar_z`` on the origin slab), ``N`` the Schur complement of the block's
    auxiliary rows (the two error channels and the ``R2`` row). ``nu`` is the largest number with
    ``N + nu diag(P_z, 0) <= 0``: ``1 / lambda_max((-N)^-1 diag(P_z, 0))``. Returns 0 (no
    certified decrease) when the block or ``N`` is not negative definite.
    """
    M = np.asarray(block, float)
    Nn = Pz.shape[0]
    keep = list(range(Nn)) if origin else list(range(Nn)) + [Nn + 2 * r]
    rest = [j for j in range(M.shape[0]) if j not in keep]
    Mkk = M[np.ix_(keep, keep)]
    if rest:
        Mke = M[np.ix_(keep, rest)]
        Mee = M[np.ix_(rest, rest)]
        if np.max(np.linalg.eigvalsh(0.5 * (Mee + Mee.T))) >= 0.0:
            return 0.0
        Mkk = Mkk - Mke @ np.linalg.solve(Mee, Mke.T)
    Ns = 0.5 * (Mkk + Mkk.T)
    if np.max(np.linalg.eigvalsh(Ns)) >= 0.0:
        return 0.0
    Dm = np.zeros_like(Ns)
    Dm[:Nn, :Nn] = Pz
    top = float(np.max(np.real(np.linalg.eigvals(np.linalg.solve(-Ns, Dm)))))
    return 1.0 / top if top > 0.0 else math.inf


@dataclass(frozen=True)
class SlabRates:
    """Per slab, the coefficients of the bounds (``v = sqrt(V(xbar))`` on the slab, in the set).

    ``Vdot_slide <= -mu v^2``; ``||S_u^-T (M_i xbar + c_i)|| <= G v + g``;
    ``||f(xbar)|| <= f1 v + f0``; ``||K_i xbar + D_i|| <= k1 v + k0``;
    ``||P^1/2 F_i(xbar)|| <= p1 v + p0`` (``F_i`` the sliding-motion field).
    """

    mu: float
    G: float
    g: float
    f1: float
    f0: float
    k1: float
    k0: float
    p1: float
    p0: float


@dataclass(frozen=True, eq=False)
class _SlabModel:
    """One slab's stored PALM, gains, partition row and Theorem 2 multipliers (physical)."""

    A: np.ndarray
    B: np.ndarray
    C: np.ndarray
    K: np.ndarray
    D: np.ndarray
    Q: np.ndarray
    f: float
    origin: bool
    ef: float
    eg: float
    eta: tuple[float, ...]        # (eta0,) on the origin slab, else (eta1, eta2, eta3)


@dataclass(frozen=True, eq=False)
class _Sampled:
    """What the sampled-data argument needs beyond :class:`LoopData`'s norms."""

    h: np.ndarray
    Pz: np.ndarray
    Pi: np.ndarray            # R1 - R2 S_u^-1 S_x
    E: np.ndarray             # the uncertain rows' selector (n, r)
    Ph: np.ndarray
    Pih: np.ndarray
    S: np.ndarray
    Su_inv: np.ndarray
    R2P: np.ndarray           # R2^T P (= S in the paper form)
    p_inv: float
    models: tuple[_SlabModel, ...]
    enc: Enclosure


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
    from . import reference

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
    ext = np.asarray(_half_widths(P, c)) * (1.0 + 1e-9)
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


@dataclass(frozen=True, eq=False)
class LoopData:
    """The numbers the argument uses, all from the record (see the module docstring)."""

    paper_form: bool
    c: float                 # the ideal-loop level (certificate.invariant_set.level)
    P: np.ndarray
    P_max: float             # lambda_max(P)
    gamma: float
    delta: float
    slabs: tuple[SlabRates, ...]
    a_max: float             # sup of the switching magnitude alpha_i + upsilon_i ||xbar||
    Su_inv: float            # ||S_u^-1||
    f_max: float
    L_x: float
    L_u: float
    Sx_norm: float
    e_norm: float            # ||P^1/2 R2 S_u^-1||
    r1_norm: float           # ||P^1/2 R1||
    sampled: _Sampled        # the matrices of the sampled-data argument (dt > 0)
    Su_norm: float = 0.0     # ||S_u||
    r2_norm: float = 0.0     # ||P^1/2 R2||
    rounding: RoundingData | None = None     # step 2' (None: exact arithmetic)

    @property
    def mu(self) -> tuple[float, ...]:
        return tuple(r.mu for r in self.slabs)


def _sqrt_p(P: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    w, V = np.linalg.eigh(P)
    if np.min(w) <= 0.0:
        raise ValueError("P is not positive definite")
    return V @ np.diag(np.sqrt(w)) @ V.T, V @ np.diag(1.0 / np.sqrt(w)) @ V.T


def loop_data(data: dict, enc: Enclosure | None = None,
              precision: str | None = "single") -> LoopData:
    """Collect :class:`LoopData` from a design.json tree (KeyError/ValueError if malformed).

    ``precision``: the rounding of the step covered (step 2'; ``None``: exact arithmetic)."""
    rp = prove.palm_from_record(data)
    n, N = rp.n, rp.N
    cert = data["certificate"]
    t2 = cert["theorem2"]
    inv = cert["invariant_set"]
    if inv is None:
        raise ValueError("the design has no certified set (certificate.invariant_set)")
    h = np.asarray(cert["scaling"], float)
    P = np.asarray(t2["P"], float)
    c = float(inv["level"])
    if enc is None:          # every bound is needed only on {V <= c}: its bounding box
        reach = np.array(_half_widths(P, c)) * (1.0 + 1e-9)
        enc = enclose(rp, lower=np.maximum(rp.lower, -reach), upper=np.minimum(rp.upper, reach))
    gains = data["gains"]
    S = np.asarray(gains["S"], float)
    Sx, Su = S[:, :n], S[:, n:]
    Su_inv = np.linalg.inv(Su)
    gamma, delta = float(gains["gamma"]), float(gains["delta"])
    rows = t2.get("rows")
    E = certify._selector(n, rows)
    slabs = [{"A": s["A"], "B": s["B"], "C": s["C"], "Q": s["Q"], "f": s["f"],
              "contains_origin": bool(s["contains_origin"]),
              "K": gains["K"][i], "D": gains["D"][i]} for i, s in enumerate(data["slabs"])]
    blocks = certify.theorem2_blocks(h, n, slabs, P, S, t2["eta0"], t2["eta"], list(t2["eps"]),
                                     form=str(t2.get("form", "paper")), rows=rows,
                                     young=certify.young_weight(t2))
    Pz = P * np.outer(h, h)
    r_aux = n if rows is None else len(rows)
    mu_of = {b.slab: decay_rate(b.matrix, Pz, b.label == "theorem2.origin", r_aux)
             for b in blocks if b.label in ("theorem2.origin", "theorem2.slab")}
    Ph, Pih = _sqrt_p(P)
    p_inv = _norm(Pih)                                   # ||xbar|| <= p_inv v
    reach = np.maximum(np.abs(rp.lower), np.abs(rp.upper))
    r = min(float(np.linalg.norm(reach)), p_inv * math.sqrt(c))     # sup ||xbar|| on the set
    alpha = [float(v) for v in gains["alpha"]]
    ups = [float(v) for v in gains["upsilon_coeff"]]
    a_max = max(a + u * r for a, u in zip(alpha, ups))
    R1 = np.eye(N)[:, :n]
    R2 = np.eye(N)[:, n:]
    Pi = R1 - R2 @ Su_inv @ Sx
    models = tuple(_SlabModel(
        A=np.asarray(s["A"], float).reshape(n, n), B=np.asarray(s["B"], float).reshape(n, N - n),
        C=np.asarray(s["C"], float).reshape(n), K=np.asarray(s["K"], float).reshape(N - n, N),
        D=np.asarray(s["D"], float).reshape(N - n), Q=np.asarray(s["Q"], float).reshape(-1),
        f=float(s["f"]), origin=s["contains_origin"], ef=float(t2["eps"][i][0]),
        eg=0.0 if s["contains_origin"] else float(t2["eps"][i][1]),
        eta=(float(t2["eta0"]),) if s["contains_origin"] else tuple(float(v) for v in
                                                                     t2["eta"][i]))
        for i, s in enumerate(slabs))
    rates = []
    for i, m in enumerate(models):
        Abar = np.hstack([m.A, m.B])
        Acl = R1 @ Abar + R2 @ m.K
        Cbar = np.concatenate([m.C, m.D])
        rates.append(SlabRates(
            mu=float(mu_of[i]),
            G=_norm(Su_inv.T @ S @ Acl @ Pih), g=float(np.linalg.norm(Su_inv.T @ S @ Cbar)),
            f1=_norm(Abar @ Pih) + m.ef * p_inv, f0=float(np.linalg.norm(m.C)) + m.eg,
            k1=_norm(m.K @ Pih), k0=float(np.linalg.norm(m.D)),
            p1=_norm(Ph @ Acl @ Pih) + _norm(Ph @ Pi @ E) * m.ef * p_inv,
            p0=float(np.linalg.norm(Ph @ Cbar)) + _norm(Ph @ Pi @ E) * m.eg))
    sampled = _Sampled(h=h, Pz=Pz, Pi=Pi, E=E, Ph=Ph, Pih=Pih, S=S, Su_inv=Su_inv,
                       R2P=R2.T @ P, p_inv=p_inv, models=models, enc=enc)
    rounding = None if precision is None else rounding_data(data, precision, P, c,
                                                            float(a_max), _norm(Su_inv))
    return LoopData(
        paper_form=str(t2.get("form", "paper")) == "paper", c=c, P=P,
        P_max=float(np.max(np.linalg.eigvalsh(P))), gamma=gamma, delta=delta,
        slabs=tuple(rates), a_max=float(a_max), Su_inv=_norm(Su_inv), f_max=enc.f_max,
        L_x=enc.L_x, L_u=enc.L_u, Sx_norm=_norm(Sx),
        e_norm=_norm(Ph @ R2 @ Su_inv), r1_norm=_norm(Ph @ R1), sampled=sampled,
        Su_norm=_norm(Su), r2_norm=_norm(Ph @ R2), rounding=rounding)


@dataclass(frozen=True)
class LoopLevel:
    """The implemented-loop certificate at one sample time (0 = continuous-time update)."""

    dt: float
    s_max: float        # sup ||s_k|| at the samples (the continuous limit: sup ||s(t)||)
    rho: float          # sup ||R2 S_u^-1 s||_P
    level: float        # c_impl: starts with V <= level are certified (0 when none)
    ultimate: float     # c_ult: W enters {W <= ultimate}
    holds: bool
    reason: str


def _fail(dt: float, why: str) -> LoopLevel:
    return LoopLevel(dt, math.inf, math.inf, 0.0, math.inf, False, why)


@dataclass(frozen=True)
class _Motion:
    """Per slab, bounds over one sample: ``||xbar(t) - xbar_k||_P <= dt (w1 v + w0)`` and
    ``||f(x(t), u_k+1) - f(x_k, u_k)|| <= dt (x1 v + x0)``."""

    w1: float
    w0: float
    x1: float
    x0: float
    fx1: float          # ||xdot(t)|| <= fx1 v + fx0 within the sample
    fx0: float


def _motion(k: LoopData, r: SlabRates, dt: float, sigma: float, eu: float = 0.0) -> _Motion:
    """``eu``: the bound of the rounding error of the applied input (step 2'), which moves the
    held input by ``eu`` more (``||udot|| += eu/dt``)."""
    extra = eu / dt if dt > 0.0 else 0.0
    k0 = r.k0 + (k.gamma + k.a_max) * k.Su_inv * sigma + extra   # ||udot|| <= k1 v + k0
    grow = math.exp(k.L_x * dt)                              # Gronwall over one sample
    fx1 = grow * (r.f1 + k.L_u * dt * r.k1)                  # ||xdot(t)|| <= fx1 v + fx0
    fx0 = grow * (r.f0 + k.L_u * dt * k0)
    x1 = k.L_x * fx1 + k.L_u * r.k1
    x0 = k.L_x * fx0 + k.L_u * k0
    # xbar' = F_i(xbar_k) + R1 (f(x(t), u_k+1) - f(xbar_k)) + R2 S_u^-1 (S_x e_i - (gamma + a) sgn)
    w1 = r.p1 + k.r1_norm * dt * x1
    w0 = (r.p0 + k.r1_norm * dt * x0 + k.e_norm * (k.a_max + (k.gamma + k.a_max) * sigma)
          + k.r2_norm * extra)
    return _Motion(w1, w0, x1, x0, fx1, fx0)


#: Grid of the kernel sup (:func:`kernel_sup`): at least this many steps, each with
#: ``||A|| h <= KERNEL_STEP`` (at most ``KERNEL_MAX`` steps).
KERNEL_MIN, KERNEL_STEP, KERNEL_MAX = 8, 0.05, 512


def kernel_sup(M: np.ndarray, A: np.ndarray, dt: float) -> float:
    """An upper bound of ``sup_{0 <= tau <= dt} ||M e^{A tau}||`` (spectral norm).

    On the grid ``tau_j = j h`` the norm is evaluated; between grid points ``e^{A tau} =
    e^{A tau_j} e^{A (tau - tau_j)}`` and ``||e^{A t}|| <= e^{||A|| t}``, so the grid maximum
    times ``e^{||A|| h}`` bounds the sup (a factor ``1 + 1e-12`` covers the float evaluation).
    Never above ``||M|| e^{||A|| dt}``, the bound it replaces; much below it for stiff or
    oscillatory ``A``, whose norm overstates how far ``e^{A tau}`` moves."""
    nA = _norm(A)
    crude = _norm(M) * math.exp(nA * dt)
    if dt <= 0.0 or nA * dt <= KERNEL_STEP:
        return crude
    steps = int(min(KERNEL_MAX, max(KERNEL_MIN, math.ceil(nA * dt / KERNEL_STEP))))
    h = dt / steps
    step = expm(A * h)
    E = np.eye(A.shape[0])
    top = _norm(M)
    for _ in range(steps):
        E = E @ step
        top = max(top, _norm(M @ E))
    return min(crude, top * math.exp(nA * h) * (1.0 + 1e-12))


def _zoh2(A: np.ndarray, dt: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """``(e^{A dt}, Gamma, int_0^dt Gamma(t) dt)`` from one block exponential, so that
    ``Gamma - dt I = A G2`` and ``e^{A dt} - I - dt A = A^2 G2`` carry no cancellation."""
    n = A.shape[0]
    M = np.zeros((3 * n, 3 * n))
    M[:n, :n] = A
    M[:n, n:2 * n] = np.eye(n)
    M[n:2 * n, 2 * n:] = np.eye(n)
    X = expm(M * dt)
    return X[:n, :n], X[:n, n:2 * n], X[:n, 2 * n:]


def _omega(k: LoopData, dt: float, sigma: float, eu: float) -> float:
    """``||udot - K_i xbar - D_i||``: the switching term and the input's rounding (step 2')."""
    return (k.gamma + k.a_max) * k.Su_inv * sigma + (eu / dt if dt > 0.0 else 0.0)


@functools.lru_cache(maxsize=1024)
def _model_profile(enc: Enclosure, m: _SlabModel, n: int):
    """:func:`_slab_profile` of one stored slab model (cached on the model object)."""
    return _slab_profile(enc, n, _Key(m.A), _Key(m.B), _Key(m.Q), float(m.f))


def _near_columns(k: LoopData, m: _SlabModel, dt: float,
                  omega: float) -> tuple[float, float, np.ndarray]:
    """``(Le_x, Le_u)`` of slab ``m``'s PALM error near the slab, widened by how far ``theta^T
    xbar`` moves within one sample."""
    sd = k.sampled
    n = sd.E.shape[0]
    vc = math.sqrt(k.c)
    nu_max = max(r.k1 * vc + r.k0 for r in k.slabs) + omega       # ||u_k+1 - u_k|| / dt
    pad = dt * (float(np.abs(m.Q[:n]) @ sd.enc.f_abs) + float(np.linalg.norm(m.Q[n:])) * nu_max)
    lo_s, hi_s, lx_box, lu_box, col_box = _model_profile(sd.enc, m, n)
    return _near_query(lo_s, hi_s, lx_box, lu_box, col_box, n, pad)


@dataclass(frozen=True, eq=False)
class SampleS:
    """Slab ``i``, one sample (module docstring, step 2): ``w_k - S_x e_i(xbar_k) = L xbar_k + l
    + Em E^T e_i(xbar_k) - Q (gamma + a_k) sgn_delta(s_k) + QB eu_k / dt + S_x r_k / dt``
    (``eu_k`` the input's rounding, step 2'; the integral's, ``(S_u eu_k - eI_k)/dt``, is
    added by ``_s_bound`` for every slab), and the bounds ``||L xbar + l|| <= lin1 v + lin0``,
    ``||Em E^T e|| <= err1 v + err0``, ``||Q (gamma + a) sgn + QB eu/dt|| <= sw``,
    ``||S_x r_k|| / dt <= rem1 v + rem0`` (``v = sqrt(V(xbar_k))``)."""

    L: np.ndarray
    l: np.ndarray
    Em: np.ndarray
    Q: np.ndarray
    QB: np.ndarray
    lin1: float
    lin0: float
    err1: float
    err0: float
    sw: float
    rem1: float
    rem0: float
    sw_switch: float = 0.0      # the part of ``sw`` from ``Q (gamma + a) sgn``

    def bound(self, v: float) -> float:
        """The bound of ``||w_k - S_x e_i(xbar_k)||`` without the integral's rounding."""
        return ((self.lin1 + self.err1 + self.rem1) * v + self.lin0 + self.err0 + self.sw
                + self.rem0)


def _s_map(k: LoopData, i: int, dt: float) -> tuple:
    """Slab ``i``'s exact one-sample map of ``s`` at ``dt`` and its norms (cached: it depends on
    neither ``sigma``, ``gamma``, ``delta`` nor the rounding)."""
    return _s_map_of(k.sampled, i, float(dt))


@functools.lru_cache(maxsize=4096)
def _s_map_of(sd: _Sampled, i: int, dt: float) -> tuple:
    m = sd.models[i]
    n = m.A.shape[0]
    Sx = sd.S[:, :n]
    _, Gam, G2 = _zoh2(m.A, dt)
    GmI = m.A @ G2                          # Gamma - dt I
    PmI = m.A @ GmI                         # e^{A dt} - I - dt A
    GB = Gam @ m.B
    L = np.hstack([Sx @ PmI, Sx @ GmI @ m.B]) / dt + Sx @ GB @ m.K
    lv = Sx @ GmI @ m.C / dt + Sx @ GB @ m.D
    Em = Sx @ GmI @ sd.E / dt
    QB = Sx @ GB
    Q = QB @ sd.Su_inv
    norms = (_norm(L @ sd.Pih), float(np.linalg.norm(lv)), _norm(Em), _norm(Q), _norm(QB),
             kernel_sup(Sx, m.A, dt) * dt)
    for a in (L, lv, Em, Q, QB):
        a.setflags(write=False)                 # shared through the cache
    return L, lv, Em, Q, QB, norms


def s_step(k: LoopData, i: int, dt: float, sigma: float, eu: float = 0.0) -> SampleS:
    """Slab ``i``'s exact one-sample map of ``s`` and the bounds of the rest (:class:`SampleS`):
    ``||sgn_delta(s_k)|| <= sigma``, ``||eu_k|| <= eu``."""
    sd = k.sampled
    m, r = sd.models[i], k.slabs[i]
    L, lv, Em, Q, QB, (lin1, lin0, nE, nQ, nQB, rem) = _s_map(k, i, float(dt))
    omega = _omega(k, dt, sigma, eu)
    mo = _motion(k, r, dt, sigma, eu)
    rem1, rem0 = _within(k, rem, _near_columns(k, m, dt, omega), mo, r.k1, r.k0 + omega)
    return SampleS(
        L=L, l=lv, Em=Em, Q=Q, QB=QB, lin1=lin1, lin0=lin0,
        err1=nE * m.ef * sd.p_inv, err0=nE * m.eg,
        sw=nQ * (k.gamma + k.a_max) * sigma + nQB * (eu / dt),
        sw_switch=nQ * (k.gamma + k.a_max) * sigma,
        rem1=rem1, rem0=rem0)


def _within(k: LoopData, scale: float, near: tuple[float, float, np.ndarray], mo: _Motion,
            k1: float, k0: float) -> tuple[float, float]:
    """``scale (sup||e(x(t), u_k+1) - e(x_k, u_k+1)|| / t / 2 + Le_u ||udot||)`` as
    ``(c1, c0)`` of ``c1 v + c0``: the change of the PALM error within one sample, with
    ``near = (Le_x, Le_u, cols)`` of :meth:`Enclosure.error_columns`. The state part is
    bounded either by ``Le_x ||xdot||`` with ``||xdot(t)|| <= fx1 v + fx0`` (:class:`_Motion`)
    or by ``sum_j cols_j sup |f_j|`` (``xbar(t)`` stays in ``{V <= c}``, where each ``|f_j|``
    is enclosed: a variable the error does not depend on, or that moves slowly, weighs
    nothing or little); the one smaller at ``v = sqrt(c)`` is used (each holds for every v)."""
    vc = math.sqrt(k.c)
    return min(_within_options(k, scale, near, mo, k1, k0), key=lambda c: c[0] * vc + c[1])


def _within_options(k: LoopData, scale: float, near: tuple[float, float, np.ndarray],
                    mo: _Motion, k1: float, k0: float) -> tuple[tuple[float, float], ...]:
    """Both bounds of :func:`_within`, ``(by the rate, by the per-variable sups)``."""
    Lex, Leu, cols = near
    by_rate = (scale * (0.5 * Lex * mo.fx1 + Leu * k1), scale * (0.5 * Lex * mo.fx0 + Leu * k0))
    per_var = float(np.dot(cols, k.sampled.enc.f_abs))
    return by_rate, (scale * Leu * k1, scale * (0.5 * per_var + Leu * k0))


@dataclass(frozen=True)
class SBound:
    """``_s_bound``'s result: ``||s_k|| <= s_bar`` at every sample, ``||sgn_delta(s_k)|| <=
    sigma``, the sampling error ``d`` of s (``rounding`` of it from the integral and the input),
    the rounding bounds (step 2') ``eu``, ``eI``, ``ds`` (0 in exact arithmetic), and per slab
    whether the switching step through the plant is kept exact (``through``: the gain matrix
    ``I + Q_i``, :func:`switching_gain`) or bounded as a disturbance."""

    s_bar: float
    sigma: float
    d: float = 0.0
    rounding: float = 0.0
    eu: float = 0.0
    eI: float = 0.0
    ds: float = 0.0
    through: tuple[bool, ...] = ()


def switching_gain(k: LoopData, i: int, dt: float) -> tuple[float, float]:
    """``(b, kappa)`` of slab ``i``'s switching gain ``M_i = I + Q_i`` at ``dt``: ``b`` the least
    eigenvalue of its symmetric part, ``kappa = sqrt(||M_i||^2 - b^2)``, so that
    ``||(I - tau M_i) s|| <= |1 - tau b| ||s|| + tau kappa ||s||`` for every ``tau >= 0``
    (``kappa = 0`` and the bound is exact for one input)."""
    return _gain_of(k.sampled, i, float(dt))


@functools.lru_cache(maxsize=4096)
def _gain_of(sd: _Sampled, i: int, dt: float) -> tuple[float, float]:
    Q = _s_map_of(sd, i, dt)[3]
    M = np.eye(Q.shape[0]) + Q
    b = float(np.min(np.linalg.eigvalsh(0.5 * (M + M.T))))
    top = _norm(M)
    return b, math.sqrt(max(0.0, top * top - b * b))


def _s_disturbance(k: LoopData, dt: float, sigma: float, eu: float,
                   eI: float) -> tuple[tuple[tuple[float, float, float, float], ...], float]:
    """Per slab, the sound options ``(b, d, kappa_term, exact)`` of the recursion
    ``s_k+1 = s_k - dt (gamma + a_k) M sgn_delta(s_k) + dt w'_k`` with ``||w'_k - S_x e_i|| <= d``:

    - ``M = I`` (``b = 1``), ``d`` the smaller of the exact-map bound (:func:`s_step`) and the
      Lipschitz one (the switching step through the plant is in ``d``);
    - ``M = I + Q_i`` (:func:`switching_gain`), ``d`` the exact-map bound without the switching
      term ``Q_i (gamma + a_k) sgn_delta`` plus ``kappa (gamma + a_max) sigma``.

    ``share`` is the part of every ``d`` from the integral's and the input's rounding."""
    vc = math.sqrt(k.c)
    share = (k.Su_norm * eu + eI) / dt
    out = []
    for i, r in enumerate(k.slabs):
        mo = _motion(k, r, dt, sigma, eu)
        old = k.Sx_norm * dt * (mo.x1 * vc + mo.x0)
        st = s_step(k, i, dt, sigma, eu)
        new = st.bound(vc)
        b, kappa = switching_gain(k, i, float(dt))
        plain = (1.0, min(old, new) + share, False)
        through = (b, new - st.sw_switch + kappa * (k.gamma + k.a_max) * sigma + share, True)
        out.append((plain, through))
    return tuple(out), share


def _overshoot(g: float, delta: float) -> float:
    """``-min_r (r - g r/(r + delta))`` over ``r >= 0``: how far ``s - g s/(||s|| + delta)`` may
    pass 0 (0 when ``g <= delta``)."""
    return max(0.0, math.sqrt(g) - math.sqrt(delta)) ** 2


def _invariant_s(k: LoopData, dt: float, b: float, d: float) -> float:
    """The least ``R`` with ``[0, R]`` invariant under ``r -> |r - dt (gamma + a) b r/(r +
    delta)| + dt (a + d)`` for every ``a`` in ``[0, a_max]`` (``inf`` when none): the map is
    convex in ``r``, so its sup on ``[0, R]`` is at ``R`` or at the overshoot past 0, and the
    fixed-point condition ``(gamma + a) b R/(R + delta) >= a + d`` is a ratio of affine
    functions of ``a``, extreme at an end."""
    if b <= 0.0:
        return math.inf
    worst = 0.0
    for a in (0.0, k.a_max):
        den = (k.gamma + a) * b - a - d
        if den <= 0.0:
            return math.inf
        worst = max(worst, k.delta * (a + d) / den)
    over = _overshoot(dt * (k.gamma + k.a_max) * b, k.delta)
    return max(worst, over + dt * (k.a_max + d))


def _s_passes(k: LoopData, dt: float, R: float) -> SBound | str:
    """The recursion of step 2 under ``||s_k|| <= R`` (``inf``: no assumption, exact
    arithmetic); each pass assumes only what the previous one proved. Per slab the option of
    :func:`_s_disturbance` with the smaller invariant bound is used (each is sound)."""
    rd = k.rounding if math.isfinite(R) else None
    eu = eI = ds = 0.0
    if rd is not None:
        eu, eI, ds = rd.at(dt, R)
    sigma = R / (R + k.delta) if math.isfinite(R) else 1.0
    s_bar = R
    d = share = 0.0
    through: tuple[bool, ...] = ()
    for p in range(4):                  # each pass is sound; sigma shrinks with s_bar
        opts, share = _s_disturbance(k, dt, sigma, eu, eI)
        s_new, d, picks = 0.0, 0.0, []
        for plain, exact in opts:
            best = min((plain, exact), key=lambda o: _invariant_s(k, dt, o[0], o[1]))
            got = _invariant_s(k, dt, best[0], best[1])
            if not math.isfinite(got):
                extra = f", of which rounding {share:.3g}" if rd is not None else ""
                return (f"the sampling error of s ({plain[1]:.3g}{extra}) reaches gamma "
                        f"({k.gamma:g})")
            s_new, d = max(s_new, got), max(d, best[1])
            picks.append(best[2])
        if p == 0 and s_new > s_bar:
            return (f"the bound of s with rounding ({s_new:.3g}) exceeds the bound it "
                    f"assumes ({s_bar:.3g})")
        s_bar = min(s_bar, s_new)
        through = tuple(picks)
        sigma = min(sigma, s_bar / (s_bar + k.delta))
        if rd is not None:
            eu, eI, ds = rd.at(dt, s_bar)
    return SBound(s_bar, sigma, d, share, eu, eI, ds, through)


#: The bounds of ``||s_k||`` the rounding pass assumes, as multiples of the exact-arithmetic
#: bound (plus ``delta``), tried in turn: each is sound, the first the pass proves is used.
ROUNDING_ASSUMPTIONS = (2.0, 4.0, 16.0)


def _s_bound(k: LoopData, dt: float) -> SBound | str:
    """The bound of ``||s_k||`` at the samples and of ``||sgn_delta(s_k)||`` (step 2, 2')."""
    if dt == 0.0:
        s_bar = k.delta * k.a_max / k.gamma
        return SBound(s_bar, s_bar / (s_bar + k.delta))
    exact = _s_passes(k, dt, math.inf)
    if isinstance(exact, str) or k.rounding is None:
        return exact
    # the rounding bounds need a bound of ||s_k||: assume a multiple of the exact-arithmetic
    # one, and the first pass proves it (or the next, larger, assumption is tried)
    got: SBound | str = ""
    for grow in ROUNDING_ASSUMPTIONS:
        got = _s_passes(k, dt, grow * exact.s_bar + k.delta)
        if not isinstance(got, str):
            return got
    return got


def at_sample_time(k: LoopData, dt: float) -> LoopLevel:
    """The certificate of the loop sampled at ``dt`` (``dt = 0``: continuous Euler limit).

    ``dt = 0`` uses the continuous-time argument (step 3); ``dt > 0`` the sampled-data one
    (step 3'), which keeps the one-sample linear map of every slab exact.
    """
    if dt == 0.0:
        why = _unusable(k)
        return _fail(dt, why) if why else _continuous_level(k, dt)
    return _sampled_level(dt, _sampled(k, dt))


def _unusable(k: LoopData) -> str:
    """Why no implemented-loop argument applies at all ('' when one may)."""
    if min(k.mu) <= 0.0:
        return "Theorem 2 has no decrease margin on some slab"
    if k.gamma <= 0.0 or k.delta <= 0.0:
        return "gamma and delta must be positive"
    return ""


def _sampled(k: LoopData, dt: float) -> SampledBounds | str:
    """:func:`sampled_bounds` after the checks every argument needs."""
    return _unusable(k) or sampled_bounds(k, dt)


def _zoh(A: np.ndarray, dt: float) -> tuple[np.ndarray, np.ndarray]:
    """``(e^{A dt}, int_0^dt e^{A t} dt)`` from one block exponential."""
    n = A.shape[0]
    M = np.zeros((2 * n, 2 * n))
    M[:n, :n] = A
    M[:n, n:] = np.eye(n)
    X = expm(M * dt)
    return X[:n, :n], X[:n, n:]


@dataclass(frozen=True, eq=False)
class _Step:
    """Slab ``i`` over one sample: ``z_{k+1} = Phi xbar_k + phi + PiG e(xbar_k) - R2 S_u^-1 s_k
    + eps_k`` (``PiG = Pi Gamma``, ``PiGB = Pi Gamma B``; ``nA = ||A_i||``)."""

    Phi: np.ndarray
    phi: np.ndarray
    PiG: np.ndarray
    PiGB: np.ndarray
    nA: float


def _step(sd: _Sampled, m: _SlabModel, dt: float) -> _Step:
    n, N = m.A.shape[0], sd.Pz.shape[0]
    eA, Gam = _zoh(m.A, dt)
    R1T, R2T = np.eye(N)[:n], np.eye(N)[n:]
    Mx = np.hstack([eA, np.zeros((n, N - n))]) + Gam @ m.B @ (R2T + dt * m.K)
    phx = Gam @ (m.B @ (dt * m.D) + m.C)
    Acl = R1T.T @ np.hstack([m.A, m.B]) + R2T.T @ m.K
    corr = R2T.T @ sd.Su_inv @ sd.S                    # R2 S_u^-1 S: the integral term
    Phi = np.eye(N) + sd.Pi @ (Mx - R1T) + dt * corr @ Acl
    phi = sd.Pi @ phx + dt * corr @ np.concatenate([m.C, m.D])
    return _Step(Phi, phi, sd.Pi @ Gam, sd.Pi @ Gam @ m.B, _norm(m.A))


def discrete_decay(sd: _Sampled, m: _SlabModel, st: _Step, dt: float) -> float:
    """The largest ``nu`` with ``V(Phi xbar + phi + PiG e) <= (1 - nu dt) V(xbar)`` on the slab.

    The S-procedure of the slab's Theorem 2 block with its stored multipliers times ``dt``
    (the same constraints: ``||e_1|| <= eps_f ||xbar||``, ``||e_2|| <= eps_g``, the slab), on
    ``[xbar_z; e_1; e_2; 1]`` (``[xbar_z; e]`` on the origin slab); 0 if none.
    """
    h = sd.h
    n, N = m.A.shape[0], h.size
    E = sd.E
    r = E.shape[1]
    T, Ti = np.diag(h), np.diag(1.0 / h)
    Pz = 0.5 * (sd.Pz + sd.Pz.T)
    T2 = np.diag(h ** 2)
    Ur2 = np.diag((E.T @ h[:n]) ** 2)
    Lx = Ti @ st.Phi @ T
    Le = Ti @ st.PiG @ np.diag(h[:n]) @ E
    if m.origin:
        if float(np.linalg.norm(st.phi)) > 0.0:
            return 0.0
        L = np.hstack([Lx, Le])
        D = L.T @ Pz @ L
        D[:N, :N] -= Pz
        (e0,) = m.eta
        D[:N, :N] += dt * e0 * m.ef ** 2 * T2
        D[N:, N:] -= dt * e0 * Ur2
        return decay_rate(D / dt, Pz, True, r)
    L = np.hstack([Lx, Le, Le, (Ti @ st.phi).reshape(-1, 1)])
    D = L.T @ Pz @ L
    D[:N, :N] -= Pz
    e1, e2, e3 = m.eta
    q = (m.Q.reshape(1, -1) @ T).reshape(-1)
    one = N + 2 * r
    D[:N, :N] += dt * (e1 * m.ef ** 2 * T2 - e3 * np.outer(q, q))
    D[N:N + r, N:N + r] -= dt * e1 * Ur2
    D[N + r:one, N + r:one] -= dt * e2 * Ur2
    D[:N, one] -= dt * e3 * q * m.f
    D[one, :N] -= dt * e3 * q * m.f
    D[one, one] += dt * (e2 * m.eg ** 2 - e3 * (m.f ** 2 - 1.0))
    return decay_rate(D / dt, Pz, False, r)


@dataclass(frozen=True)
class SampledRate:
    """Slab ``i`` at one sample time: ``(W_{k+1} - W_k) / dt <= -qa v^2 + qb v + qc`` for
    ``x_bar_k`` on the slab with ``v = sqrt(V(xbar_k)) <= vmax`` and ``||s_k|| <= s_bar``
    (``mu_d`` the sampled decay of the linear part, :func:`discrete_decay`); ``edge`` bounds
    ``sqrt(W_{k+1})`` when ``v <= vstar``."""

    mu_d: float
    qa: float
    qb: float
    qc: float
    vstar: float
    edge: float


@dataclass(frozen=True)
class SampledBounds:
    """Step 3' at one sample time: the s bound, the room and every slab's rate."""

    s_bar: float
    sigma: float
    rho: float
    vmax: float          # sqrt(V(xbar_k)) <= vmax keeps xbar(t) in {V <= c} between samples
    rates: tuple[SampledRate, ...]
    s: SBound | None = None     # step 2 and 2': the sampling and rounding numbers of s


@functools.lru_cache(maxsize=256)
def box_reach(sd: _Sampled) -> float:
    """``sup ||P^1/2 R1 y||`` over ``|y_j| <= sup |f_j|`` (the enclosed sup of each row of f on
    ``{V <= c}``): how far ``xdot`` may move ``xbar`` in P-norm per unit time. A convex function
    on a box peaks at a vertex (all of them for ``n <= 12``, else ``|| |P^1/2 R1| f_abs ||``)."""
    n = sd.E.shape[0]
    M = sd.Ph[:, :n]
    f_abs = np.asarray(sd.enc.f_abs, float) * (1.0 + 1e-12)
    if n > 12:
        return float(np.linalg.norm(np.abs(M) @ f_abs)) * (1.0 + 1e-12)
    signs = np.array(list(itertools.product((-1.0, 1.0), repeat=n)))
    return float(np.max(np.linalg.norm((signs * f_abs) @ M.T, axis=1))) * (1.0 + 1e-12)


def _held_room(k: LoopData, dt: float, sb: SBound, motions) -> float:
    """The largest ``y`` with ``sqrt(W_k) <= y`` keeping ``xbar(t)`` in ``{V <= c}`` over the
    sample, by the held input (step 3', "between samples"; ``-inf`` when none).

    Over ``(t_k, t_k+1]`` the plant sees ``u_k+1``, so ``xbar(t) = xbar_k^+ + R1 (x(t) - x_k)``
    with ``xbar_k^+ = [x_k; u_k+1] = z_k + R2 S_u^-1 s~_k + dt R2 (K_i xbar_k + D_i) + R2 eu_k``
    and ``s~_k = s_k - dt (gamma + a_k) sgn_delta(s_k)``: the input's jump and the boundary
    layer's offset combine into ``s~``, whose norm is at most ``max(R - dt gamma R/(R + delta),
    overshoot)`` on ``||s_k|| <= R`` (the map is convex in ``||s||``). While ``xbar(t)`` is in
    ``{V <= c}``, ``||x(t) - x_k|| <= dt (fx1 v + fx0)`` (:class:`_Motion`) and ``<= dt f_max``,
    so the first exit time cannot come before ``t_k+1`` when
    ``y + ||s~||_e + dt (k1 v + k0 + ||R2 eu||_P) + min(||P^1/2 R1|| dt (fx1 v + fx0),
    dt sup{||P^1/2 R1 y|| : |y_j| <= sup |f_j|}) <= sqrt(c)`` with ``v <= y + rho``
    (:func:`box_reach`)."""
    sd = k.sampled
    R, g = sb.s_bar, dt * k.gamma
    s_tilde = max(R - g * R / (R + k.delta), _overshoot(dt * (k.gamma + k.a_max), k.delta), 0.0)
    rho, rho_t = k.e_norm * R, k.e_norm * s_tilde
    vc = math.sqrt(k.c)
    n, N = sd.E.shape[0], sd.Pz.shape[0]
    R2 = np.eye(N)[:, n:]
    room = math.inf
    for m, mo in zip(sd.models, motions):
        k1, k0 = _norm(sd.Ph @ R2 @ m.K @ sd.Pih), float(np.linalg.norm(sd.Ph @ R2 @ m.D))
        fixed = vc - rho_t - dt * (k1 * rho + k0) - k.r2_norm * sb.eu
        # the within-sample motion bound, affine (fx) or constant (f_max) in v = y + rho
        by_rate = (fixed - k.r1_norm * dt * (mo.fx1 * rho + mo.fx0)) / (
            1.0 + dt * k1 + k.r1_norm * dt * mo.fx1)
        by_sup = (fixed - dt * box_reach(sd)) / (1.0 + dt * k1)
        room = min(room, max(by_rate, by_sup))
    return min(room, vc - rho)


@functools.lru_cache(maxsize=4096)
def _pi_kernel(sd: _Sampled, m: _SlabModel, dt: float) -> float:
    """``sup_tau ||P^1/2 Pi e^{A_i tau}||`` over one sample (:func:`kernel_sup`): the weight of
    the within-sample PALM error change in ``z``."""
    return kernel_sup(sd.Ph @ sd.Pi, m.A, dt)


@functools.lru_cache(maxsize=4096)
def _step_decay(sd: _Sampled, m: _SlabModel, dt: float) -> tuple[_Step, float]:
    """:func:`_step` and :func:`discrete_decay` of one slab at ``dt`` (neither depends on gamma,
    delta or the rounding: cached for the switching search)."""
    st = _step(sd, m, dt)
    return st, discrete_decay(sd, m, st, dt)


def sampled_bounds(k: LoopData, dt: float) -> SampledBounds | str:
    """The numbers of the sampled-data argument at ``dt > 0`` (a reason string if it fails)."""
    got = _s_bound(k, dt)
    if isinstance(got, str):
        return got
    s_bar, sigma, eu, eI = got.s_bar, got.sigma, got.eu, got.eI
    sd = k.sampled
    rho = k.e_norm * s_bar
    vc = math.sqrt(k.c)
    # ||S_u^-1 (gamma + a) sgn(s)|| and the input's rounding (step 2')
    omega = _omega(k, dt, sigma, eu)
    motions = [_motion(k, r, dt, sigma, eu) for r in k.slabs]
    vmax = max(min((vc - dt * mo.w0) / (1.0 + dt * mo.w1) for mo in motions),
               rho + _held_room(k, dt, got, motions))
    if vmax <= rho:
        return "the motion within one sample leaves no room in the ideal-loop set"
    Su_T = sd.Su_inv.T @ sd.R2P
    rates = []
    for r, m, mo in zip(k.slabs, sd.models, motions):
        st, mu_d = _step_decay(sd, m, float(dt))
        if mu_d <= 0.0:
            return (f"the sampled loop loses the decrease of V at this sample time "
                    f"(continuous rate {r.mu:.3g})")
        # ||eps_k||_P <= dt^2 (eps1 v + eps0): the PALM error's change within the sample and
        # the switching term's effect through the held input (with the input's rounding in
        # omega, step 2'), and the integral's rounding R2 S_u^-1 eI_k; of the two bounds of
        # the first (_within_options, each sound) the one with the smaller edge is kept
        e_rest = _norm(sd.Ph @ st.PiGB) / dt * omega + k.e_norm * eI / (dt * dt)
        PiGE = st.PiG @ sd.E
        dI = st.Phi - np.eye(st.Phi.shape[0])
        # ||Psi - xbar||_P <= dt (psi1 v + psi0); ||S_u^-T R2^T P (Psi - xbar)|| <= dt (G v + g)
        psi1 = (_norm(sd.Ph @ dI @ sd.Pih) + _norm(sd.Ph @ PiGE) * m.ef * sd.p_inv) / dt
        psi0 = (float(np.linalg.norm(sd.Ph @ st.phi)) + _norm(sd.Ph @ PiGE) * m.eg) / dt
        G = (_norm(Su_T @ dI @ sd.Pih) + _norm(Su_T @ PiGE) * m.ef * sd.p_inv) / dt
        g = (float(np.linalg.norm(Su_T @ st.phi)) + _norm(Su_T @ PiGE) * m.eg) / dt
        a1, b1 = 1.0 + dt * psi1, dt * psi0 + rho
        best: SampledRate | None = None
        for eps1, e0 in _within_options(k, _pi_kernel(sd, m, dt),
                                        _near_columns(k, m, dt, omega), mo, r.k1, r.k0 + omega):
            eps0 = e0 + e_rest
            A2, B2 = 2.0 * a1 + dt * dt * eps1, 2.0 * b1 + dt * dt * eps0
            qa = mu_d - dt * A2 * eps1
            if qa <= 0.0:
                continue
            qb = 2.0 * s_bar * G + dt * (A2 * eps0 + B2 * eps1)
            qc = 2.0 * s_bar * g + dt * B2 * eps0
            vstar = (qb + math.sqrt(qb * qb + 4.0 * qa * qc)) / (2.0 * qa)
            rate = SampledRate(mu_d, qa, qb, qc, vstar,
                               a1 * vstar + b1 + dt * dt * (eps1 * vstar + eps0))
            if best is None or rate.edge < best.edge:
                best = rate
        if best is None:
            return (f"the within-sample error outgrows the sampled decrease of V "
                    f"(rate {mu_d:.3g}) at this sample time")
        rates.append(best)
    return SampledBounds(s_bar, sigma, rho, vmax, tuple(rates), got)


def _sampled_level(dt: float, b: SampledBounds | str) -> LoopLevel:
    """The sampled-data argument's level (module docstring, step 3') from its numbers."""
    if isinstance(b, str):
        return _fail(dt, b)
    ultimate = max(r.edge for r in b.rates) ** 2
    room = b.vmax - b.rho
    level = room * room
    if level <= ultimate:
        why = (f"the perturbation is too large: the ultimate level {ultimate:.3g} is not below "
               f"the implemented-loop level {level:.3g}")
        return LoopLevel(dt, b.s_bar, b.rho, 0.0, ultimate, False, why)
    return LoopLevel(dt, b.s_bar, b.rho, level, ultimate, True, "")


def _continuous_level(k: LoopData, dt: float) -> LoopLevel:
    """The continuous-time argument (module docstring, step 3): the Euler limit ``dt = 0``."""
    got = _s_bound(k, 0.0)
    if isinstance(got, str):
        return _fail(dt, got)
    s_bar = got.s_bar
    rho = k.e_norm * s_bar
    # Wdot <= -mu v^2 + 2 s_bar (G v + g) on the slab: negative once v > vstar
    edge = max((s_bar * r.G + math.sqrt((s_bar * r.G) ** 2 + 2.0 * r.mu * s_bar * r.g)) / r.mu
               for r in k.slabs)
    ultimate = (edge + rho) ** 2
    room = math.sqrt(k.c) - rho
    level = room * room if room > 0.0 else 0.0
    if level <= ultimate:
        why = (f"the perturbation is too large: the ultimate level {ultimate:.3g} is not below "
               f"the implemented-loop level {level:.3g}")
        return LoopLevel(dt, s_bar, rho, 0.0, ultimate, False, why)
    return LoopLevel(dt, s_bar, rho, level, ultimate, True, "")


def max_sample_time(k: LoopData, start: float, iters: int = 60) -> float:
    """The largest ``dt`` at which :func:`at_sample_time` holds, found by doubling from ``start``
    and bisecting to a relative 1e-6 (it holds at the returned ``dt``; monotonicity in ``dt`` is
    not proved, so it is the largest *found*); 0 if it fails even as ``dt -> 0``."""
    if not at_sample_time(k, 0.0).holds:
        return 0.0
    lo, hi = 0.0, max(float(start), 1e-12)
    for _ in range(200):
        if not at_sample_time(k, hi).holds:
            break
        lo, hi = hi, 2.0 * hi
    else:
        return lo
    for _ in range(iters):
        mid = 0.5 * (lo + hi)
        if at_sample_time(k, mid).holds:
            lo = mid
        else:
            hi = mid
        if hi - lo <= 1e-6 * hi:
            break
    return lo


def _half_widths(P: np.ndarray, level: float) -> list[float]:
    """Per axis, the extent of ``{V <= level}``: the largest |xbar_k| on it (the projection)."""
    Pinv = np.linalg.inv(P)
    return [float(math.sqrt(max(level, 0.0) * Pinv[j, j])) for j in range(P.shape[0])]


def _axis_widths(P: np.ndarray, level: float) -> list[float]:
    """Per axis, where ``{V <= level}`` meets the axis (the other coordinates 0): the axis
    intercepts, as ``certificate.invariant_set.axis_intercepts`` gives them for the ideal
    loop. Not a bound on |xbar_k| over the set (that is the extent)."""
    return [float(math.sqrt(max(level, 0.0) / P[j, j])) for j in range(P.shape[0])]


def _finite(v: float) -> float | None:
    return float(v) if math.isfinite(v) else None


def _level_record(P: np.ndarray, lv: LoopLevel) -> dict:
    """One level of the record; ``None`` where a bound is infinite (JSON has no inf)."""
    ok = lv.holds
    return {"sample_time": lv.dt, "holds": ok, "s_max": _finite(lv.s_max),
            "rho": _finite(lv.rho), "level": lv.level,
            "extent": _half_widths(P, lv.level) if ok else None,
            "axis_intercepts": _axis_widths(P, lv.level) if ok else None,
            "ultimate_level": _finite(lv.ultimate) if ok else None,
            "ultimate_extent": _half_widths(P, (math.sqrt(lv.ultimate) + lv.rho) ** 2)
            if ok else None,
            "reason": lv.reason}


def certificate(data: dict, precision: str = "single") -> dict:
    """``certificate.implemented`` of a design.json tree (see the module docstring), the
    rounding of the step rendered in ``precision`` (single: the firmware build) covered."""
    try:
        k = loop_data(data, precision=precision)
    except (KeyError, ValueError, TypeError, IndexError, np.linalg.LinAlgError) as exc:
        return {"loop": LOOP, "rounding": ROUNDING, "holds": False,
                "reason": f"cannot be derived from the record: {exc}"}
    dt = float(data["gains"]["sample_time"])
    cont = at_sample_time(k, 0.0)
    nums = _sampled(k, dt)
    samp = _sampled_level(dt, nums)
    sb = None if isinstance(nums, str) else nums.s
    rd = k.rounding
    return {
        "loop": LOOP, "rounding": rd.precision, "holds": samp.holds,
        "reason": samp.reason,
        "form": "paper" if k.paper_form else "exact",
        "continuous": _level_record(k.P, cont),
        "sampled": _level_record(k.P, samp),
        "max_sample_time": max_sample_time(k, dt),
        "argument": ("sampled-data (steps 2, 3'): each slab's one-sample linear map of s and "
                     "of the state exact; rounding (step 2') as bounded disturbances"),
        "constants": {"a_max": k.a_max, "decay": list(k.mu),
                      "sampled_decay": None if isinstance(nums, str) else [
                          r.mu_d for r in nums.rates],
                      "f_max": k.f_max, "L_x": k.L_x, "L_u": k.L_u,
                      "enclosed_on": _half_widths(k.P, k.c),
                      "s_sampling": None if sb is None else sb.d,
                      "rounding_unit": rd.unit, "rounding_chain": rd.chain,
                      "rounding_gamma": rd.gamma_k,
                      "rounding_u": None if sb is None else sb.eu,
                      "rounding_integral": None if sb is None else sb.eI,
                      "rounding_s": None if sb is None else sb.ds},
    }


def _rel(a: float, b: float) -> float:
    """Signed relative excess of ``a`` over ``b``."""
    if a == b:
        return 0.0
    return (a - b) / max(abs(b), 1e-300)


def checks(data: dict) -> list[LmiCheck]:
    """Re-derive ``certificate.implemented`` and compare it with the record.

    Rows: ``implemented.loop`` (the stored claim at the spec's sample time is re-proved: the
    stored level is at most the re-derived one) and ``implemented.max_dt`` (the stored largest
    sample time is at most the re-derived one). A record without the field gives one row that
    says the implemented loop is not certified (not a failure of the ideal-loop certificate).
    """
    stored = (data.get("certificate") or {}).get("implemented")
    if not stored:
        return [LmiCheck("implemented.loop", None, 0.0, True,
                         "the record has no implemented-loop certificate",
                         "only the ideal sliding motion (s = 0) is certified")]
    prec = stored.get("rounding")
    again = certificate(data, precision=prec if prec in ROUNDING_PRECISIONS else "single")
    out = []
    s_lv = (stored.get("sampled") or {}).get("level", 0.0) if stored.get("holds") else 0.0
    a_lv = again["sampled"]["level"] if again.get("holds") else 0.0
    ok = bool(not stored.get("holds") or (again.get("holds") and s_lv <= a_lv * (1 + 1e-9)))
    detail = (f"level {a_lv:.6g} at dt = {data['gains']['sample_time']:g} s re-derived "
              f"(record {s_lv:.6g})" if ok else
              f"the record claims level {s_lv:.6g} but the re-derivation gives "
              f"{a_lv:.6g}: {again.get('reason', '')}")
    out.append(LmiCheck("implemented.loop", None, _rel(s_lv, a_lv) if a_lv else
                        (0.0 if not s_lv else math.inf), ok, None, detail))
    s_dt = float(stored.get("max_sample_time", 0.0))
    a_dt = float(again.get("max_sample_time", 0.0))
    ok_dt = s_dt <= a_dt * (1 + 1e-6)
    out.append(LmiCheck("implemented.max_dt", None, _rel(s_dt, a_dt) if a_dt else
                        (0.0 if not s_dt else math.inf), ok_dt, None,
                        f"largest certified sample time {a_dt:.4g} s (record {s_dt:.4g} s)"))
    return out


def _axes(names, hw) -> str:
    return ", ".join(f"|{k}| <= {v:.4g}" for k, v in zip(names, hw))


def summary(data: dict) -> list[str]:
    """Plain lines saying which loop is certified (design, certify, report.md, the headers)."""
    imp = (data.get("certificate") or {}).get("implemented")
    if not imp:
        return ["implemented loop: not certified (the record has no implemented-loop "
                "certificate); only the ideal sliding motion s = 0 is"]
    names = list(data["system"]["states"]) + list(data["system"]["inputs"])
    dt = float(data["gains"]["sample_time"])
    mode = str((data.get("bounds") or {}).get("mode"))
    cond = "" if mode == "certified" else f", for the stored {mode} eps only"
    lines = [f"implemented loop ({imp['loop']}{cond}):"]
    samp, cont = imp.get("sampled") or {}, imp.get("continuous") or {}
    if imp.get("holds"):
        lines.append(f"  certified at the spec's sample time {dt:g} s: starts with "
                     f"V(xbar) <= {samp['level']:.6g} (V = xbar^T P xbar, s(0) = 0) stay in "
                     f"X x U; that start set has extent (others free) "
                     f"{_axes(names, samp['extent'])} and meets each axis (others 0) at "
                     + ", ".join(f"{k} {v:.4g}" for k, v in zip(names,
                                                               samp['axis_intercepts'])))
        ult, rho = samp.get("ultimate_level"), samp.get("rho")
        line = (f"  ultimate set, proved for W = V(xbar - R2 S_u^-1 s), not V(xbar): W at the "
                f"samples enters W <= {ult:.3g}")
        if rho is not None and samp.get("ultimate_extent"):
            line += (f"; with ||R2 S_u^-1 s||_P <= rho = {rho:.3g}, then V(xbar) <= "
                     f"(sqrt({ult:.3g}) + rho)^2 = {(math.sqrt(ult) + rho) ** 2:.3g} at the "
                     f"samples: {_axes(names, samp['ultimate_extent'])}")
        lines.append(line)
    else:
        lines.append(f"  NOT certified at the spec's sample time {dt:g} s: "
                     f"{samp.get('reason') or imp.get('reason', '')}")
    dec = (imp.get("constants") or {}).get("sampled_decay")
    if dec:
        lines.append(f"  decay of V per slab at {dt:g} s: at least {min(dec):.3g}/s (continuous "
                     f"time: at least {min(imp['constants']['decay']):.3g}/s)")
    top = float(imp.get("max_sample_time") or 0.0)
    if top > 0.0:
        lines.append(f"  largest certified sample time {top:.3g} s ({top / dt:.3g} x the spec's)")
    if cont.get("holds"):
        lines.append(f"  continuous-time limit (dt -> 0): V <= {cont['level']:.6g}, "
                     f"|s| <= {cont['s_max']:.3g}")
    elif cont:
        lines.append(f"  not certified even as dt -> 0: {cont.get('reason', '')}")
    lines.append("  " + rounding_text(imp))
    return lines


def rounding_text(imp: dict) -> str:
    """What the record's claim covers of rounding (one line of :func:`summary`)."""
    prec = imp.get("rounding")
    if prec not in ROUNDING_PRECISIONS:
        return str(prec or ROUNDING)
    k = imp.get("constants") or {}
    eu, ei = k.get("rounding_u"), k.get("rounding_integral")
    nums = (f" (per step |u_k+1| off by <= {eu:.2g}, the integral term by <= {ei:.2g})"
            if eu is not None and ei is not None else "")
    return (f"rounding of the {prec}-precision step (its operations in any order and its "
            f"printed constants; M_i, c_i, S_u^-1 as computed in double at render time) is "
            f"covered as a bounded disturbance of u, of the integral term and of s{nums}"
            + (" (a double-precision build rounds less: it is covered too)"
               if prec == "single" else "") + "; "
            f"{NOT_COVERED}")
