"""The spec text a design record carries (``system.spec``): parsed once per text, the spec's
own box, and how the record's box relates to it (the region fallback's or search's scale).

Like :mod:`ismpc_gen.design` it imports no stage at module level (the spec stage is imported
lazily by :func:`record_spec`), so the independent checker can use it.
"""

from __future__ import annotations

import functools
from typing import Any

import numpy as np

from .design import lookup, lookup_or

# ----------------------------------------------------------------------------- the spec text

@functools.lru_cache(maxsize=16)
def record_spec(text: str):
    """The :class:`~ismpc_gen.spec.Spec` of a record's spec text (``system.spec``), parsed
    once per text (the spec stage is imported here, lazily)."""
    from .spec import parse_spec

    return parse_spec(text, origin="design.json system.spec")


def spec_box(tree: Any):
    """The spec's own box ``(lower, upper)`` over xbar, from the spec text the record carries
    (``system.spec``); None when the record carries none or it does not parse."""
    text = lookup_or(tree, "system.spec")
    if not isinstance(text, str):
        return None
    try:
        sp = record_spec(text)
    except Exception:  # noqa: BLE001 - a damaged text is judged by derived.spec_rows
        return None
    return np.asarray(sp.lower, float), np.asarray(sp.upper, float), sp


def region_scale(tree: Any) -> float | None:
    """``s`` with region = s x the spec's box (about the origin, one s for every variable),
    from the record's region and its spec text; None when it is not such a box."""
    got = spec_box(tree)
    if got is None:
        return None
    lo_s, hi_s, _ = got
    try:
        lo = np.asarray(lookup(tree, "region.lower"), float)
        hi = np.asarray(lookup(tree, "region.upper"), float)
    except (KeyError, TypeError, ValueError):
        return None
    if lo.shape != lo_s.shape or hi.shape != hi_s.shape:
        return None
    ratios = np.concatenate([lo / lo_s, hi / hi_s])
    s = float(np.median(ratios))
    if not (np.all(np.isfinite(ratios)) and s > 0.0
            and float(np.max(np.abs(ratios - s))) <= 1e-12 * s):
        return None
    return 1.0 if abs(s - 1.0) <= 1e-12 else s


def scaled_region(tree: Any) -> tuple[float, str] | None:
    """``(s, how)`` when the record's box is the spec's scaled by ``s < 1`` (how: "the region
    fallback" or "the region search", from the spec's own ``design.region``), None when it is
    the spec's own box or cannot be compared (then :func:`ismpc_gen.derived.spec_rows` refuses
    the record). Both follow from comparing ``region`` with the spec text the record carries
    (``system.spec``), never from provenance."""
    s = region_scale(tree)
    if s is None or s >= 1.0:
        return None
    from .options import REGION_FALLBACK

    sp = spec_box(tree)[2]
    how = "the region fallback" if sp.design.region == REGION_FALLBACK else "the region search"
    return s, how
