"""Steps 3 and 4 of :mod:`ismpc_gen.implemented`: the implemented-loop level at one sample
time (the continuous-time argument at ``dt = 0``, the sampled-data one at ``dt > 0``), its
conclusion, and the largest sample time found to hold."""

from __future__ import annotations

import math
from dataclasses import dataclass

from .loopdata import LoopData
from .s_recursion import _s_bound
from .sampled_state import SampledBounds, sampled_bounds


@dataclass(frozen=True)
class LoopLevel:
    """The implemented-loop certificate at one sample time (0 = continuous-time update)."""

    dt: float
    s_max: float        # sup ||s_k|| at the samples (the continuous limit: sup ||s(t)||)
    rho: float          # sup ||R2 S_u^-1 s||_P
    level: float        # c_impl: starts with V <= level are certified (0 when none)
    ultimate: float     # c_ult: W enters {W <= ultimate}
    holds: bool
    reason: str


def _fail(dt: float, why: str) -> LoopLevel:
    return LoopLevel(dt, math.inf, math.inf, 0.0, math.inf, False, why)


def at_sample_time(k: LoopData, dt: float) -> LoopLevel:
    """The certificate of the loop sampled at ``dt`` (``dt = 0``: continuous Euler limit).

    ``dt = 0`` uses the continuous-time argument (step 3); ``dt > 0`` the sampled-data one
    (step 3'), which keeps the one-sample linear map of every slab exact.
    """
    if dt == 0.0:
        if k.solved_at is not None:
            return _fail(dt, "the sampled-data Lyapunov matrix (certificate.sampled_lyapunov) "
                             "proves sample times > 0 only; the limit dt -> 0 is Theorem 2's")
        why = _unusable(k)
        return _fail(dt, why) if why else _continuous_level(k, dt)
    return _sampled_level(dt, _sampled(k, dt))


def _unusable(k: LoopData) -> str:
    """Why no implemented-loop argument applies at all ('' when one may)."""
    if min(k.slabs[i].mu for i in k.in_set) <= 0.0:
        return "Theorem 2 has no decrease margin on some slab"
    if k.gamma <= 0.0 or k.delta <= 0.0:
        return "gamma and delta must be positive"
    return ""


def _sampled(k: LoopData, dt: float) -> SampledBounds | str:
    """:func:`sampled_bounds` after the checks every argument needs."""
    return _unusable(k) or sampled_bounds(k, dt)


def _sampled_level(dt: float, b: SampledBounds | str) -> LoopLevel:
    """The sampled-data argument's level (module docstring, step 3') from its numbers."""
    if isinstance(b, str):
        return _fail(dt, b)
    ultimate = max(r.edge for r in b.rates) ** 2
    room = b.vmax - b.rho
    level = room * room
    if level <= ultimate:
        why = (f"the perturbation is too large: the ultimate level {ultimate:.3g} is not below "
               f"the implemented-loop level {level:.3g}")
        return LoopLevel(dt, b.s_bar, b.rho, 0.0, ultimate, False, why)
    return LoopLevel(dt, b.s_bar, b.rho, level, ultimate, True, "")


def _continuous_level(k: LoopData, dt: float) -> LoopLevel:
    """The continuous-time argument (module docstring, step 3): the Euler limit ``dt = 0``."""
    got = _s_bound(k, 0.0)
    if isinstance(got, str):
        return _fail(dt, got)
    s_bar = got.s_bar
    rho = k.e_norm * s_bar
    # Wdot <= -mu v^2 + 2 s_bar (G v + g) on the slab: negative once v > vstar
    edge = max((s_bar * r.G + math.sqrt((s_bar * r.G) ** 2 + 2.0 * r.mu * s_bar * r.g)) / r.mu
               for r in (k.slabs[i] for i in k.in_set))
    ultimate = (edge + rho) ** 2
    room = math.sqrt(k.c) - rho
    level = room * room if room > 0.0 else 0.0
    if level <= ultimate:
        why = (f"the perturbation is too large: the ultimate level {ultimate:.3g} is not below "
               f"the implemented-loop level {level:.3g}")
        return LoopLevel(dt, s_bar, rho, 0.0, ultimate, False, why)
    return LoopLevel(dt, s_bar, rho, level, ultimate, True, "")


def max_sample_time(k: LoopData, start: float, iters: int = 60) -> float:
    """The largest ``dt`` at which :func:`at_sample_time` holds, found by doubling from ``start``
    and bisecting to a relative 1e-6 (it holds at the returned ``dt``; monotonicity in ``dt`` is
    not proved, so it is the largest *found*). Where the limit ``dt -> 0`` is not certified
    (always for the sampled-data ``P_d``, which says nothing of it), the search starts from the
    largest ``start / 2^j`` that holds, and gives 0 when none does; a sample time that holds
    is never reported as 0 (measured: heater held at its 0.1 s with max 0 recorded)."""
    if k.solved_at is not None or not at_sample_time(k, 0.0).holds:
        lo = 0.0
        t = max(float(start), 1e-12)
        for _ in range(40):                 # the largest start / 2^j that holds, if any
            if at_sample_time(k, t).holds:
                lo = t
                break
            t *= 0.5
        if lo == 0.0:
            return 0.0
        start = lo
    lo, hi = 0.0, max(float(start), 1e-12)
    for _ in range(200):
        if not at_sample_time(k, hi).holds:
            break
        lo, hi = hi, 2.0 * hi
    else:
        return lo
    for _ in range(iters):
        mid = 0.5 * (lo + hi)
        if at_sample_time(k, mid).holds:
            lo = mid
        else:
            hi = mid
        if hi - lo <= 1e-6 * hi:
            break
    return lo
