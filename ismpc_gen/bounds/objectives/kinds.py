"""The sups of :mod:`ismpc_gen.bounds.objectives` by kind ("ratio", "abs", "pair"), over xbar
or in slab coordinates, and :func:`make_objective`."""

from __future__ import annotations

import numpy as np

from ...model import Palm
from ..enclosure import Enclosure
from ..geometry import Region
from ..records import DEFAULT_ENCLOSURES
from .base import Objective
from .error_norm import ErrorNorm
from .error_ratio import ErrorRatio
from .pair_excess import PairExcess
from .slab_coordinates import SlabCoordinates


class SlabErrorRatio(SlabCoordinates, ErrorRatio):
    """:class:`ErrorRatio` in slab coordinates."""


class SlabErrorNorm(SlabCoordinates, ErrorNorm):
    """:class:`ErrorNorm` in slab coordinates."""


class SlabPairExcess(SlabCoordinates, PairExcess):
    """:class:`PairExcess` in slab coordinates."""


#: kind -> (the class over xbar, the class in slab coordinates)
OBJECTIVES: dict[str, tuple[type, type]] = {
    "ratio": (ErrorRatio, SlabErrorRatio),
    "abs": (ErrorNorm, SlabErrorNorm),
    "pair": (PairExcess, SlabPairExcess),
}


def make_objective(palm: Palm, enc: Enclosure, region: Region, kind: str, a: float = 0.0,
                   b: float = 0.0, enclosures: str = DEFAULT_ENCLOSURES) -> Objective:
    """The objective of one sup (``kind`` "ratio", "abs" or "pair", the latter with its pair
    (a, b)): in slab coordinates for a theta with several non-zero entries, else in xbar.
    ``enclosures`` "slopes" adds the slope and vertex forms (axis-aligned slabs; see
    :data:`~.records.ENCLOSURES`)."""
    mixed = int(np.count_nonzero(np.asarray(region.slab.theta, dtype=float))) > 1
    cls = OBJECTIVES[kind][1 if mixed else 0]
    obj = cls(palm, enc, region, a, b) if kind == "pair" else cls(palm, enc, region)
    obj.slopes = enclosures == "slopes" and not obj.mixed
    return obj
