"""Independent interval proof of the PALM error bounds, from ``system.dynamics`` alone.

:mod:`ismpc_gen.certify` re-checks every LMI of a design.json, but the eps those LMIs use are
numbers in the same file. This module proves them again from the model text: it re-parses
``system.parameters`` and ``system.dynamics`` with the project's safe parser, re-derives the
PALM (eq. ``pls``) and the slab ellipsoids (eq. ``par3``) and proves, slab by slab, by interval
branch and bound in outward-rounded ball arithmetic (python-flint ``arb``)::

    ||e_i(xbar)||_2 <= a_i ||xbar||_2 + b_i   on  {sigma_i <= theta^T xbar <= sigma_i+1} ∩ X×U

with ``e_i = f(x, u) - A_i x - B_i u - C_i`` (eq. ``erro1``) of the *stored* A_i, B_i, C_i and
``(a_i, b_i) = certificate.theorem2.eps[i]``, the pair the LMIs used. It imports no solver, no
CasADi and none of the bounds or synthesis stages: only SymPy, NumPy, python-flint and the
expression parser.

What is proved, exactly
-----------------------
The model is the parsed SymPy expression. Every floating-point constant in it (and every stored
matrix entry) is converted to the exact rational it denotes, so all symbolic work (subtracting
the affine model, expanding polynomials, differentiating) is exact, and every constant enters
the interval evaluation as an exact value or an outward-rounded ball (pi, e, p/q).

On a sub-box ``B`` of the slab the claim is decided by, whichever succeeds:

- *direct form*: ``ub ||e(B)|| - a lb ||B|| - b <= 0``, with ``e(B)`` the intersection of the
  natural interval extension and the mean-value (centred) form ``e(c) + J_e(B)(B - c)``;
- *origin slab* (``b = 0``, ``e_0(0) = 0`` checked exactly): the mean-value form
  ``e_0(xbar) = int_0^1 J_e(s xbar) ds xbar`` gives ``||e_0(xbar)|| <= sup_{xi in hull(B u {0})}
  ||J(xi) - [A_0 B_0]||_F ||xbar||``; the box is decided if that sup is ``<= a``;
- *level form* (``a, b >= 0``): ``g = ||e||^2 - (a ||xbar|| + b)^2 <= 0`` on ``B`` (no
  division; P = ``||e||^2 - a^2 ||xbar||^2 - b^2`` expanded exactly when e is polynomial, its
  natural extension intersected with its mean-value form, the gradient's with the exact
  Hessian's), with the *monotonicity test*: where the gradient enclosure of g has one sign in
  x_j on the whole of ``B``, sup g over ``B`` is its sup over the face x_j = hi_j (lo_j), and the
  claim proved on the whole face (any of these forms, no slab pruning) holds on ``B``.

Sub-boxes whose ``theta^T xbar`` enclosure misses the slab are pruned; the rest are bisected
along the coordinate of the largest smear (``width x ||column of J_e||``), best box first, up to
``budget`` boxes per slab. When that budget is spent with boxes left, the same search goes on
(the adaptive budget): ``GROWTH`` x the boxes per round while a round cuts the undecided count
or the worst box's bound, up to ``max_boxes`` (``certify --max-boxes``). A box left undecided
is a failure, never rounded up, and its row says how many boxes were spent and left, how close
the eps are to the sup, and what to do; a box centre that violates the claim in rigorous
arithmetic is a counterexample (the claim is false).

Rows (``certify.LmiCheck``): ``proof.partition`` (None), ``proof.palm`` (slab i: A/B/C re-derived
at the operating point, Q/f and lower/upper from the breakpoints), ``proof.eps`` (slab i: the
pair used is proved; value = the largest relative slack over the decided boxes, <= 0, or the
attained relative shortfall / the undecided box's bound when it fails).
"""

from __future__ import annotations

from .branch import (  # noqa: F401  (the budget's constants)
    DEFAULT_BUDGET,
    DEFAULT_MAX_BOXES,
    GROWTH,
    STALL,
    BoundResult,
    Prover,
    SlabTask,
    prove_bound,
)
from .excluded_rows import (  # noqa: F401  (the tests' rows left out of the error channel)
    ROUNDING_RESIDUAL,
    _affine_residual,
    _rounding_covered,
)
from .level_form import LEVEL_TERMS  # noqa: F401
from .palm import PALM_RTOL, RecordPalm, palm_checks, palm_from_record  # noqa: F401
from .record import check_max_boxes, design_proof, prove_design, suggested_max_boxes
from .tape import _ball, _hi, _lo, _mag, _norm_up, _Tape, exact  # noqa: F401  (arb helpers)

__all__ = [
    "BoundResult",
    "Prover",
    "RecordPalm",
    "SlabTask",
    "check_max_boxes",
    "design_proof",
    "exact",
    "palm_checks",
    "palm_from_record",
    "prove_bound",
    "prove_design",
    "suggested_max_boxes",
]

#: The level form and the monotonicity test (see :class:`~.level_form.LevelForm`): read from
#: here by every new prover, so that switching it off on the package takes effect.
LEVEL_FORM = True
