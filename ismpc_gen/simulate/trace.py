"""What a run records and the result built from it: the points and events (:class:`_Trace`),
the first face of X x U a point violates, the time from which a quantity stays below its
tolerance, and the :class:`~ismpc_gen.simulate.SimResult` of a trace (:func:`_finish`)."""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from ..design import Design
from .result import SimResult


@dataclass
class _Trace:
    """Mutable accumulator of recorded points and events (internal)."""

    t: list = field(default_factory=list)
    z: list = field(default_factory=list)       # [x; u; I] (continuous) or [x; u; s] rows
    region: list = field(default_factory=list)
    switches: list = field(default_factory=list)
    s_cross: list = field(default_factory=list)   # (time, direction +1 up / -1 down)
    x_cross: list = field(default_factory=list)


def _box_bound(design: Design, xbar: np.ndarray) -> str | None:
    """Name of the first violated face (``"x1 upper"``), or None inside the closed box."""
    names = design.states + design.inputs
    for k, name in enumerate(names):
        if xbar[k] < design.lower[k]:
            return f"{name} lower"
        if xbar[k] > design.upper[k]:
            return f"{name} upper"
    return None


def _crossing_time(crossings: list, below_at_end: bool, below_at_start: bool) -> float | None:
    """Time from which a quantity stays below its tolerance, from its crossing events."""
    if not below_at_end:
        return None
    downs = sorted(t for t, d in crossings if d < 0)
    ups = sorted(t for t, d in crossings if d > 0)
    if downs and (not ups or downs[-1] >= ups[-1]):
        return float(downs[-1])
    if not ups and below_at_start:
        return 0.0
    return None


def _x_measure(x: np.ndarray, tol: dict) -> np.ndarray:
    """Per point, the largest ``|x_k| / tol_k``: below 1 exactly when every state is within
    its own tolerance (shape (K,) for x of shape (K, n), a float for one point)."""
    return np.max(np.abs(x) / np.asarray(tol["x_abs"], float), axis=-1)


def _finish(design, mode, trace, left, x0, u0, t_end, dt, tol, status, message, warnings, *,
            stats=None, surface=None):
    n, N = design.n, design.N
    t = np.asarray(trace.t, float)
    Z = np.asarray(trace.z, float)
    order = np.argsort(t, kind="stable")
    t, Z = t[order], Z[order]
    region = np.asarray(trace.region, int)[order]
    x = Z[:, :n]
    u = Z[:, n:N]
    s = np.array([surface(z) for z in Z]) if surface is not None else Z[:, N:]
    s_norm = np.linalg.norm(s, axis=1)
    x_norm = _x_measure(x, tol)
    sliding = _crossing_time(trace.s_cross, bool(s_norm[-1] < tol["s"]),
                             bool(s_norm[0] < tol["s"]))
    converged = _crossing_time(trace.x_cross, bool(x_norm[-1] < 1.0),
                               bool(x_norm[0] < 1.0))
    if sliding is not None:        # guard against a crossing the event search missed
        late = t[(s_norm > tol["s"] * (1 + 1e-6)) & (t > sliding)]
        if late.size:
            sliding = None if s_norm[-1] >= tol["s"] else float(late[-1])
    if converged is not None:
        late = t[(x_norm > 1.0 + 1e-6) & (t > converged)]
        if late.size:
            converged = None if x_norm[-1] >= 1.0 else float(late[-1])
    if status != "completed":
        converged = None if left is not None or status == "failed" else converged
    return SimResult(
        mode=mode, t=t, x=x, u=u, s=s, region=region, left_region=left,
        sliding_time=sliding, converged_time=converged, switches=tuple(trace.switches),
        max_abs_u=float(np.max(np.abs(u))) if u.size else 0.0,
        max_abs_s=float(np.max(np.abs(s))) if s.size else 0.0,
        final_state=x[-1].copy(), final_input=u[-1].copy(), x0=np.asarray(x0, float),
        u0=np.asarray(u0, float), t_end=float(t_end), sample_time=dt, tolerances=dict(tol),
        status=status, message=message, warnings=tuple(warnings), stats=dict(stats or {}),
    )
