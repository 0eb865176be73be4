"""Approximation-error bounds of the PALM (paper eq. ``erro1``).

For the origin slab, eps_f0 >= sup ||e_0(xbar)|| / ||xbar||. For the other slabs j, a pair
(eps_f, eps_g) with ||e_j(xbar)|| <= eps_f ||xbar|| + eps_g on every slab. All sups are over the
slab intersected with the box, with ``e_i(xbar) = f(x, u) - A_i x - B_i u - C_i``.

- lower bounds: CasADi + IPOPT maximisation, multistart from the vertices, the operating point,
  the slab centre and seeded random points; the best point is re-evaluated in ball arithmetic
  (python-flint ``arb``) and the lower end of that enclosure is reported;
- upper bounds: interval branch and bound in ``arb`` ball arithmetic, with the mean-value
  (centred) form against the dependency effect. On the origin slab the ratio's singularity at 0
  is handled through ``e_0(xbar) = int_0^1 (J(t xbar) - [A_0 B_0]) dt . xbar``: on a box X,
  ``||e_0||/||xbar|| <= sup_{z in hull(X u {0})} ||J(z) - [A_0 B_0]||_2`` (matrix 2-norm enclosed
  by min(Frobenius, sqrt(||.||_1 ||.||_inf))), which needs ``f(0) = 0`` (Assumption 2.1);
- the (eps_f, eps_g) trade-off curve by cutting planes: the valid set
  ``{(a, b) >= 0: ||e(xbar)|| <= a ||xbar|| + b on every slab}`` is convex; an LP in (a, b)
  solved by piqp keeps one cut per known point, CasADi supplies the most violated point for the
  current (a, b), and the chosen pair is certified by a branch and bound of
  ``max(||e|| - a ||xbar|| - b) <= 0`` after adding a small margin to b (on one slab, a run that
  ends its budget with the excess still bounded by U > 0 certifies b + U instead);
- two tests settle the boxes of a flat maximum (e.g. a bilinear error, largest along a whole
  side of the slab): the monotonicity test (where the enclosure of d objective / dx_j over a box
  has one sign, the box is replaced by its face ``x_j = hi_j`` or ``lo_j``: the sup is there), for
  an axis-aligned slab; and, for the ratio sups, the level test ``||e||^2 - t^2 ||xbar||^2 <= 0``
  at ``t = best * (1 + tol / 2)`` (a mean-value form without the division). Measured on the
  boost converter's five slabs: 70 s of bounds became 17 s.

The slope forms (``enclosures = "slopes"``, the default, :mod:`.slopes`; "classic" keeps the
forms above alone, as designs made before round 5 were): on an axis-aligned slab, the
slopes of e about the operating point p (``e(x) = e(p) + S (x - p)``, S an interval matrix
over the box, evaluated forward along the tape with each product's slope charged to the
factor that keeps it narrow) give ``||e|| / ||xbar|| <= ||S_P||_2 + tau / ||xbar||_low`` (P
the coordinates where ``p_j = 0``; the matrix norm by a Collatz-Wielandt bound), and, because
``sup_{s in S} ||s (x - p) + e(p)||`` is convex in x, the vertex form: ``||e|| - a ||xbar||``
and ``||e|| / ||xbar||`` bounded by their values at the box's vertices (``||xbar|| >=
omega^T xbar`` for a unit omega). A bilinear error such as the glucose model's ``(x - x0) g``
is then bounded by its sup on the whole slab (classic: off by the ratio of the box's ends,
and 40 000 bisections leave 5-10 % gaps). The slope forms only lower the classic bounds (the
minimum is taken) and do not steer the bisections (the classic bound does); a sup where they
stop paying tries them on every 16th box only (``SLOPE_CREDIT``, ``SLOPE_DECAY``).

Choice of the pair (``eps_split = "tradeoff"``): minimise ``a * R + b`` on the valid set with
``R = sup||e|| / sup(||e||/||xbar||)`` over the non-origin slabs (so the objective is
``a / amax + b / bmax`` up to a factor, and the chosen pair is never worse in it than the paper's
split ``(amax/2, bmax/2)``, which lies on ``a / amax + b / bmax = 1``). ``R`` can be overridden
by a ``DesignOptions.eps_weight`` field when the spec has one. ``eps_split = "paper"`` takes the
paper's half/half split (eq. ``norm11``/``re``) of the two certified sups.

Any partition direction theta. With one non-zero entry the slab is a box and the branch and
bound runs on it. With several, the sup is over
the polytope box ∩ slab:

- the branch and bound runs in slab coordinates (:class:`SlabFrame`): ``y_k = theta^T xbar`` for a
  pivot k, the other coordinates unchanged, f substituted symbolically, so the slab is a side of
  the y-box and the one cut left is the box bound on ``xbar_k``; nodes that miss the cut are
  pruned and the others shrunk to the bounding box of node ∩ cut;
- on a node that only meets the cut, the mean-value forms expand around a point of node ∩ cut
  and take their linear part over node ∩ cut exactly (LP duality, :meth:`Objective.lin_sup`),
  and ``||xbar||`` is bounded below by the distance from 0 to node ∩ slab (a dual bound,
  :func:`dist_low_bound`); every one of these is evaluated in ball arithmetic or rounded up by an
  a-priori rounding-error bound;
- coordinates the slab does not involve and e does not depend on are fixed where ``|xbar_j|`` is
  smallest (:func:`inert_coordinates`); the coordinate to bisect is the one of largest influence.

An infinite upper bound never counts as converged: boxes with an infinite bound are split
depth-first, and the sup is reported unbounded (naming the point) only when the enclosure stays
infinite on a box ``TINY_BOX`` of the slab's size that meets the slab.

Each (slab, sup) bracket is an independent work item (:class:`SupTask`: the palm as bytes, the
slab region, the seed), run by an :mod:`ismpc_gen.executor` (``workers``; the same floats, in the
same order, from any executor). Workers rebuild the tapes and solvers from the bytes.

Per-slab cache (:class:`BoundsCache`): a work item's result is a function of its content only
(the dynamics, the box, theta, the slab's sigma range, operating point and A, B, C, the mode,
the tolerance and the kind of sup; not the slab's position), and its seed is derived from that
content too. So the design search's refinements and the region search reuse every unchanged
slab's brackets and pairs, and get exactly the floats of a fresh run. The process-wide default
is in memory and backed by a directory of JSON files, one per work item, shared by later
processes (:func:`default_directory`: ``$ISMPC_GEN_CACHE_DIR``, else the user's cache directory
``$XDG_CACHE_HOME/ismpc-gen/bounds`` or ``~/.cache/ismpc-gen/bounds``;
``ISMPC_GEN_CACHE_DIR=""`` keeps it in memory). Each worker writes its result there as soon as
it finishes, so an interrupted run loses none of its finished sups, and the next run resumes
(and says so).

Progress: a running branch and bound reports its slab, sup, bracket and boxes per second
about once a second (:func:`ismpc_gen.executor.report`, from the pool's workers too); the
stage shows the slowest running sup in its progress task, and logs each bracket's time and
rate.

Cost: in "sampled" and "explicit" modes the brackets only inform the report, so they use a
tolerance of at least ``CHEAP_TOLERANCE`` and skip the trade-off curve.

Layout (one module per concern; this package re-exports the names other modules and the
tests use):

- :mod:`.records`: the constants, the records (:class:`Bracket`, :class:`EpsValue`,
  :class:`SlabBounds`, :class:`Bounds`) and the ``--json`` tree;
- :mod:`.enclosure`: ball arithmetic (outward rounding, sharp function extensions), the
  expression tape :class:`ArbTape`, :class:`Enclosure` and the slab coordinates
  :class:`SlabFrame`;
- :mod:`.geometry`: :class:`Region` (slab ∩ box) and the certified geometry on it;
- :mod:`.objectives`: the sups as classes, :class:`ErrorRatio` (``||e|| / ||xbar||``),
  :class:`ErrorNorm` (``||e||``) and :class:`PairExcess` (``||e|| - a ||xbar|| - b``), on a
  common :class:`Objective`, in slab coordinates for a mixed theta (:func:`make_objective`);
- :mod:`.slopes`: the slope tape, the certified matrix norm and the vertex form;
- :mod:`.local`: SymPy -> CasADi and the IPOPT multistart (:class:`Maximiser`);
- :mod:`.branch`: :func:`branch_and_bound` and :func:`bracket`;
- :mod:`.tradeoff`: the cutting-plane trade-off curve and the certified pair;
- :mod:`.tasks`: the picklable work items and their worker entries;
- :mod:`.cache`: :class:`BoundsCache`;
- :mod:`.reuse`: the ``bounds --json`` file, its checked reuse by ``design --bounds FILE``, and
  the warning for eps too large to use (:func:`scale_warnings`);
- :mod:`.stage`: :func:`compute_bounds`.

CasADi, piqp and flint objects never leave this package.
"""

from .branch import BnbResult, bracket, branch_and_bound
from .cache import (
    CACHE_ENV,
    CACHE_VERSION,
    BoundsCache,
    cache_location,
    default_cache,
    default_directory,
    palm_content,
    sup_identity,
)
from .enclosure import ArbTape, Enclosure, SlabFrame, ball, round_down, round_up
from .geometry import (
    Region,
    dist_low_bound,
    hyper_point,
    inert_coordinates,
    shrink_box,
    slab_region,
)
from .local import Maximiser, casadi_lower, start_points, to_casadi
from .objectives import (
    OBJECTIVES,
    ErrorNorm,
    ErrorRatio,
    Objective,
    PairExcess,
    SlabCoordinates,
    make_objective,
)
from .records import (
    ASPECT,
    CHEAP_TOLERANCE,
    DEFAULT_ENCLOSURES,
    ENCLOSURES,
    ENCLOSURES_ENV,
    IPOPT_STARTS,
    MAX_SPLITS,
    MODES,
    PAIR_SPLITS,
    RANDOM_STARTS,
    SAMPLED_POINTS,
    SCREEN_POINTS,
    SEED,
    SPLITS,
    TINY_BOX,
    Bounds,
    Bracket,
    EpsValue,
    SlabBounds,
    bounds_to_dict,
    slab_to_dict,
)
from .reuse import (
    BOUNDS_SCHEMA,
    EPS_SCALE_LIMIT,
    bounds_file_dict,
    bounds_from_file,
    check_bounds_file,
    scale_warnings,
)
from .stage import compute_bounds
from .tasks import PairTask, Problem, SupTask, run_pair, run_sup
from .tradeoff import PairPoints, certify_pair, lp_pair, trace_curve, tradeoff_weight

__all__ = ["Bracket", "Bounds", "BoundsCache", "EpsValue", "SlabBounds", "bounds_to_dict",
           "compute_bounds", "default_cache", "slab_to_dict", "BOUNDS_SCHEMA", "EPS_SCALE_LIMIT",
           "bounds_file_dict", "bounds_from_file", "check_bounds_file", "scale_warnings",
           "cache_location", "default_directory", "DEFAULT_ENCLOSURES", "ENCLOSURES",
           "ENCLOSURES_ENV"] + [
    # internals, public for the tests and the benchmarks
    "ASPECT", "ArbTape", "BnbResult", "CACHE_ENV", "CACHE_VERSION", "CHEAP_TOLERANCE",
    "Enclosure", "ErrorNorm", "ErrorRatio", "IPOPT_STARTS", "MAX_SPLITS", "MODES", "Maximiser",
    "OBJECTIVES", "Objective", "PAIR_SPLITS", "PairExcess", "PairPoints", "PairTask",
    "Problem", "RANDOM_STARTS", "Region", "SAMPLED_POINTS", "SCREEN_POINTS", "SEED", "SPLITS",
    "SlabCoordinates", "SlabFrame", "SupTask", "TINY_BOX", "ball", "bracket",
    "branch_and_bound", "casadi_lower", "certify_pair", "dist_low_bound", "hyper_point",
    "inert_coordinates", "lp_pair", "make_objective", "palm_content", "round_down", "round_up",
    "run_pair", "run_sup", "shrink_box", "slab_region", "start_points", "sup_identity",
    "to_casadi", "trace_curve", "tradeoff_weight"]
