"""The record of one run (:class:`SimResult`): its numbers as the records write them
(bounded digits, integration noise as 0), its human summary, and its outputs (summary.json and
the figures)."""

from __future__ import annotations

import json
import math
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from ..design import Design
from .inputs import _vector


@dataclass(frozen=True, eq=False)
class SimResult:
    """One closed-loop run.

    Arrays are per recorded point (the integrator's steps and the events, in time order; in
    ``sampled`` mode, the sample instants). ``region`` is the slab the controller used there.

    Attributes
    ----------
    mode : str
        ``"continuous"`` or ``"sampled"``.
    t, x, u, s, region : numpy.ndarray
        Shapes (K,), (K, n), (K, m), (K, m), (K,).
    left_region : dict or None
        ``{"time": t, "bound": "x1 upper"}`` when the state (or input) left X x U; the run
        stopped at ``time``.
    sliding_time : float or None
        Time from which ``||s||`` stays below ``tolerances["s"]`` until the end of the run.
    converged_time : float or None
        Time from which every state stays within its own tolerance until the end of the run:
        ``|x_k| <= tolerances["x"] * h_k`` with ``h_k`` the half-width of x_k's range in X
        (``tolerances["x_abs"]`` holds the products), never a norm across units.
    switches : tuple of dict
        Region switches ``{"time", "from", "to"}``.
    max_abs_u, max_abs_s : float
        Largest ``|u_k|`` and ``|s_k|`` over the recorded points.
    final_state : numpy.ndarray
        ``x`` at the end of the run (at the exit time when it left X x U).
    final_input : numpy.ndarray
        ``u`` at the end of the run.
    status : str
        ``"completed"``, ``"left_region"`` or ``"failed"`` (integrator failure, see message).
    warnings : tuple of str
        E.g. an unstable sampled input loop (``dt * |G_i|`` > 2).
    equilibrium : numpy.ndarray or None
        ``[x_eq; u_eq]`` of a design written in physical coordinates: every array above
        (``x``, ``u``, ``x0``...) is in deviations from it; :attr:`x_physical` and
        :attr:`u_physical` add it back.
    t_end_note : str
        How the default ``t_end`` was chosen (empty when it was given).
    """

    mode: str
    t: np.ndarray
    x: np.ndarray
    u: np.ndarray
    s: np.ndarray
    region: np.ndarray
    left_region: dict | None
    sliding_time: float | None
    converged_time: float | None
    switches: tuple[dict, ...]
    max_abs_u: float
    max_abs_s: float
    final_state: np.ndarray
    final_input: np.ndarray
    x0: np.ndarray
    u0: np.ndarray
    t_end: float
    sample_time: float | None
    tolerances: dict
    status: str
    message: str = ""
    warnings: tuple[str, ...] = ()
    stats: dict = field(default_factory=dict)
    equilibrium: np.ndarray | None = None
    t_end_note: str = ""

    @property
    def x_physical(self) -> np.ndarray:
        """``x`` with the equilibrium added back (``x`` itself without one)."""
        return self.x if self.equilibrium is None else self.x + self.equilibrium[:self.x.shape[1]]

    @property
    def u_physical(self) -> np.ndarray:
        """``u`` with the equilibrium input added back (``u`` itself without one)."""
        return self.u if self.equilibrium is None else \
            self.u + self.equilibrium[self.x.shape[1]:]

    @property
    def stayed(self) -> bool:
        """True when the run never left X x U and the integrator did not fail."""
        return self.left_region is None and self.status == "completed"

    @property
    def converged(self) -> bool:
        """Stayed in X x U and ``||x||`` settled below its tolerance."""
        return self.stayed and self.converged_time is not None

    def summary(self) -> dict:
        """The ``summary.json`` tree: the given numbers (start, t_end, tolerances) to 9
        significant digits, the integrated ones to :data:`COMPUTED_DIGITS`, with those below
        :data:`NOISE_FLOOR` of their scale written as 0 (see there)."""
        ts, te = self.tolerances.get("s"), self.t_end
        tabs = list(self.tolerances.get("x_abs") or [self.tolerances.get("x")] * len(self.x0))
        return {
            "mode": self.mode,
            "status": self.status,
            "message": self.message,
            "left_region": None if self.left_region is None else {
                "time": _c(self.left_region["time"], te), "bound": self.left_region["bound"]},
            "sliding_time": _c(self.sliding_time, te),
            "converged_time": _c(self.converged_time, te),
            "max_abs_u": _c(self.max_abs_u),
            "max_abs_s": _c(self.max_abs_s, ts),
            "final_state": [_c(v, tk) for v, tk in zip(self.final_state, tabs)],
            "final_input": [_c(v, self.max_abs_u) for v in self.final_input],
            "x0": [_r(v) for v in self.x0],
            "u0": [_r(v) for v in self.u0],
            "t_end": _r(self.t_end),
            "sample_time": _r(self.sample_time),
            "tolerances": {k: [_r(w) for w in v] if isinstance(v, (list, tuple)) else _r(v)
                           for k, v in sorted(self.tolerances.items())},
            "region_switches": len(self.switches),
            "switches": [{"time": _c(w["time"], te), "from": w["from"], "to": w["to"]}
                         for w in self.switches[:50]],
            "warnings": list(self.warnings),
            **({} if self.equilibrium is None else {
                "equilibrium": [_r(v) for v in self.equilibrium],
                "x0_physical": [_r(v) for v in self.x0 + self.equilibrium[:len(self.x0)]],
                "final_state_physical": [
                    _c(v + e, tk) for v, e, tk in
                    zip(self.final_state, self.equilibrium[:len(self.x0)], tabs)]}),
        }


    def __repr__(self) -> str:
        where = "stayed in X x U" if self.left_region is None else (
            f"left X x U at t={self.left_region['time']:.4g} ({self.left_region['bound']})")
        def fmt(v):
            return "-" if v is None else f"{v:.4g}"

        return (f"SimResult({self.mode}, t_end={self.t_end:g}, status={self.status!r}, "
                f"{where},\n  sliding_time={fmt(self.sliding_time)}, "
                f"converged_time={fmt(self.converged_time)}, points={len(self.t)}, "
                f"max|u|={self.max_abs_u:.4g}, switches={len(self.switches)},\n"
                f"  final_state={np.array2string(self.final_state, precision=4)})")


#: Significant digits of the numbers a simulation computes (event times, final state, max |u|,
#: |s|) in summary.json, simulations.json, montecarlo.json and montecarlo.csv. The integrator
#: runs at rtol 1e-8 (LSODA switches methods on heuristics), so a last-ulp difference of the BLAS
#: or libm moves its results far more than an ulp: measured, perturbing the 200 Monte Carlo
#: starts of generated/pendulum by 4 ulp moved converged times by up to 2.4e-9 relative (left
#: times by 5e-11), which the 9 digits used before showed in their last digit. 6 digits stay
#: about 400x above that noise and still resolve a microsecond of a 10 s run.
COMPUTED_DIGITS = 6
#: A computed number below this fraction of its scale (x_tol for the state, s_tol for |s|, the
#: run's max |u| for the input, t_end for times) is integration noise (a converged final state
#: of 1e-13): it is written as 0, where relative rounding alone would keep the noise.
NOISE_FLOOR = 1e-6


def _r(v, digits: int = 9):
    """Round to ``digits`` significant digits; None (and non-finite) becomes None."""
    if v is None:
        return None
    v = float(v)
    if not math.isfinite(v):
        return None
    r = float(f"{v:.{int(digits)}g}")
    return 0.0 if r == 0.0 else r


def _c(v, scale=None):
    """A computed number for a record: :data:`COMPUTED_DIGITS` significant digits, 0 below
    :data:`NOISE_FLOOR` ``* |scale|`` (no floor without a scale); None stays None."""
    if v is None or not math.isfinite(float(v)):
        return None
    if scale is not None and math.isfinite(float(scale)) and \
            abs(float(v)) < NOISE_FLOOR * abs(float(scale)):
        return 0.0
    return _r(v, COMPUTED_DIGITS)


def certified_level(design: Design, x0, u0=None) -> tuple[float, float] | None:
    """``(V, level)`` of the start ``xbar0 = [x0; u0]`` in the design's certified set
    ``{xbar : xbar^T P xbar <= level}`` (inside when ``V <= level``); None without a set."""
    inv = design.invariant_set
    if inv is None:
        return None
    xb = np.concatenate([_vector(x0, design.states, "--x0"), _vector(u0, design.inputs, "--u0")])
    return float(xb @ np.asarray(inv.P, dtype=float) @ xb), float(inv.level)


def _quantity(design: Design, name: str, v: float, digits: int = 6) -> str:
    unit = design.unit(name)
    return f"{name}={v:.{digits}g}" + (f" {unit}" if unit else "")


def summary_lines(result: SimResult, design: Design) -> list[str]:
    """The human summary of a run: the start against the certified set, whether and where it
    left X x U, the sliding and convergence times. Values are physical (the equilibrium
    added back) for a design written in physical coordinates; times are in its time unit."""
    res, names, ts = result, design.states + design.inputs, design.time
    eq = design.xbar_eq
    start = ", ".join(_quantity(design, k, v) for k, v in
                      zip(names, np.concatenate([res.x0, res.u0]) + eq))
    how = f" ({res.t_end_note})" if res.t_end_note else ""
    lines = [f"{design.name}: {res.mode} simulation from {start}, t_end = {res.t_end:g} {ts}"
             + how]
    vl = certified_level(design, res.x0, res.u0)
    if vl is None:
        lines.append("  start: the design has no certified set")
    else:
        v, level = vl
        lines.append(f"  start: {'inside' if v <= level else 'OUTSIDE'} the certified set "
                     f"(V/level = {v / level:.4g}, V = xbar0^T P xbar0 = {v:.4g}, level "
                     f"{level:.4g})")
    if res.left_region is not None:
        t, bound = res.left_region["time"], res.left_region["bound"]
        k = names.index(bound.rsplit(" ", 1)[0])
        edge = (design.upper[k] if bound.endswith("upper") else design.lower[k]) + eq[k]
        val = np.concatenate([res.final_state, res.final_input])[k] + eq[k]
        side = ">" if bound.endswith("upper") else "<"
        when = "the start lies OUTSIDE X x U" if t == 0 else f"LEFT X x U at t = {t:.6g} {ts}"
        lines.append(f"  box: {when} through {bound} ({names[k]} = {val:.6g} {side} "
                     f"{edge:.6g}); the run stopped there")
    elif res.status == "completed":
        lines.append("  box: stayed inside X x U for the whole run")
    if res.status == "failed":
        lines.append(f"  integrator failed: {res.message}")
    tol_s, frac = res.tolerances.get("s"), res.tolerances.get("x")
    tabs = res.tolerances.get("x_abs") or ()
    each = ", ".join(f"|{k}{' - ' + k + '_eq' if design.equilibrium else ''}| <= "
                     + _quantity(design, k, v, 3).split("=", 1)[1]
                     for k, v in zip(design.states, tabs))
    lines.append(f"  sliding reached (||s|| <= {tol_s:.3g} from then on): "
                 + ("not reached" if res.sliding_time is None else
                    f"t = {res.sliding_time:.6g} {ts}"))
    lines.append(f"  converged (every state within {100 * frac:.3g}% of its half-width of X: "
                 f"{each}, from then on): "
                 + (f"not by t = {float(res.t[-1]) if len(res.t) else res.t_end:.6g} {ts}"
                    if res.converged_time is None else f"t = {res.converged_time:.6g} {ts}"))
    final = ", ".join(_quantity(design, k, v, 4) for k, v in
                      zip(design.states, res.final_state + eq[:design.n]))
    du = "u - u_eq" if design.equilibrium else "u"
    lines.append(f"  max |{du}| = {res.max_abs_u:.4g}, max |s| = {res.max_abs_s:.4g}, "
                 f"{len(res.switches)} region switches; final {final}")
    lines += [f"  warning: {w}" for w in res.warnings]
    return lines


def summary_bytes(result: SimResult, design: Design | None = None) -> bytes:
    """Canonical ``summary.json`` bytes: sorted keys, bounded digits (:meth:`SimResult.summary`),
    trailing newline."""
    tree = result.summary()
    if design is not None:
        tree["design"] = design.name
        tree["states"] = list(design.states)
        tree["inputs"] = list(design.inputs)
    return (json.dumps(tree, sort_keys=True, indent=1, allow_nan=False) + "\n").encode("ascii")


def write_outputs(result: SimResult, design: Design, outdir: str | Path, *,
                  prefix: str = "") -> dict[str, Path]:
    """Write ``summary.json`` and the PNG figures (states, input, s(t), phase portrait).

    Parameters
    ----------
    result : SimResult
    design : Design
    outdir : path
        Created if missing.
    prefix : str
        Prepended to every file name (e.g. ``"sim_82deg_"``) so several runs share a folder.

    Returns
    -------
    dict
        ``{"summary": path, "states": path, "input": path, "surface": path, "phase": path}``.
    """
    from .. import plots

    out = Path(outdir)
    out.mkdir(parents=True, exist_ok=True)
    paths = {"summary": out / f"{prefix}summary.json"}
    paths["summary"].write_bytes(summary_bytes(result, design))
    for key, fn in (("states", plots.plot_states), ("input", plots.plot_input),
                    ("surface", plots.plot_surface), ("phase", plots.plot_phase)):
        p = out / f"{prefix}{key}.png"
        with np.errstate(divide="ignore", invalid="ignore"):   # a boundary off the plane
            fn(result, design, p)
        paths[key] = p
    return paths
