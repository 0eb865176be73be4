"""Independent, numpy-only re-check of every LMI of a design (Lemma 1, Theorem 2, invariant set).

Nothing here imports cvxpy, the bounds or the synthesis stage: a certificate is re-checked from
plain arrays, either handed over by :mod:`ismpc_gen.synthesis` right after a solve (it never
trusts a solver status) or read back from a ``design.json`` tree by :func:`check_tree`, which
treats the tree as untrusted and walks it with :func:`ismpc_gen.design.lookup` (the record's one
accessor; :mod:`ismpc_gen.design` imports no stage at module level).

Coordinates
-----------
Every matrix handed to this module is in physical coordinates. The LMIs are assembled in the
coordinates the solver used, ``xbar = T z`` with ``T = diag(scaling)`` (the box half-widths),
by an *exact congruence*: each block matrix ``M`` below is ``Gamma^T M_phys Gamma`` for a
block-diagonal nonsingular ``Gamma``, so ``M_phys < 0`` iff ``M < 0`` (Sylvester's law of
inertia); the scaling changes the conditioning the solver sees, never the claim. The margin
``max_eig <= -margin`` is measured on the scaled matrices.

Scaled quantities, for ``T = diag(T_x, T_u)``::

    Abar_z = T_x^-1 [A, B] T,  c_z = T^-1 [C; D],  Q_z = Q T,
    W_z = T^-1 W T^-1,  H_z = T_u^-1 H T^-1,  P_z = T P T,  L_z = T_u^-1 L T_x.

Lemma 1 (eq. ``lemmaf``), with decay rate ``a`` (``Vdot <= -2 a V`` for V = xbar^T W^-1 xbar)::

    origin:  Omega_0 + 2 a W < 0
    slab i:  [[Omega_i + 2 a W - lam_i c_i c_i^T, W Q_i^T - lam_i c_i f_i],
              [*,                                lam_i (1 - f_i^2)     ]] < 0

with ``Omega_i = R1 Abar_i W + R2 H_i + (.)^T``. The slab LMI is the S-procedure for
``Vdot < 0`` on ``{|Q_i xbar + f_i| <= 1}`` written in its dual form (multiplier ``1/lam_i``):
both Schur complements in the last entry coincide, so it is exact, and needs ``|f_i| > 1``
(the slab does not contain the origin).

Theorem 2 (eq. ``lmi2``), ``form = "paper"`` (S = R2^T P), on slab i with ``(eps_f, eps_g)``
and the error channel ``R1 E`` (``E`` = the columns of I_n for the uncertain rows; E = I_n in
the paper)::

    [[Lam_i + eta1 eps_f^2 I - eta3 Q^T Q, P R1 E, P R1 E, P c - eta3 Q^T f, P R2       ],
     [*, E^T R1^T P R1 E - eta1 I,  0,                 0,                      0          ],
     [*, *,  E^T R1^T P R1 E - eta2 I,                 0,                      0          ],
     [*, *,  *,   eta2 eps_g^2 - eta3 (f^2 - 1),                               0          ],
     [*, *,  *,   *,                               -1/2 R2^T P R2                          ]] < 0

and, on the origin slab, ``[[Lam_0 + eta0 eps_f0^2 I, P R1 E, P R2], [*, E^T R1^T P R1 E -
eta0 I, 0], [*, *, -R2^T P R2]] < 0``. ``Lam_i = P Acl_i + Acl_i^T P``.

Theorem 2, ``form = "exact"`` (extension, any S with S_u nonsingular, L = S_u^-1 S_x): along the
sliding motion (eq. ``eqslm``) ``Vdot = xbar^T Lam_i xbar + 2 xbar^T P c_i + 2 xbar^T P (R1 -
R2 L) E e'`` exactly (no Young inequality, so no ``2 P R2 (R2^T P R2)^-1 R2^T P`` term). The
S-procedure with ``||e_A|| <= eps_f ||xbar||``, ``||e_C|| <= eps_g`` and the slab gives::

    [[Lam_i + eta1 eps_f^2 I - eta3 Q^T Q, P Pi E, P Pi E, P c - eta3 Q^T f],
     [*, -eta1 I, 0, 0], [*, *, -eta2 I, 0], [*, *, *, eta2 eps_g^2 - eta3 (f^2 - 1)]] < 0,

``Pi = R1 - R2 L``; on the origin slab ``[[Lam_0 + eta0 eps_f0^2 I, P Pi E], [*, -eta0 I]] < 0``.
With ``S = R2^T P`` one has ``P Pi = R1 (P_xx - P_xu P_uu^-1 P_ux)``, which is what the paper's
proof over-bounds, so for the same surface ``S = R2^T P`` the ``exact`` check accepts every
design the ``paper`` check accepts (and more). Synthesis in ``exact`` form uses ``S = [0, I]``
instead (so ``s`` is the input error and the implication does not carry over); either way the
check that is stored is the one re-done here.

Why splitting the error is sound: any ``e`` with ``||e|| <= eps_f ||xbar|| + eps_g`` is
``e_A + e_C`` with ``e_A = e eps_f ||xbar|| / (eps_f ||xbar|| + eps_g)``, ``||e_A|| <= eps_f
||xbar||``, ``||e_C|| <= eps_g``; and ``e = E e'`` with ``||e'|| = ||e||`` when the other rows of
``e`` vanish identically on the box.

Invariant set (extension of Remark 3.1): ``{xbar : xbar^T P xbar <= level}`` lies in the box iff
``level (P^-1)_kk <= h_k^2`` for every axis k (``h_k`` the smaller distance from 0 to a face),
i.e. ``[[P / level, e_k], [e_k^T, h_k^2]] >= 0``, checked here (scaled) as a non-strict LMI.

Record checks (:func:`check_tree`). The blocks above are only as good as the numbers put into
them, and a design.json carries those numbers itself. So every number that decides pass/fail is
also checked against the record it must agree with: the margin (``>= MARGIN_FLOOR``) and decay
rate (``>= 0``); Lemma 1 is built from the *stored gains* (``H_i := K_i W``); the eps of
Theorem 2 against ``bounds`` (their certified upper ends in mode "certified", and the attained
lower ends of the sups as necessary conditions, a warning for explicit or sampled eps); the
uncertain rows (rows left out must be affine and exact on every slab); ``Cbar_0 = 0``; the
partition the controller runs on against eq. ``par3``; Theorem 1's gamma, delta, alpha_i and
upsilon_i (eqs. ``cont``, ``errd``). What stays out of reach without the model: that the
stored A_i, B_i, C_i are the PALM of ``system.dynamics`` (eq. ``pls``), and that the attained
and certified brackets were computed from it (re-run ``ismpc-gen bounds`` for that).
"""

from __future__ import annotations

from ..checks import LmiCheck
from .blocks import (  # noqa: F401  (and the private helpers synthesis and implemented use)
    Block,
    _scaled_slab,
    _selector,
    cell_entry,
    check_blocks,
    invariant_blocks,
    lemma1_blocks,
    max_eig,
    other_rows,
    theorem2_blocks,
    young_weight,
)
from .eps import EPS_KEYS, PAIR_BY_PROOF, brackets_cover, slab_radii  # noqa: F401
from .records import MARGIN_FLOOR, RTOL  # noqa: F401
from .tree import check_tree, lmi_groups, prove

__all__ = [
    "LmiCheck",
    "check_blocks",
    "check_tree",
    "invariant_blocks",
    "lemma1_blocks",
    "lmi_groups",
    "max_eig",
    "prove",
    "theorem2_blocks",
    "young_weight",
]
