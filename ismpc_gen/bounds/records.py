"""The bounds stage's records (brackets, eps values, per-slab bounds), its constants and
the ``--json`` tree."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ..model import Palm, Slab

MODES = ("certified", "sampled", "explicit")
SPLITS = ("tradeoff", "paper")
SEED = 20240917          # fixed seed of the random multistart points
RANDOM_STARTS = 8        # random IPOPT starts per slab and objective
ASPECT = 8               # largest ratio of relative side lengths of a branch-and-bound box
MAX_SPLITS = 40_000      # branch-and-bound budget (bisections) per sup
PAIR_SPLITS = 5_000      # per certification round of a per-slab pair (a candidate, not a must)
SCREEN_POINTS = 400      # random points screened for extra starts
IPOPT_STARTS = 8         # IPOPT starts besides the operating point and the centre
CHEAP_TOLERANCE = 0.05   # bracket tolerance floor in "sampled" and "explicit" modes
SAMPLED_POINTS = 5       # grid points per dimension in "sampled" mode (vertices included)
TINY_BOX = 1e-6          # relative side below which an infinite enclosure means "unbounded"
#: the enclosures of the upper bounds: "slopes" (the default: the classic forms, and the slope
#: and vertex forms of :mod:`.slopes` on axis-aligned slabs: tighter, much faster on bilinear
#: and multi-scale plants) or "classic" (natural, mean-value, hull, level and monotonicity
#: forms only: the designs of rounds before 5, whose eps differ in the 3rd-5th digit)
CLASSIC = "classic"
ENCLOSURES = (CLASSIC, "slopes")
DEFAULT_ENCLOSURES = "slopes"
ENCLOSURES_ENV = "ISMPC_GEN_ENCLOSURES"   # overrides the default (e.g. for the CLI)


@dataclass(frozen=True)
class Bracket:
    """lower <= true sup <= upper. ``argmax`` is the xbar that attains ``lower``."""

    lower: float
    upper: float
    argmax: tuple[float, ...] | None = None
    seconds: float = 0.0
    evaluations: int = 0          # CasADi/IPOPT function and derivative evaluations
    boxes: int = 0                # interval boxes evaluated by the branch and bound
    converged: bool = True        # False when the budget ran out before the tolerance

    @property
    def gap(self) -> float:
        """Relative gap (upper - lower) / upper (0 when both are 0)."""
        return 0.0 if self.upper == 0 else (self.upper - self.lower) / self.upper


@dataclass(frozen=True)
class EpsValue:
    """One eps used by the design: ``value`` in use, with its bracket and how it was chosen.

    ``method`` is one of "certified", "sampled", "explicit".
    """

    value: float
    lower: float | None
    upper: float | None
    method: str


@dataclass(frozen=True)
class SlabBounds:
    """The brackets of one slab (eq. ``erro1``) and the (eps_f, eps_g) pair used on it.

    Without ``DesignOptions.per_slab_eps`` the pair is the global one (valid on every slab).
    """

    index: int
    error_ratio: Bracket                 # sup ||e|| / ||xbar|| on the slab
    error_abs: Bracket | None            # sup ||e|| on the slab; None for the origin slab
    eps_f: float                         # the per-slab pair used (certified: on the curve)
    eps_g: float                         # 0 for the origin slab; eps_f is eps_f0 there


@dataclass(frozen=True)
class Bounds:
    """The bounds stage's record: per-slab brackets and the eps values the design will use."""

    palm: Palm
    mode: str                            # "certified" | "sampled" | "explicit"
    slabs: tuple[SlabBounds, ...]
    eps_f0: EpsValue
    eps_f: EpsValue
    eps_g: EpsValue
    tradeoff: tuple[tuple[float, float], ...] = ()   # (eps_f, eps_g) points on the curve
    seconds: float = 0.0
    split: str = "tradeoff"              # how (eps_f, eps_g) was chosen: "tradeoff" | "paper"
    weight: float = 0.0                  # R in "minimise eps_f * R + eps_g"
    tolerance: float = 0.01              # relative gap the brackets were computed to
    evaluations: int = 0                 # CasADi evaluations over the whole stage
    workers: int | None = None           # the ``workers`` it ran with (None: all cores)
    reused: int = 0                      # sup and pair tasks served from the BoundsCache
    tasks: int = 0                       # sup and pair tasks of the stage (all of them)
    computed: int = 0                    # tasks run here (branch and bound): tasks - reused
    enclosures: str = DEFAULT_ENCLOSURES  # the upper bounds' forms (see ENCLOSURES)

# =============================================================================== JSON

def _br(b: Bracket | None) -> dict | None:
    return None if b is None else {"lower": float(b.lower), "upper": float(b.upper)}


def _ev(e: EpsValue) -> dict:
    return {"value": float(e.value), "lower": None if e.lower is None else float(e.lower),
            "upper": None if e.upper is None else float(e.upper), "method": e.method}


def _floats(a) -> list:
    return [_floats(v) for v in a] if isinstance(a, (list, tuple, np.ndarray)) and np.ndim(a) \
        else float(a)


def slab_to_dict(slab: Slab, sb: SlabBounds) -> dict:
    """One slab entry of the ``--json`` tree (design.json reuses it).

    Parameters
    ----------
    slab
        The PALM slab (eq. ``pls``, ``par3``): its matrices and its degenerate ellipsoid.
    sb
        Its brackets (eq. ``erro1``).

    Returns
    -------
    dict
        ``lower, upper, theta, operating_point, contains_origin, A, B, C, Q, f`` and
        ``error_ratio``/``error_abs`` as ``{"lower", "upper"}`` (``error_abs`` None on the
        origin slab); plain Python floats and lists. A cell adds ``cuts``: its added
        directions' intervals ``{"index", "lower", "upper"}`` (xbar index).
    """
    cut = {"cuts": [{"index": int(j), "lower": float(a), "upper": float(b)}
                    for j, a, b in slab.cuts]} if slab.cuts else {}
    return {
        **cut,
        "lower": float(slab.lower),
        "upper": float(slab.upper),
        "theta": _floats(np.asarray(slab.theta, dtype=float)),
        "operating_point": _floats(np.asarray(slab.operating_point, dtype=float)),
        "contains_origin": bool(slab.contains_origin),
        "A": _floats(np.asarray(slab.A, dtype=float)),
        "B": _floats(np.asarray(slab.B, dtype=float)),
        "C": _floats(np.asarray(slab.C, dtype=float)),
        "Q": _floats(np.asarray(slab.Q, dtype=float)),
        "f": float(slab.f),
        "error_ratio": _br(sb.error_ratio),
        "error_abs": _br(sb.error_abs),
    }


def bounds_to_dict(bounds: Bounds) -> dict:
    """The ``ismpc-gen bounds SPEC --json`` tree.

    Parameters
    ----------
    bounds
        The stage's result.

    Returns
    -------
    dict
        ``{"region": {"lower", "upper"}, "slabs": [...], "bounds": {"eps_f0", "eps_f",
        "eps_g"}}`` with the region over xbar = [x; u], one :func:`slab_to_dict` entry per
        slab and each eps as ``{"value", "lower", "upper", "method"}`` (the keys design.json
        carries). Plain Python types only.
    """
    palm = bounds.palm
    by_index = {sb.index: sb for sb in bounds.slabs}
    return {
        "region": {"lower": _floats(np.asarray(palm.lower, dtype=float)),
                   "upper": _floats(np.asarray(palm.upper, dtype=float))},
        "slabs": [slab_to_dict(s, by_index[s.index]) for s in palm.slabs],
        "bounds": {"eps_f0": _ev(bounds.eps_f0), "eps_f": _ev(bounds.eps_f),
                   "eps_g": _ev(bounds.eps_g)},
    }
