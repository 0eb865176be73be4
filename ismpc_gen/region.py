"""Region search (``[design] region = "search"`` or ``ismpc-gen design --region-search``).

The rule, stated once: the box X x U of the spec is scaled **uniformly** about the origin,
``[s lower, s upper]`` on every state and input, with the partition scaled with it
(breakpoints and operating points times s, so ``slabs = N`` stays N uniform slabs); the search
finds the largest s in (0, 1] for which the design search (bounds in the spec's mode, then
:func:`ismpc_gen.pipeline.synthesize`) returns a design certified for the plant. It probes
s = 1 first, then bisects (s = 1/2, then halving the bracket) until the bracket is within 5 %
or ``probes`` probes are spent. Monotonicity in s is not proved (a smaller box has smaller
errors but other slabs), so the result is the largest *probed* s that designs; every probe is
one row. Deterministic for a given spec.

The region **fallback** (``region = "fallback"``, the default) runs only when the spec's own box
has no certified design. The closest miss there tolerates a fraction k of its eps; the PALM
errors shrink with the box (quadratically bounded nonlinearities: eps_f and eps_g scale with s),
so the fallback probes the box scaled by s0 = 2^ceil(log2 k), clamped to
[:data:`FALLBACK_FLOOR`, 1/2], then halves it while the probes fail, down to the floor.
Measured on the corpus: most plants designed at 2^ceil(log2 k), but k does not predict the
scale smoothly (:func:`fallback_scales`), and a search that re-probes s = 1 and bisects spent
its time on failing probes. Below the floor the certified set is a linearisation-sized
neighbourhood of the origin, so the fallback does not go there on its own (a smaller box in the
spec, or ``region = "search"``, does). A designed scale then grows (up to 1/2, never to a
scale already probed) while the last design holds at :data:`GROW_MARGIN` times its eps or, with
``design.budget`` > 0, while time is left, straight to the largest scale its margin allows
(:func:`grow_scale`); of the designed probes, the one whose certified set
meets the states' axes furthest out is kept (the largest product of the states' axis intercepts
``sqrt(level / P_kk)``, a proxy of the set's size, not its volume).
Deterministic for a given spec; every probe, the spec's box first, is one row.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass, replace

from .errors import InfeasibleError, tolerated
from .progress import SILENT, Progress

RULE = "uniform"
#: The smallest scale the fallback probes on its own (1/16 of every half-width).
FALLBACK_FLOOR = 1.0 / 16.0
#: A fallback design whose Theorem 2 holds at this many times its eps is tried at twice the
#: scale (the errors grow at least linearly with the box), up to 1/2 (1 failed already).
GROW_MARGIN = 2.0


@dataclass(frozen=True)
class Probe:
    """One probe of the region search."""

    scale: float
    result: str                                # "designed" or why not
    #: the certified set's extent along each variable, the others free (designed probes):
    #: every start of the set has |xbar_k| <= extent[k] (:func:`set_extent`)
    extent: tuple[float, ...] | None
    slabs: int | None
    seconds: float = 0.0

    def record(self) -> dict:
        return {"scale": self.scale, "result": self.result, "slabs": self.slabs,
                "extent": None if self.extent is None else list(self.extent)}

    def line(self) -> str:
        s = f"region x{self.scale:.4g}: {self.result}"
        if self.extent is not None:
            s += " | set extent " + ", ".join(f"{v:.3g}" for v in self.extent)
        return s


def set_extent(inv) -> tuple[float, ...]:
    """Per variable, the extent of ``{xbar : xbar^T P xbar <= level}`` (the others free):
    ``sqrt(level (P^-1)_kk)``, a bound on ``|xbar_k|`` over the set, attained. (The search's
    ``max_abs`` is the axis intercept ``sqrt(level / P_kk)``, no bound.)"""
    import numpy as np

    d = np.diag(np.linalg.inv(np.asarray(inv.P, dtype=float)))
    return tuple(float(math.sqrt(max(float(inv.level), 0.0) * v)) for v in d)


def scaled_spec(spec, s: float):
    """The spec with its box and partition scaled by s about the origin (the rule above)."""
    lo = tuple(float(s * v) for v in spec.lower)
    hi = tuple(float(s * v) for v in spec.upper)
    bps = tuple(float(s * b) for b in spec.breakpoints)
    ops = tuple(tuple(float(s * v) for v in op) for op in spec.operating_points)
    des = replace(spec.design, offsets=None if spec.design.offsets is None else tuple(
        tuple(float(s * v) for v in d) for d in spec.design.offsets))
    dirs = tuple((j, tuple(float(s * v) for v in b)) for j, b in spec.directions)
    return replace(spec, lower=lo, upper=hi, breakpoints=bps, operating_points=ops, design=des,
                   directions=dirs)


def _tagged(rows, s: float) -> tuple:
    """A probe's design-search rows, each tagged with the probe's box scale s."""
    return tuple(replace(a, box_scale=s) for a in rows)


def _probe(spec, s: float, progress: Progress, design_box):
    """Design on the box scaled by s: (Synthesis or None, its Probe row, its attempt rows).

    ``design_box(spec, progress)`` runs the pipeline's bounds and design search on one spec
    (:func:`ismpc_gen.pipeline.design_box`): ``(bounds, synthesis)``, or InfeasibleError."""
    t0 = time.perf_counter()
    sp = scaled_spec(spec, s) if s != 1.0 else spec
    try:
        b, syn = design_box(sp, progress)
    except InfeasibleError as exc:
        return None, Probe(s, f"no certified design ({exc.message.split(':')[0]})", None, None,
                           time.perf_counter() - t0), _tagged(exc.attempt_rows, s)
    if b.mode != "certified":
        return None, Probe(s, f"designed on {b.mode} eps (not certified for the plant)", None,
                           len(syn.bounds.palm.slabs), time.perf_counter() - t0), \
            _tagged(syn.attempt_rows, s)
    hw = None if syn.invariant_set is None else set_extent(syn.invariant_set)
    return syn, Probe(s, "designed", hw, len(syn.bounds.palm.slabs), time.perf_counter() - t0), \
        _tagged(syn.attempt_rows, s)


def _with_rows(syn, tried: list, **kw):
    """``syn`` carrying every probe's design-search rows (``tried``, in probe order)."""
    return replace(syn, attempt_rows=tuple(tried), attempts=tuple(a.line() for a in tried),
                   **kw)


def search_region(spec, *, design_box, progress: Progress = SILENT, probes: int = 7):
    """Largest uniform scale s of the spec's box with a design certified for the plant.

    ``design_box`` designs one box (:func:`_probe`); the pipeline driver passes it
    (:func:`ismpc_gen.pipeline.search_region`).

    With ``design.region_objective = "<variable>"`` the result is instead the designed probe
    whose certified set meets that variable's axis furthest out (its axis intercept
    ``sqrt(level / P_kk)``, the other variables 0; the probes are the same: the largest box
    does not always give the largest set).

    Returns
    -------
    (Synthesis, tuple of Probe)
        The design at the largest designed probe and every probe in order.

    Raises
    ------
    InfeasibleError
        When no probe designs; its ``attempts`` are the probe rows.
    """
    rows: list[Probe] = []
    tried: list = []
    best = None
    designed: list = []
    lo, hi = 0.0, 1.0
    s = 1.0
    for _ in range(probes):
        progress.log(f"region search: probing scale {s:.4g}")
        syn, row, att = _probe(spec, s, progress, design_box)
        rows.append(row)
        tried += att
        progress.log("region search: " + row.line())
        if syn is not None:
            best, lo = syn, s
            designed.append((s, syn))
        else:
            hi = s
        if lo > 0 and hi / lo <= 1.05 or lo == 1.0:
            break
        s = 0.5 * (lo + hi) if lo > 0 else 0.5 * hi
        s = float(f"{s:.3g}")
    if best is None:
        raise InfeasibleError(
            f"region search: no design certified for the plant on the box scaled by any of "
            f"{', '.join(f'{r.scale:g}' for r in rows)}",
            hint="Consider more slabs, a partition direction along the nonlinearity, or a "
                 "smaller box", attempts=[r.line() for r in rows], attempt_rows=tried)
    obj = getattr(spec.design, "region_objective", "") or ""
    scale = lo
    if obj:
        names = list(spec.states) + list(spec.inputs)
        k = names.index(obj)
        scale, best = max(designed, key=lambda d: (d[1].invariant_set.max_abs[k]
                                                   if d[1].invariant_set else -1.0, d[0]))
    return _with_rows(best, tried, region_rows=tuple(rows), region_scale=scale), tuple(rows)


def fallback_scales(k: float | None) -> tuple[float, ...]:
    """The scales the fallback probes, in order, until one designs, for a closest miss with
    eps margin ``k``.

    ``2^ceil(log2 k)`` clamped to [FALLBACK_FLOOR, 1/2], then halved down to the floor (k does
    not predict the scale smoothly: quadtank's k was 0.32 on 10 slabs and 0.109 on 21, and
    it designs at 1/8); nothing when k is unknown, zero, or below FALLBACK_FLOOR / 4 (the box
    would have to shrink far below the floor).
    """
    if k is None or not k > FALLBACK_FLOOR / 4.0 or not k < 1.0:
        return ()
    s = min(0.5, max(FALLBACK_FLOOR, 2.0 ** math.ceil(math.log2(k))))
    out = []
    while s >= FALLBACK_FLOOR:
        out.append(s)
        s /= 2.0
    return tuple(out)


def grow_scale(s: float, k: float, probed: dict, spare: bool = False) -> float | None:
    """The next scale the fallback probes above a design at scale ``s`` with eps margin
    ``k``, or None (the growth ends). ``probed`` maps every scale probed so far to whether
    it designed.

    The errors grow at least linearly with the box, so at ``2^j s`` the margin is at most
    ``k / 2^j``: a scale with ``k / 2^j < 1`` cannot succeed and is not probed. The growth
    jumps to the largest scale that can, ``s 2^floor(log2 k)`` (ball_beam: 0.125 at margin
    8.03 -> 0.5, not 0.25 then 0.5), at most 1/2 and below every scale above ``s`` that
    failed (after a failed jump, the next one down, never below ``2 s``); with ``k`` under
    :data:`GROW_MARGIN`, ``2 s`` only while ``spare`` (budget time left). A scale probed
    already ends the growth.

    Examples
    --------
    >>> grow_scale(0.125, 8.03, {1.0: False, 0.125: True})
    0.5
    >>> grow_scale(0.125, 8.03, {1.0: False, 0.125: True, 0.5: False})
    0.25
    >>> grow_scale(0.125, 3.1, {1.0: False, 0.125: True})
    0.25
    >>> grow_scale(0.0625, 8.0, {1.0: False, 0.125: False, 0.0625: True}) is None
    True
    >>> grow_scale(0.125, 1.23, {1.0: False, 0.125: True}) is None
    True
    """
    if k >= GROW_MARGIN:
        j = int(math.floor(math.log2(k)))
    elif spare:
        j = 1
    else:
        return None
    ceiling = min([t for t, ok in probed.items() if not ok and t > s], default=math.inf)
    for i in range(j, 0, -1):
        t = min(0.5, s * 2.0 ** i)
        if t <= s or t >= ceiling:
            continue
        return None if t in probed else t
    return None


def fallback(spec, exc: InfeasibleError, *, design_box, seconds: float,
             progress: Progress = SILENT):
    """A design on a uniformly scaled box after the spec's box had none (``exc``).

    Parameters
    ----------
    spec : the spec whose box failed.
    exc : the design search's InfeasibleError on that box (its ``eps_margin`` sets the scales).
    design_box : designs one box (:func:`_probe`; :func:`ismpc_gen.pipeline.design_box`).
    seconds : time of the failed search (the first row).

    Returns
    -------
    Synthesis
        The design at the scale that designed, with ``region_rows`` (the spec's box first) and
        ``region_scale``.

    Raises
    ------
    InfeasibleError
        ``exc`` itself, its hint extended with what the fallback probed, when no scale designs.
    """
    k = exc.eps_margin
    first = Probe(1.0, "no certified design (closest miss "
                       f"{tolerated(k or 0.0, exc.eps_margin_hi)})", None, None, seconds)
    rows = [first]
    tried = list(exc.attempt_rows)          # every design-search row, the spec's box first
    scales = fallback_scales(k)
    budget = float(spec.design.budget)
    t_start = time.perf_counter()
    designed: list = []

    def probe(s: float, why: str) -> bool:
        progress.log(f"region fallback: probing scale {s:.4g} ({why})")
        syn, row, att = _probe(spec, s, progress, design_box)
        rows.append(row)
        tried.extend(att)
        progress.log("region fallback: " + row.line())
        if syn is not None:
            designed.append((s, syn))
        return syn is not None

    for s in scales:
        if probe(s, "the spec's box has no design"):
            break
    while designed:
        s, syn = designed[-1]
        k_s = syn.eps_scale or 0.0
        spare = budget > 0 and time.perf_counter() - t_start < budget
        t = grow_scale(s, k_s, {r.scale: r.result == "designed" for r in rows}, spare)
        if t is None:
            break
        probe(t, f"the design at {s:.4g} has eps margin {k_s:.3g}")
    if not designed:
        if scales:
            why = ("; the region fallback probed the box scaled by "
                   + ", ".join(f"{r.scale:g}" for r in rows[1:]) + ": no design")
        elif k is not None and k >= 1.0:
            why = ("; the region fallback did not probe: Theorem 2 holds at the full eps, so "
                   "a smaller box (smaller eps) is not what is missing")
        else:
            why = (f"; the region fallback did not probe: the closest miss "
                   f"{tolerated(k or 0.0, exc.eps_margin_hi)}, so the box would have to shrink "
                   f"below {FALLBACK_FLOOR:g} of its size (write a smaller box, or region = "
                   "\"search\")")
        raise InfeasibleError(exc.message, table=exc.table, hint=(exc.hint or "") + why,
                              attempts=exc.attempts + [r.line() for r in rows[1:]],
                              fastest=exc.fastest, eps_margin=k, attempt_rows=tried,
                              eps_margin_hi=exc.eps_margin_hi)
    # the largest box does not always give the largest set: keep the designed probe whose
    # certified set meets the states' axes furthest out (ties: the larger scale)
    s, syn = max(designed, key=lambda d: (_log_volume(d[1]), d[0]))
    return _with_rows(syn, tried, region_rows=tuple(rows), region_scale=s)


def _log_volume(syn) -> float:
    """Sum over the states of log(axis intercept sqrt(level / P_kk)) (the search's
    ``max_abs``: where the set meets each axis, a size proxy, not a bound); -inf without a
    certified set."""
    if syn.invariant_set is None:
        return -math.inf
    n = len(syn.bounds.palm.spec.states)
    return float(sum(math.log(max(a, 1e-300)) for a in syn.invariant_set.max_abs[:n]))
