"""The sups to bracket on one slab, enclosed from above on boxes (ball arithmetic).

One class per sup, named after its function of xbar (:mod:`.error_ratio`, :mod:`.error_norm`,
:mod:`.pair_excess`), on the common part of the three (:mod:`.base`, with the slope forms of
:mod:`.slope_forms`); :mod:`.slab_coordinates` runs them in slab coordinates, and
:mod:`.kinds` picks the class of a kind (:func:`make_objective`).
"""

from __future__ import annotations

from .base import BoxTerms, Objective
from .error_norm import ErrorNorm
from .error_ratio import ErrorRatio
from .kinds import OBJECTIVES, SlabErrorNorm, SlabErrorRatio, SlabPairExcess, make_objective
from .pair_excess import PairExcess
from .slab_coordinates import SlabCoordinates
from .slope_forms import SLOPE_CREDIT, SLOPE_DECAY, SLOPE_GAIN, SLOPE_PROBE, SlopeForms

__all__ = [
    "OBJECTIVES",
    "SLOPE_CREDIT",
    "SLOPE_DECAY",
    "SLOPE_GAIN",
    "SLOPE_PROBE",
    "BoxTerms",
    "ErrorNorm",
    "ErrorRatio",
    "Objective",
    "PairExcess",
    "SlabCoordinates",
    "SlabErrorNorm",
    "SlabErrorRatio",
    "SlabPairExcess",
    "SlopeForms",
    "make_objective",
]
