"""Step 3' of :mod:`ismpc_gen.implemented`: the state sampled at ``dt > 0``. Each slab's
one-sample linear map kept exact (:func:`discrete_decay`, the S-procedure of its Theorem 2
block times ``dt``), the room between samples (the motion bound or the held input,
:func:`box_reach`) and every slab's rate of ``W`` (:func:`sampled_bounds`)."""

from __future__ import annotations

import functools
import itertools
import math
from dataclasses import dataclass

import numpy as np
from scipy.linalg import expm

from .ellipsoid import _norm
from .loopdata import LoopData, _Sampled, _SlabModel, decay_rate
from .s_recursion import (
    SBound,
    _motion,
    _near_columns,
    _omega,
    _overshoot,
    _s_bound,
    _within_options,
    kernel_sup,
)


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


def one_sample_map(sd: _Sampled, m: _SlabModel, dt: float) -> _Step:
    """Slab ``i``'s exact map of ``z`` over one sample of ``dt`` (step 3' of
    :mod:`ismpc_gen.implemented`): ``z_{k+1} = Phi xbar_k + phi + PiG e(xbar_k) - R2 S_u^-1
    s_k + eps_k``, from the zero-order hold of ``A_i`` over the sample.

    Parameters
    ----------
    sd : _Sampled
        The sampled-data part of the loop data (``LoopData.sampled``: ``Pi``, ``S``,
        ``S_u^-1``, ``Pz``).
    m : _SlabModel
        The slab's model (``A_i``, ``B_i``, ``C_i``, ``K_i``, ``D_i``), one of ``sd.models``.
    dt : float
        The sample time, > 0.

    Returns
    -------
    _Step
        ``Phi``, ``phi``, ``PiG = Pi Gamma``, ``PiGB = Pi Gamma B`` and ``nA = ||A_i||``, as
        :func:`discrete_decay` reads them.
    """
    n, N = m.A.shape[0], sd.Pz.shape[0]
    eA, Gam = _zoh(m.A, dt)
    R1T, R2T = np.eye(N)[:n], np.eye(N)[n:]
    # the plant holds u_k+1 = u_k + dt (Ks xbar_k + Ds) - switching (the step's gains)
    Mx = np.hstack([eA, np.zeros((n, N - n))]) + Gam @ m.B @ (R2T + dt * m.Ks)
    phx = Gam @ (m.B @ (dt * m.Ds) + m.C)
    Acl = R1T.T @ np.hstack([m.A, m.B]) + R2T.T @ m.K
    corr = R2T.T @ sd.Su_inv @ sd.S                    # R2 S_u^-1 S: the integral term
    Phi = np.eye(N) + sd.Pi @ (Mx - R1T) + dt * corr @ Acl
    phi = sd.Pi @ phx + dt * corr @ np.concatenate([m.C, m.D])
    if m.dM is not None:        # the step integrates M_i + dM_i (gains.integrand_dM)
        Phi = Phi + dt * R2T.T @ sd.Su_inv @ m.dM
        phi = phi + dt * R2T.T @ sd.Su_inv @ m.dc
    return _Step(Phi, phi, sd.Pi @ Gam, sd.Pi @ Gam @ m.B, _norm(m.A))


def decay_terms(sd: _Sampled, m: _SlabModel, st: _Step,
                dt: float) -> tuple[np.ndarray, np.ndarray, tuple[np.ndarray, ...]] | None:
    """The pieces of slab ``i``'s one-sample S-procedure (box-scaled ``xbar_z``), on
    ``[xbar_z; e_1; e_2; 1]`` (``[xbar_z; e]`` on the origin slab): ``(L, J, Ms)`` with

    ``V(Phi xbar + phi + PiG e) - (1 - nu dt) V(xbar) + dt sum_j eta_j q_j(xbar, e) =
    y^T (L^T P_z L - (1 - nu dt) J^T P_z J + dt sum_j eta_j M_j) y``

    and ``q_j >= 0`` the slab's constraints (``||e_1|| <= eps_f ||xbar||``, ``||e_2|| <= eps_g``,
    the slab; the origin slab: ``||e|| <= eps_f0 ||xbar||``), so a negative semidefinite matrix
    for some ``eta >= 0`` proves the decrease. ``None`` for an origin slab whose offset is not 0
    (no decrease of a homogeneous V). Shared by :func:`discrete_decay` (the record's
    multipliers) and the sampled-data Lyapunov solve (:mod:`ismpc_gen.synthesis.sampled`)."""
    h = sd.h
    n, N = m.A.shape[0], h.size
    E = sd.E
    r = E.shape[1]
    T, Ti = np.diag(h), np.diag(1.0 / h)
    T2 = np.diag(h ** 2)
    Ur2 = np.diag((E.T @ h[:n]) ** 2)
    Lx = Ti @ st.Phi @ T
    Le = Ti @ st.PiG @ np.diag(h[:n]) @ E
    if m.origin:
        if float(np.linalg.norm(st.phi)) > 0.0:
            return None
        K = N + r
        M0 = np.zeros((K, K))
        M0[:N, :N] = m.ef ** 2 * T2
        M0[N:, N:] = -Ur2
        return np.hstack([Lx, Le]), np.eye(N, K), (M0,)
    K = N + 2 * r + 1
    one = N + 2 * r
    q = (m.Q.reshape(1, -1) @ T).reshape(-1)
    M1 = np.zeros((K, K))
    M1[:N, :N] = m.ef ** 2 * T2
    M1[N:N + r, N:N + r] = -Ur2
    M2 = np.zeros((K, K))
    M2[N + r:one, N + r:one] = -Ur2
    M2[one, one] = m.eg ** 2
    M3 = np.zeros((K, K))
    M3[:N, :N] = -np.outer(q, q)
    M3[:N, one] = -q * m.f
    M3[one, :N] = -q * m.f
    M3[one, one] = -(m.f ** 2 - 1.0)
    Ms = [M1, M2, M3]
    if m.XQ is not None:        # a cell's other directions: one S-procedure term each
        for qk, fk in zip(m.XQ @ T, m.XF):
            Mk = np.zeros((K, K))
            Mk[:N, :N] = -np.outer(qk, qk)
            Mk[:N, one] = -qk * fk
            Mk[one, :N] = -qk * fk
            Mk[one, one] = -(fk ** 2 - 1.0)
            Ms.append(Mk)
    return np.hstack([Lx, Le, Le, (Ti @ st.phi).reshape(-1, 1)]), np.eye(N, K), tuple(Ms)


def discrete_decay(sd: _Sampled, m: _SlabModel, st: _Step, dt: float) -> float:
    """The largest ``nu`` with ``V(Phi xbar + phi + PiG e) <= (1 - nu dt) V(xbar)`` on the slab.

    The S-procedure of :func:`decay_terms` with the slab's stored multipliers: Theorem 2's
    times ``dt`` (its constraints are the same), or those the sampled-data Lyapunov matrix was
    solved with (:func:`~ismpc_gen.implemented.loop_data`, ``lyapunov="sampled"``); 0 if none.
    """
    terms = decay_terms(sd, m, st, dt)
    if terms is None:
        return 0.0
    L, J, Ms = terms
    Pz = 0.5 * (sd.Pz + sd.Pz.T)
    D = L.T @ Pz @ L - J.T @ Pz @ J
    for eta, M in zip(m.eta, Ms):
        D = D + dt * eta * M
    return decay_rate(D / dt, Pz, m.origin, sd.E.shape[1])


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
    rates: tuple[SampledRate, ...]     # one per slab that meets {V <= c}, in ``slabs``
    s: SBound | None = None     # step 2 and 2': the sampling and rounding numbers of s
    slabs: tuple[int, ...] = ()        # the slab of each rate (LoopData.in_set)

    def rate(self, i: int) -> SampledRate:
        """Slab ``i``'s rate (KeyError for a slab that does not meet the set)."""
        if i not in self.slabs:
            raise KeyError(f"slab {i} does not meet the certified set")
        return self.rates[self.slabs.index(i)]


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
    for m, mo in zip((sd.models[i] for i in k.in_set), motions):
        k0 = float(np.linalg.norm(sd.Ph @ R2 @ m.Ds))
        # [x_k; u_k+1] = (I + dt R2 K_i) z_k + R2 S_u^-1 s~_k + dt R2 K_i R2 S_u^-1 s_k
        # + dt R2 D_i + R2 eu_k (K_i, D_i the step's gains H_i K_i, H_i D_i): the update of u
        # through its exact linear map (its P-norm gain g, not 1 + dt ||K_i||_P), the offset
        # of s through K_i's own gain on it
        gain = _gain(sd, m, float(dt))
        ks = _norm(sd.Ph @ R2 @ m.Ks @ R2 @ sd.Su_inv)
        fixed = vc - rho_t - dt * (ks * R + k0) - k.r2_norm * sb.eu
        # the within-sample motion bound, affine (fx) or constant (f_max) in v <= y + rho
        by_rate = (fixed - k.r1_norm * dt * (mo.fx1 * rho + mo.fx0)) / (
            gain + k.r1_norm * dt * mo.fx1)
        by_sup = (fixed - dt * box_reach(sd)) / gain
        room = min(room, max(by_rate, by_sup))
    return min(room, vc - rho)


@functools.lru_cache(maxsize=4096)
def _gain(sd: _Sampled, m: _SlabModel, dt: float) -> float:
    """``||P^1/2 (I + dt R2 K_i) P^-1/2||``: how far the step's update of ``u`` (``K_i`` its
    gains ``H_i K_i``) moves a state in P-norm, as a map (at most ``1 + dt ||P^1/2 R2 K_i
    P^-1/2||``, the triangle inequality's)."""
    N, n = sd.Pz.shape[0], sd.E.shape[0]
    R2 = np.eye(N)[:, n:]
    return _norm(sd.Ph @ (np.eye(N) + dt * R2 @ m.Ks) @ sd.Pih)


@functools.lru_cache(maxsize=4096)
def _pi_kernel(sd: _Sampled, m: _SlabModel, dt: float) -> float:
    """``sup_tau ||P^1/2 Pi e^{A_i tau}||`` over one sample (:func:`kernel_sup`): the weight of
    the within-sample PALM error change in ``z``."""
    return kernel_sup(sd.Ph @ sd.Pi, m.A, dt)


@functools.lru_cache(maxsize=4096)
def _step_decay(sd: _Sampled, m: _SlabModel, dt: float) -> tuple[_Step, float]:
    """:func:`one_sample_map` and :func:`discrete_decay` of one slab at ``dt`` (neither depends
    on gamma, delta or the rounding: cached for the switching search)."""
    st = one_sample_map(sd, m, dt)
    return st, discrete_decay(sd, m, st, dt)


#: Bisection steps of the cap on ``sqrt(V(xbar_k))`` the s bound assumes (:func:`sampled_bounds`).
CAP_STEPS = 6


def sampled_bounds(k: LoopData, dt: float) -> SampledBounds | str:
    """The numbers of the sampled-data argument at ``dt > 0`` (a reason string if it fails).

    **The cap on v.** The sampling error of ``s`` grows with ``v = sqrt(V(xbar_k))`` (its
    exact linear part ``L_i xbar_k``, measured: 90 % of it on pendulum_actuator), and the
    state argument keeps every sample in ``{v <= vmax}`` (``W_k <= (vmax - rho)^2`` and
    ``v <= sqrt(W) + rho``). So the s bound may assume ``v <= v_hat`` for any ``v_hat`` whose
    own ``vmax`` comes back at most ``v_hat`` (induction over the samples: ``v_0 <= vmax`` from
    the start set with ``s_0 = 0``; ``v_k <= v_hat`` and ``||s_k|| <= s_bar(v_hat)`` give
    ``||s_k+1|| <= s_bar`` and ``W_k+1 <= (vmax - rho)^2``, so ``v_k+1 <= vmax <= v_hat``).
    ``vmax`` falls as ``v_hat`` grows, so the least such ``v_hat`` is found by bisection
    between ``vmax(sqrt(c))`` and ``sqrt(c)`` (which always qualifies); the result is the one
    at the least cap that qualified (``SBound.v``)."""
    vc = math.sqrt(k.c)
    best = _bounds_at(k, dt, vc)
    if isinstance(best, str):
        return best
    lo, hi = min(best.vmax, vc), vc
    if lo >= hi:
        return best
    for step in range(CAP_STEPS):
        cap = lo if step == 0 else 0.5 * (lo + hi)     # the least candidate first
        got = _bounds_at(k, dt, cap)
        if not isinstance(got, str) and got.vmax <= cap:
            best, hi = got, cap
            if step == 0:
                break
        else:
            lo = cap
    return best


def _bounds_at(k: LoopData, dt: float, cap: float) -> SampledBounds | str:
    """:func:`sampled_bounds` with the s bound assuming ``sqrt(V(xbar_k)) <= cap``."""
    got = _s_bound(k, dt, cap)
    if isinstance(got, str):
        return got
    s_bar, sigma, eu, eI = got.s_bar, got.sigma, got.eu, got.eI
    sd = k.sampled
    rho = k.e_norm * s_bar
    vc = math.sqrt(k.c)
    # ||S_u^-1 (gamma + a) sgn(s)|| and the input's rounding (step 2')
    omega = _omega(k, dt, sigma, eu)
    on = k.in_set                       # the slabs a state of the loop can be on
    motions = [_motion(k, k.slabs[i], dt, sigma, eu) for i in on]
    vmax = max(min((vc - dt * mo.w0) / (1.0 + dt * mo.w1) for mo in motions),
               rho + _held_room(k, dt, got, motions))
    if vmax <= rho:
        return "the motion within one sample leaves no room in the ideal-loop set"
    Su_T = sd.Su_inv.T @ sd.R2P
    rates = []
    for r, m, mo in zip((k.slabs[i] for i in on), (sd.models[i] for i in on), motions):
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
    return SampledBounds(s_bar, sigma, rho, vmax, tuple(rates), got, on)
