"""Synthesis: Lemma 1 + Algorithm 1 (gains, offsets), Theorem 2 (sliding surface), Theorem 1
(switching terms), Algorithm 2's refinement loop, and the certified set of initial states.

cvxpy objects never leave this package. Every solve is re-checked by :mod:`ismpc_gen.certify`
(numpy eigenvalues) before it is accepted: a solver status is never trusted.

Coordinates. The solver works in ``xbar = T z``, ``T = diag(h)`` with ``h`` the box half-widths
(``max(|lower|, |upper|)`` per axis); every matrix leaving this package is mapped back to physical
coordinates (``W = T W_z T``, ``H_i = T_u H_z T``, ``K_i = T_u K_z T^-1``, ``P = T^-1 P_z T^-1``,
``D_i = T_u D_z``); :mod:`ismpc_gen.certify` documents the exact congruences.

Pipeline of one attempt (Algorithm 2, steps 2-3):

1. Lemma 1 (eq. ``lemmaf``): ``W_z >= I`` (normalisation), every LMI ``<= -margin I``;
   options ``decay_rate`` (``+ 2 a W`` in every block), ``gain_bound`` (``[[g^2 I, H_z],
   [H_z^T, W_z]] >= 0``, so ``||K_z|| <= g`` because ``W_z >= I``), ``input_speed`` ``s``
   (``H_u + H_u^T <= -2 s W_uu``: the input loop is at least that fast, the explicit
   Lemma 1 -> Theorem 2 coupling) and ``speed_limit`` ``r`` (``[[-r W, Acl W], [*, -r W]] <= 0``:
   every closed-loop eigenvalue inside the disc of radius r, so the sampled input loop stays
   usable at ``sample_time``).
2. Algorithm 1 (offsets D_i): fixed ``offsets`` skip the search. Otherwise D = 0 is tried
   first (one SDP; it respects the odd symmetry ``D_mirror = -D`` trivially) and, only if that
   fails, a convex alternation replaces the paper's grid: with W fixed, the primal S-procedure
   form ``[[Omega_i - tau W Q^T Q W, c_i - tau f W Q^T], [*, -tau (f^2 - 1)]]`` is *linear* in
   ``(H_i, D_i, tau)``, so one SDP moves every D at once (mirrors tied by ``D_j' = -D_j`` for
   odd-symmetric plants), then Lemma 1 is re-solved with the new D. Each round costs 2 SDPs.
3. Theorem 2 (eq. ``lmi2``) with K fixed: LMIs in (P, eta). ``sliding_form = "paper"`` is the
   printed theorem (S = R2^T P); ``"exact"`` is the extension documented in
   :mod:`ismpc_gen.certify` (exact sliding-motion derivative, S = [0, I_m] i.e. L = 0, the
   projection that does not amplify the unmatched PALM error).
   The Lemma 1 -> Theorem 2 coupling is explicit (``design.coupling``): ``"none"`` solves each
   once; ``"auto"`` (default, only when neither ``input_speed`` nor ``speed_limit`` is set)
   re-solves Lemma 1 with ``speed_limit`` = 1/2, 1/4, 1/8 of the failed gains' fastest
   eigenvalue when Theorem 2 fails (2 SDPs per try, each try one line of ``attempts``).
   Measured: slower nominal loops made Theorem 2 feasible for Chua (13 slabs, certified eps)
   and relax the sample time; for the pendulum a fast input loop (``input_speed``) enlarges the
   certified set instead. ``alternations`` (default 0) adds K-step/P-step rounds (P fixed:
   LMIs in K, eta, lambda; then K fixed); measured to stall on Chua, kept opt-in.
4. Certified set of initial states: the final Theorem 2 solve adds ``[[P_z, e_k], [e_k^T,
   r_k^2]] >= 0`` for every axis (the sublevel set ``{V <= 1}`` in the box; Theorem 2 is
   homogeneous in (P, eta), so these only fix the scale) and minimises ``sum_k P_z,kk`` over the
   states (maximises the set along the state axes). Soundness: on the box the error bounds hold,
   so V decreases on every slab of the box; a sublevel set inside the box is therefore
   invariant for the *ideal* sliding motion (s = 0, eq. ``eqslm``), which then never leaves
   X x U (Remark 3.1). The real loop with the smoothed sign s/(||s|| + delta) keeps s small but
   not zero, so its state differs from the sliding motion by R2 S_u^-1 s: the Monte Carlo
   measures that margin, it is not proved. With ``bounds`` "explicit" the set is certified only
   for the eps given, not for the plant's true error.
5. Theorem 1 (eqs. ``cont``, ``errd``): ``alpha_0 = 0``, ``alpha_j = eps_g,j ||S_x E||``,
   ``upsilon_coeff_i = eps_f,i ||S_x E||`` (E = I unless structured uncertainty is on).

Extensions (clearly labelled, each proved sound in :mod:`ismpc_gen.certify`):
``per_slab_eps`` (each slab its own pair, the S-procedure is per slab anyway),
``uncertain_rows = "auto"`` (rows of f that are affine have zero PALM error: R1 -> R1 E),
``sliding_form = "exact"``.

Layout (one module per part of the mathematics; this package re-exports the names other
modules use, and the submodules' public names are what the tests read):

- :mod:`.records`: the certificates and the design record (:class:`Synthesis`), the options
  synthesis reads (:class:`~.records.Options`), the search's :class:`Attempt` rows and its
  closest miss;
- :mod:`.sdp`: the solver and its fallback policy, the cvxpy helpers;
- :mod:`.scaling`: the box-scaled PALM (:class:`~.scaling.Context`) and the maps back to
  physical coordinates;
- :mod:`.lemma1`: Lemma 1 and Algorithm 1 (the offsets), the Lemma 1 variants;
- :mod:`.theorem2`: Theorem 2's blocks, solves, phase 1, sliding-motion decay and Young weight;
- :mod:`.certificate`: a solution re-checked by :mod:`ismpc_gen.certify` as the record;
- :mod:`.diagnostics`: the closest miss, the hints and the escalation messages;
- :mod:`.search`: the design search (eps points, variants, partition search, refinement,
  settling for the implemented loop);
- :mod:`.algorithm2`: Algorithm 2 as printed and the stage's entry :func:`synthesize`.
"""

from __future__ import annotations

from ..certify import LmiCheck
from . import (
    algorithm2,
    certificate,
    diagnostics,
    lemma1,
    records,
    scaling,
    sdp,
    search,
    theorem2,
)
from .algorithm2 import synthesize
from .lemma1 import LEMMA1_VARIANTS
from .records import Attempt, InvariantSet, Lemma1Certificate, Synthesis, Theorem2Certificate
from .scaling import euler_dt
from .search import EPS_POINTS, YOUNG_GRID
from .theorem2 import DECAY_STEPS, PHASE1_PROGRAMS

__all__ = [
    "Attempt",
    "InvariantSet",
    "Lemma1Certificate",
    "LmiCheck",
    "Synthesis",
    "Theorem2Certificate",
    "euler_dt",
    "synthesize",
] + [
    # the search's tables, and the submodules (their public names are the tests')
    "DECAY_STEPS", "EPS_POINTS", "LEMMA1_VARIANTS", "PHASE1_PROGRAMS", "YOUNG_GRID",
    "algorithm2", "certificate", "diagnostics", "lemma1", "records", "scaling", "sdp", "search",
    "theorem2",
]
