"""Step 2 of :mod:`ismpc_gen.implemented`: the bound of ``s`` at the samples. The exact
one-sample map of ``s`` per slab (:func:`s_step`), the switching gain kept exact through the
plant (:func:`switching_gain`), the change of the PALM error within a sample, and the
recursion's invariant bound (``_s_bound``, with the rounding of step 2')."""

from __future__ import annotations

import functools
import math
from dataclasses import dataclass

import numpy as np
from scipy.linalg import expm

from .ellipsoid import _norm
from .enclosure import Enclosure, _Key, _near_query, _slab_profile
from .loopdata import LoopData, SlabRates, _Sampled, _SlabModel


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
    w0 = (r.p0 + k.r1_norm * dt * x0 + k.e_norm * (k.a_e + (k.gamma + k.a_max) * sigma)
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
    # ||u_k+1 - u_k|| / dt
    nu_max = max(k.slabs[i].k1 * vc + k.slabs[i].k0 for i in k.in_set) + omega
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


def input_hold(G: np.ndarray, dt: float) -> np.ndarray:
    """``H = phi(G dt) = (G dt)^-1 (e^{G dt} - I)`` (``= (1/dt) int_0^dt e^{G t} dt``, from one
    block exponential, so a singular ``G`` is no special case): the weight of the step's update
    ``u <- u + dt H (K xbar + D) - dt (switching)`` (design.json ``gains.input_hold``). With
    ``x`` held, it is the exact solution of the input's own loop ``udot = G u + F x + D`` over
    the sample, ``u_{k+1} = e^{G dt} u_k + dt H (F x_k + D)``: stable for every ``dt`` when
    ``G`` is, where forward Euler (``H = I``) needs ``|1 + dt lambda(G)| < 1`` (dc_motor's
    ``G dt = -6.1`` at its 1 ms: Euler left the box within 7 samples)."""
    G = np.asarray(G, float)
    if not dt > 0.0:
        return np.eye(G.shape[0])
    return _zoh2(G, dt)[1] / dt


def one_sample_drift(A: np.ndarray, B: np.ndarray, C: np.ndarray, K: np.ndarray,
                     D: np.ndarray, Sx: np.ndarray, dt: float, *,
                     step: tuple[np.ndarray, np.ndarray, np.ndarray] | None = None
                     ) -> tuple[np.ndarray, np.ndarray]:
    """``(L, l)``: the drift of ``s`` per unit time over one sample of ``dt`` on a slab's
    PALM ``(A, B, C)`` with the step's law, beyond the continuous integrand ``M xbar + c``
    (``M = S [Abar; K]``, ``c = S [C; D]``) the rectangle rule integrates (module docstring of
    :mod:`ismpc_gen.implemented`, step 2): ``L = S_x [(Phi - I - dt A) R1^T + (Gamma - dt I) B
    R2^T] / dt + S_x Gamma B K_s + S_u (K_s - K)``, ``l = S_x (Gamma - dt I) C / dt + S_x Gamma
    B D_s + S_u (D_s - D)``, with ``(K_s, D_s, S_u) = step`` the gains of the step's update of
    ``u`` (``H K``, ``H D``: :func:`ismpc_gen.reference.step_gains`) and ``S_u``; without
    ``step``, ``K_s = K``, ``D_s = D`` (forward Euler) and the last terms vanish. ``O(dt)`` for
    Euler; ``H - I`` is ``O(dt)`` too. A step that integrates ``M + L``, ``c + l``
    (``gains.integrand_dM``, ``integrand_dc``) keeps ``s`` exactly where it was over a sample of
    the PALM without error and switching."""
    _, Gam, G2 = _zoh2(A, dt)
    Ks, Ds, Su = (K, D, None) if step is None else step
    return _drift(A, B, C, K, D, Sx, dt, Gam, A @ G2, Ks, Ds, Su)


def _drift(A, B, C, K, D, Sx, dt, Gam, GmI, Ks, Ds, Su) -> tuple[np.ndarray, np.ndarray]:
    """:func:`one_sample_drift` from the hold's ``Gamma`` and ``Gamma - dt I`` (computed once
    by the caller's :func:`_zoh2`), the step's gains ``Ks``, ``Ds`` and ``Su`` (None: Euler)."""
    PmI = A @ GmI                           # e^{A dt} - I - dt A
    GB = Gam @ B
    L = np.hstack([Sx @ PmI, Sx @ GmI @ B]) / dt + Sx @ GB @ Ks
    l = Sx @ GmI @ C / dt + Sx @ GB @ Ds
    if Su is not None:                      # the input hold's share: S_u (H - I) (K xbar + D)
        L = L + Su @ (Ks - K)
        l = l + Su @ (Ds - D)
    return L, l


@functools.lru_cache(maxsize=4096)
def _s_map_of(sd: _Sampled, i: int, dt: float) -> tuple:
    m = sd.models[i]
    n = m.A.shape[0]
    Sx = sd.S[:, :n]
    _, Gam, G2 = _zoh2(m.A, dt)
    GmI = m.A @ G2                          # Gamma - dt I
    GB = Gam @ m.B
    L, lv = _drift(m.A, m.B, m.C, m.K, m.D, Sx, dt, Gam, GmI, m.Ks, m.Ds,
                   None if m.H is None else sd.S[:, n:])
    if m.dM is not None:                    # what the step's integrand already takes out
        L, lv = L - m.dM, lv - m.dc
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
    v: float = math.inf   # the bound of sqrt(V(xbar_k)) at the samples it assumes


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


def _s_disturbance(k: LoopData, dt: float, sigma: float, eu: float, eI: float,
                   vc: float) -> tuple[tuple[tuple[float, float, float, float], ...], float]:
    """Per slab, the sound options ``(b, d, kappa_term, exact)`` of the recursion
    ``s_k+1 = s_k - dt (gamma + a_k) M sgn_delta(s_k) + dt w'_k`` with ``||w'_k - S_x e_i|| <= d``:

    - ``M = I`` (``b = 1``), ``d`` the smaller of the exact-map bound (:func:`s_step`) and the
      Lipschitz one (the switching step through the plant is in ``d``);
    - ``M = I + Q_i`` (:func:`switching_gain`), ``d`` the exact-map bound without the switching
      term ``Q_i (gamma + a_k) sgn_delta`` plus ``kappa (gamma + a_max) sigma``.

    ``share`` is the part of every ``d`` from the integral's and the input's rounding; ``vc``
    bounds ``sqrt(V(xbar_k))`` at the samples (``sqrt(c)``, or the smaller cap of
    :func:`~ismpc_gen.implemented.sampled_state.sampled_bounds`)."""
    share = (k.Su_norm * eu + eI) / dt
    out = []
    for i in k.in_set:
        r = k.slabs[i]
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
    # the gain is gamma + a_k, the matched error at most min(a_k, a_e): for a_k >= a_e the
    # ratio falls with a_k, below it is a ratio of affine functions; extreme at 0 or a_e
    for a in (0.0, k.a_e):
        den = (k.gamma + a) * b - a - d
        if den <= 0.0:
            return math.inf
        worst = max(worst, k.delta * (a + d) / den)
    over = _overshoot(dt * (k.gamma + k.a_max) * b, k.delta)
    return max(worst, over + dt * (k.a_e + d))


def _s_passes(k: LoopData, dt: float, R: float, v: float) -> SBound | str:
    """The recursion of step 2 under ``||s_k|| <= R`` (``inf``: no assumption, exact
    arithmetic) and ``sqrt(V(xbar_k)) <= v``; each pass assumes only what the previous one
    proved. Per slab the option of :func:`_s_disturbance` with the smaller invariant bound is
    used (each is sound)."""
    rd = k.rounding if math.isfinite(R) else None
    eu = eI = ds = 0.0
    if rd is not None:
        eu, eI, ds = rd.at(dt, R, k.gamma, k.delta)
    sigma = R / (R + k.delta) if math.isfinite(R) else 1.0
    s_bar = R
    d = share = 0.0
    through: tuple[bool, ...] = ()
    for p in range(4):                  # each pass is sound; sigma shrinks with s_bar
        opts, share = _s_disturbance(k, dt, sigma, eu, eI, v)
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
        at = dict(zip(k.in_set, picks))          # per slab (a slab off the set: False)
        through = tuple(at.get(i, False) for i in range(len(k.slabs)))
        sigma = min(sigma, s_bar / (s_bar + k.delta))
        if rd is not None:
            eu, eI, ds = rd.at(dt, s_bar, k.gamma, k.delta)
    return SBound(s_bar, sigma, d, share, eu, eI, ds, through, v)


#: The bounds of ``||s_k||`` the rounding pass assumes, as multiples of the exact-arithmetic
#: bound (plus ``delta``), tried in turn: each is sound, the first the pass proves is used.
ROUNDING_ASSUMPTIONS = (2.0, 4.0, 16.0)


def _s_bound(k: LoopData, dt: float, v: float | None = None) -> SBound | str:
    """The bound of ``||s_k||`` at the samples and of ``||sgn_delta(s_k)||`` (step 2, 2'),
    assuming ``sqrt(V(xbar_k)) <= v`` at every sample (default ``sqrt(c)``, what the set
    gives; a smaller ``v`` is sound only where the caller proves it back, as
    :func:`~ismpc_gen.implemented.sampled_state.sampled_bounds` does)."""
    v = math.sqrt(k.c) if v is None else float(v)
    if dt == 0.0:
        s_bar = k.delta * k.a_e / k.gamma
        return SBound(s_bar, s_bar / (s_bar + k.delta))
    exact = _s_passes(k, dt, math.inf, v)
    if isinstance(exact, str) or k.rounding is None:
        return exact
    # the rounding bounds need a bound of ||s_k||: assume a multiple of the exact-arithmetic
    # one, and the first pass proves it (or the next, larger, assumption is tried)
    got: SBound | str = ""
    for grow in ROUNDING_ASSUMPTIONS:
        got = _s_passes(k, dt, grow * exact.s_bar + k.delta, v)
        if not isinstance(got, str):
            return got
    return got
