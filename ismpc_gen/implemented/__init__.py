"""A certificate of the loop as the generated code implements it (design.json
``certificate.implemented``).

Theorem 2 (with the box-inscribed level set of the invariant-set extension) certifies the *ideal*
sliding motion, ``s == 0``. The generated controller differs from it in two ways, and this module
proves a level set of the same ``V = xbar^T P xbar`` for the loop it really closes:

- ``sgn(s)`` is smoothed to ``s / (||s|| + delta)``;
- ``u`` is integrated at ``dt``: at ``t_k`` the step reads ``x_k``, computes ``udot_k`` from
  ``xbar_k = [x_k; u_k]`` and ``u_{k+1} = u_k + dt udot_k``, and the plant runs with
  ``u_{k+1}`` held until ``t_{k+1}`` (zero-order hold, as ``simulate --sampled`` and a
  firmware loop that applies the step's output at once). ``udot_k``'s linear part is
  ``H_i (K_i xbar_k + D_i)`` with the record's ``gains.input_hold`` ``H_i = phi(G_i dt)``
  (:func:`input_hold`: the input's own loop integrated exactly over a sample, where forward
  Euler, ``H = I``, diverges once ``|1 + dt lambda(G_i)| > 1``); below, wherever the step's
  update of ``u`` enters (the held input, the motion between samples, the rounding of ``u``),
  ``K_i``, ``D_i`` stand for these gains ``H_i K_i``, ``H_i D_i``, and the one-sample map of
  ``s`` gains ``S_u (H_i - I)(K_i xbar + D_i)`` (:func:`one_sample_drift`), which the stored
  ``dM_i``, ``dc_i`` take out with the rest.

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
   (:func:`s_step`); **the step's integrand takes ``L_i``, ``l_i`` out**: it integrates
   ``M_i + dM_i``, ``c_i + dc_i`` with the record's ``gains.integrand_dM``/``dc``
   (:func:`one_sample_drift` at the spec's sample time, stored by the design stage), so the map
   the argument bounds is ``L_i - dM_i`` (rounding-sized at that sample time, ``O(dt)`` at
   another) and the state map of step 3' gains ``dt R2 S_u^-1 (dM_i xbar + dc_i)``; a record
   without them is the plain rectangle rule (zeros). And the **bounded** rest:
   ``||S_x e_i(xbar_k)|| <= a_k`` (what the switching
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
   ``Phi_i`` (``e^{A_i dt}``, ``Gamma_i = int_0^dt e^{A_i t} dt``, the step's update of u) is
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
**Only the slabs that meet the set.** Every state the argument follows stays in ``{V <= c}``
(step 4), so each per-slab bound above is taken over the slabs that meet it (``q^T xbar`` ranges
over ``+-sqrt(c q^T P^-1 q)`` on the set, :func:`~ismpc_gen.implemented.loopdata.slabs_meeting`;
``LoopData.in_set``), ``a_max`` included; a slab outside it cannot hold a sample. **The matched
error's own sup.** The disturbance the switching must dominate, ``||S_x e_i(xbar)||``, is
bounded by ``a_e = max_i min(sup ||S_x e_i||, alpha_i + upsilon_i r)`` over those slabs, the sup
a mean-value enclosure on the grid boxes of the set's bounding box
(:func:`~ismpc_gen.implemented.enclosure.error_sup`): in the s recursion the disturbance is
``min(a_k, a_e)`` while the gain stays ``gamma + a_k`` (Theorem 1's, what the step applies), so
the fixed point is checked at ``a_k in {0, a_e}`` and the overshoot at ``a_max``. Measured:
``a_max`` 0.434 on vanderpol (its outer slabs), 0.096 on the one slab in its set, ``a_e``
0.013 (sampled sup 0.009).

**The Lyapunov matrix** (``certificate.implemented.lyapunov``). Steps 2-4 hold for any ``P > 0``
whose one-sample decrease (step 3') is proved: ``V``, ``c``, ``rho``, ``vmax`` and the set are
then that matrix's. Theorem 2's ``P`` is tied to the surface (``S = R2^T P``), and its decrease
can be tiny (1e-5/s measured on dc_motor, three_tank and attitude_tanh); when it does not
certify the loop at the spec's sample time, the search solves a sampled-data ``P_d`` for the
fixed gains and ``S`` (:mod:`ismpc_gen.synthesis.sampled`: the S-procedure of
:func:`decay_terms` on every slab with multipliers of its own, the largest one-sample decay,
the box-inscribed level :func:`~ismpc_gen.implemented.loopdata.box_level`) and stores it as
``certificate.sampled_lyapunov``; ``loop_data(..., lyapunov="sampled")`` re-derives every
decrease from the stored ``P_d`` and multipliers by eigenvalues. ``P_d`` proves the sample time
it was solved at (and, with the same multipliers, the others :func:`max_sample_time` finds); the
limit ``dt -> 0`` (``continuous``) stays Theorem 2's.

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

from .ellipsoid import set_extent
from .enclosure import GRID_BOXES, Enclosure, enclose
from .levels import LoopLevel, at_sample_time, max_sample_time
from .loopdata import LYAPUNOV, LoopData, SlabRates, box_level, decay_rate, loop_data
from .record import (
    LOOP,
    NOT_COVERED,
    ROUNDING,
    certificate,
    checks,
    loop_set,
    rounding_text,
    summary,
)
from .rounding import ROUNDING_PRECISIONS, RoundingData, rounding_data
from .s_recursion import (
    KERNEL_MAX,
    KERNEL_MIN,
    KERNEL_STEP,
    ROUNDING_ASSUMPTIONS,
    SampleS,
    SBound,
    input_hold,
    kernel_sup,
    one_sample_drift,
    s_step,
    switching_gain,
)
from .sampled_state import (
    SampledBounds,
    SampledRate,
    box_reach,
    decay_terms,
    discrete_decay,
    one_sample_map,
    sampled_bounds,
)

__all__ = [
    "GRID_BOXES",
    "KERNEL_MAX",
    "KERNEL_MIN",
    "KERNEL_STEP",
    "LOOP",
    "LYAPUNOV",
    "NOT_COVERED",
    "ROUNDING",
    "ROUNDING_ASSUMPTIONS",
    "ROUNDING_PRECISIONS",
    "Enclosure",
    "LoopData",
    "LoopLevel",
    "RoundingData",
    "SBound",
    "SampleS",
    "SampledBounds",
    "SampledRate",
    "SlabRates",
    "at_sample_time",
    "box_reach",
    "box_level",
    "certificate",
    "checks",
    "decay_rate",
    "decay_terms",
    "discrete_decay",
    "enclose",
    "input_hold",
    "kernel_sup",
    "loop_data",
    "loop_set",
    "max_sample_time",
    "one_sample_drift",
    "one_sample_map",
    "rounding_data",
    "rounding_text",
    "s_step",
    "sampled_bounds",
    "set_extent",
    "summary",
    "switching_gain",
]
