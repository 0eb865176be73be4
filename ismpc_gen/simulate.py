"""Closed-loop simulation of a design on its nonlinear plant (continuous and sampled ISMPC).

The plant is the spec's ``xdot = f(x, u)`` (eq. ``nonl``), rebuilt from the text stored in
design.json. The controller is the law of :mod:`ismpc_gen.reference` and nothing else:

- ``continuous``: the paper's closed loop as an ODE in ``z = [x; u; I]``, with ``udot`` from
  Theorem 1 (eq. ``cont``, smoothed sign ``s / (||s|| + delta)``) and ``Idot`` the integrand of
  eq. ``resurf`` (:func:`ismpc_gen.reference.udot`, :func:`ismpc_gen.reference.surface_rate`).
  It is integrated by a stiff solver (``solve_ivp``, Radau by default) piece by piece between
  region switches, since the right-hand side jumps with the slab index at every breakpoint.
- ``sampled``: :class:`ismpc_gen.reference.Controller` stepping every ``sample_time`` (exactly
  what the generated code does) with zero-order hold on ``u``; the plant is integrated between
  samples by an adaptive integrator (CasADi CVODES).

Events are located by event functions, never by clipping or post-hoc sampling: leaving X x U
(one terminal event per face of the box, named like ``"x1 upper"``), region switches
(``theta^T xbar`` crossing a breakpoint), ``||s||`` crossing its tolerance ("sliding reached" is
the time from which it stays below) and the states entering their tolerances ("converged":
every ``|x_k|`` within 1% of its own half-width of X, never a norm across units). A run that
leaves X x U stops there and says so; the state is never clipped. The default horizon follows
the design's certified decay rate (:func:`default_horizon`), in the spec's time unit. A design
written in physical coordinates is simulated in deviations from its equilibrium; starts are
given, and summaries printed, in physical values.

In ``sampled`` mode the controller exists only at the sample instants, so ``s``, the region and
the tolerance crossings are taken there, and a held input outside U is reported at the instant it
is issued; an exit of x from X between samples is located by an event function inside the
interval (re-integrated with ``solve_ivp`` whenever an end point is within two samples' travel
of a face).

CasADi objects are built and used inside this module only.
"""

from __future__ import annotations

import json
import math
import re
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import sympy as sp
from scipy.integrate import solve_ivp

from . import reference
from .design import Design
from .errors import InputError
from .spec import parse_dynamics

MODES = ("continuous", "sampled")
METHODS = ("Radau", "BDF", "LSODA")


# ----------------------------------------------------------------------------- result record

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


# ----------------------------------------------------------------------------- input parsing

_NUM = re.compile(r"^\s*([-+]?(?:\d+\.?\d*|\.\d+)(?:[eE][-+]?\d+)?)\s*(.*?)\s*$")
#: A variable declared in rad may be given in deg (converted); no other unit converts.
RADIAN, DEGREE = "rad", "deg"


def _unit_value(key: str, value: str, v: float, unit: str, declared: str, field: str) -> float:
    """``v`` given with ``unit``, in ``key``'s declared unit (deg -> rad only)."""
    if not unit or unit == declared:
        return v
    if declared == RADIAN and unit == DEGREE:
        return math.radians(v)
    if declared:
        other = " or deg" if declared == RADIAN else ""
        raise InputError(f"{key}: {unit!r} is not the unit of {key} ([units] declares "
                         f"{key} = {declared!r})", field=field,
                         hint=f"Give {key} in {declared}{other}, or as a plain number (in "
                              f"{declared}); no other unit is converted")
    raise InputError(f"{key}: {value!r} has the unit {unit!r}, but the spec declares no unit "
                     f"for {key}", field=field,
                     hint=f"Give {key} as a plain number in the model's unit, or declare its "
                          f'unit in the spec\'s [units] ({key} = "rad" accepts deg too)')


def parse_assignments(text: str, names: Sequence[str], *, field: str = "--x0",
                      units: Mapping[str, str] | None = None) -> dict:
    """Parse ``"x1=82deg,x2=0"`` into ``{"x1": 1.431..., "x2": 0.0}``.

    Values are numbers, optionally followed by a unit: the variable's own ``[units]`` entry
    (``units``), or ``deg`` for a variable in ``rad`` (converted to radians). Any other unit,
    or a unit on a variable without one, is refused. Names must be among ``names``; each may
    appear once. Names not given are absent from the result.

    Raises
    ------
    InputError
        Naming the field and the offending entry.
    """
    units = dict(units or {})
    out: dict[str, float] = {}
    text = (text or "").strip()
    if not text:
        return out
    for part in text.split(","):
        part = part.strip()
        if not part:
            continue
        if "=" not in part:
            raise InputError(f"expected NAME=VALUE, got {part!r}", field=field,
                             hint=f"e.g. {names[0]}=0.1" if names else None)
        key, value = (p.strip() for p in part.split("=", 1))
        if key not in names:
            raise InputError(f"unknown variable {key!r}; expected one of {', '.join(names)}",
                             field=field)
        if key in out:
            raise InputError(f"{key} is given twice", field=field)
        mt = _NUM.match(value)
        if mt is None:
            raise InputError(f"{key}: cannot read {value!r} as a number "
                             "(optionally followed by its unit)", field=field)
        v = _unit_value(key, value, float(mt.group(1)), mt.group(2), units.get(key, ""), field)
        if not math.isfinite(v):
            raise InputError(f"{key}: {value!r} is not finite", field=field)
        out[key] = v
    return out


def _vector(value, names: Sequence[str], what: str, units=None, origin=None) -> np.ndarray:
    """The vector over ``names`` of a start given as None, text, a mapping or an array;
    ``origin`` (the equilibrium, for physical values) is subtracted, and a name a text or
    mapping does not give is at the origin."""
    base = np.zeros(len(names)) if origin is None else np.asarray(origin, float)
    if value is None:
        return np.zeros(len(names))
    if isinstance(value, str):
        value = parse_assignments(value, names, field=what, units=units)
    if isinstance(value, Mapping):
        unknown = sorted(set(value) - set(names))
        if unknown:
            raise InputError(f"unknown variable {unknown[0]!r}; expected one of "
                             f"{', '.join(names)}", field=what)
        return np.array([float(value[k]) - b if k in value else 0.0
                         for k, b in zip(names, base)])
    arr = np.array(value, dtype=float).ravel()
    if arr.shape != (len(names),):
        raise InputError(f"expected {len(names)} values ({', '.join(names)}), got {arr.size}",
                         field=what)
    if not np.all(np.isfinite(arr)):
        raise InputError("values must be finite", field=what)
    return arr - base if origin is not None else arr


# ----------------------------------------------------------------------------- horizon

#: The default run ends this many times after the certified decay of V brings every start of
#: the certified set within the convergence tolerance (a margin over the bound).
HORIZON_MARGIN = 1.5
#: The default tolerance of "converged": this fraction of each state's half-width of X.
X_TOL = 0.01


#: The share of the nominal closed loop's speed below which the horizon does not follow a
#: certified decay rate (:func:`default_horizon`).
NOMINAL_SHARE = 0.25


def _nominal_rate(design: Design) -> float:
    """Twice the slowest decay rate of the nominal closed loops ``[A_i B_i; K_i]`` over the
    slabs (0 when one of them does not decay)."""
    lam = min(float(-np.max(np.linalg.eigvals(np.block([[s.A, s.B], [s.K]])).real))
              for s in design.slabs)
    return 2.0 * lam if lam > 0 and math.isfinite(lam) else 0.0


def default_horizon(design: Design, x_tol: float = X_TOL) -> tuple[float, str]:
    """The default ``t_end`` and how it was chosen, from the design's own decay.

    With ``Vdot <= -nu V`` every start of the certified set has ``|x_k(t)| <= h_k
    exp(-nu t / 2)`` (h_k its extent <= the half-width), so it is within ``x_tol h_k`` after
    ``2 ln(1/x_tol) / nu``; the horizon is :data:`HORIZON_MARGIN` times that, rounded up to
    two digits. ``nu``: the implemented-loop certificate's slowest certified decay of V
    (``certificate.implemented.constants.decay``), else Lemma 1's ``2 decay_rate``, else twice
    the slowest rate of the origin slab's nominal closed loop; 5 time units without any. A
    certified rate is a lower bound: one far below the loop's own speed (a certificate with
    little margin: 6e-6/s on a tank loop whose nominal modes decay at 0.025/s) would set a
    horizon of 10^6 time units, so ``nu`` is at least :data:`NOMINAL_SHARE` times twice the
    slowest nominal closed-loop rate over the slabs; a start that needs longer to settle is
    "stayed", not "converged" (leaving X x U is detected whatever the horizon).
    """
    from .design import lookup_or

    unit = design.time
    dec = lookup_or(design.data, "certificate.implemented.constants.decay")
    a = lookup_or(design.data, "certificate.lemma1.decay_rate")
    nu, why = 0.0, ""
    floor = NOMINAL_SHARE * _nominal_rate(design)
    if isinstance(dec, list) and dec and min(float(v) for v in dec) > 0:
        nu = min(float(v) for v in dec)
        why = (f"nu = {nu:.3g}/{unit}, the slowest decay rate of V in the certificate "
               "(certificate.implemented)")
    elif isinstance(a, (int, float)) and a > 0:
        nu = 2.0 * float(a)
        why = f"nu = {nu:.3g}/{unit}, twice Lemma 1's decay rate (certificate.lemma1)"
    elif floor > 0:
        nu = floor / NOMINAL_SHARE
        why = (f"nu = {nu:.3g}/{unit}, twice the slowest nominal closed-loop rate (the record "
               "certifies no decay)")
    if 0 < nu < floor:
        nu = floor
        why = (f"nu = {nu:.3g}/{unit}, {NOMINAL_SHARE:g} x twice the slowest nominal "
               "closed-loop rate (the certified decay is slower: a lower bound, not the "
               "loop's speed)")
    if nu <= 0 or not math.isfinite(nu):
        return 5.0, f"default: the record gives no decay rate, so 5 {unit}"
    t = HORIZON_MARGIN * 2.0 * math.log(1.0 / x_tol) / nu
    e = math.floor(math.log10(t)) - 1
    t = math.ceil(t / 10.0 ** e - 1e-9) * 10.0 ** e
    t = float(f"{t:.2g}")
    return t, (f"default: {HORIZON_MARGIN:g} x 2 ln(1/{x_tol:g}) / nu with {why}; "
               "--t-end sets another")


# ----------------------------------------------------------------------------- the plant

_CASADI_FUNCS = ("sin", "cos", "tan", "exp", "log", "sqrt", "tanh", "sinh", "cosh", "atan",
                 "asin", "acos")


class Plant:
    """``xdot = f(x, u)`` of a design (eq. ``nonl``), as fast numeric functions.

    Built from ``design.parameters`` and ``design.dynamics`` through
    :func:`ismpc_gen.spec.parse_dynamics`.
    """

    def __init__(self, design: Design):
        self.n, self.m = design.n, design.m
        symbols, exprs = parse_dynamics(design.states, design.inputs, design.parameters,
                                        design.dynamics)
        self.symbols = tuple(symbols)
        self.exprs = tuple(exprs)
        self._f = sp.lambdify(self.symbols, list(self.exprs), modules="math", cse=True)
        jac = sp.Matrix(self.exprs).jacobian(sp.Matrix(self.symbols))
        self._jac = sp.lambdify(self.symbols, jac.tolist(), modules="math", cse=True)
        self._integrators: dict[float, object] = {}
        self._f_rows = None

    def f(self, xbar) -> np.ndarray:
        """f at xbar = [x; u], shape (n,)."""
        return np.array(self._f(*xbar), dtype=float)

    def f_rows(self, xbars: np.ndarray, out: np.ndarray | None = None) -> np.ndarray:
        """f at every row of ``xbars`` (shape (b, N)), shape (b, n): the model lambdified
        once for NumPy, so that one call evaluates a whole batch of points. With ``out``
        (shape (b, >= n)), written into its first n columns (and ``out`` returned)."""
        if self._f_rows is None:
            self._f_rows = sp.lambdify(self.symbols, list(self.exprs), modules="numpy",
                                       cse=True)
        xb = np.asarray(xbars, dtype=float)
        if out is None:
            out = np.empty((len(xb), self.n))
        for k, v in enumerate(self._f_rows(*xb.T)):
            out[:, k] = v                  # a constant component broadcasts
        return out

    def jacobian(self, xbar) -> np.ndarray:
        """df/dxbar at xbar, shape (n, N)."""
        return np.array(self._jac(*xbar), dtype=float)

    def integrator(self, dt: float, rtol: float, atol: float):
        """A CasADi CVODES integrator over ``[0, dt]`` with ``u`` held (a parameter)."""
        key = (float(dt), float(rtol), float(atol))
        F = self._integrators.get(key)
        if F is None:
            import casadi as ca

            x = ca.SX.sym("x", self.n)
            u = ca.SX.sym("u", self.m)
            args = [x[k] for k in range(self.n)] + [u[k] for k in range(self.m)]
            mod = {name: getattr(ca, name) for name in _CASADI_FUNCS}
            mod.update({"pi": math.pi, "E": math.e})
            fcas = sp.lambdify(self.symbols, list(self.exprs), modules=[mod])
            ode = ca.vertcat(*[ca.SX(v) if isinstance(v, (int, float)) else v
                               for v in fcas(*args)])
            F = ca.integrator("plant", "cvodes", {"x": x, "p": u, "ode": ode}, 0.0, float(dt),
                              {"abstol": atol, "reltol": rtol, "max_num_steps": 100000})
            self._integrators[key] = F
        return F


# ----------------------------------------------------------------------------- simulation

@dataclass
class _Trace:
    """Mutable accumulator of recorded points and events (internal)."""

    t: list = field(default_factory=list)
    z: list = field(default_factory=list)       # [x; u; I] (continuous) or [x; u; s] rows
    region: list = field(default_factory=list)
    switches: list = field(default_factory=list)
    s_cross: list = field(default_factory=list)   # (time, direction +1 up / -1 down)
    x_cross: list = field(default_factory=list)


def simulate(design: Design, x0, *, u0=None, t_end: float | None = None,
             mode: str = "continuous", sample_time: float | None = None,
             s_tol: float | None = None, x_tol: float | None = None, rtol: float = 1e-8,
             atol: float = 1e-10, method: str = "Radau", t_eval: Sequence[float] | None = None,
             max_switches: int = 10000, plant: Plant | None = None,
             controller=None, physical: bool = True) -> SimResult:
    """Simulate the closed loop of ``design`` on its nonlinear plant from ``x0``.

    Parameters
    ----------
    design : Design
    x0 : array_like (n,), mapping name -> value, or text ``"x1=82deg,x2=0"``
        Initial state; names not given are 0 (at the equilibrium). A text value may carry
        the variable's ``[units]`` unit, or deg for a variable in rad.
    u0 : same forms as ``x0`` over the inputs, optional
        Initial input; the paper's ``u(0) = 0`` (the equilibrium input) by default.
    t_end : float, optional
        End time, in the design's time unit; by default :func:`default_horizon` (from the
        design's certified decay rate; ``SimResult.t_end_note`` says so).
    mode : {"continuous", "sampled"}
        ``continuous`` integrates the ODE of eqs. ``nonl`` + ``cont`` + ``resurf`` with the
        controller state ``[u; I]``; ``sampled`` runs :class:`ismpc_gen.reference.Controller`
        with zero-order hold.
    sample_time : float, optional
        Sampled mode only; the design's ``sample_time`` by default.
    s_tol : float, optional
        Tolerance on ``||s||`` for "sliding reached"; ``design.delta`` by default (the
        boundary layer of the smoothed sign).
    x_tol : float, optional
        "Converged": every state within this fraction of its own half-width of X
        (``|x_k| <= x_tol h_k``; :data:`X_TOL`, 1%, by default).
    rtol, atol : float
        Integrator tolerances; ``atol`` is relative to the box half-widths per component.
    method : {"Radau", "BDF", "LSODA"}
        ``solve_ivp`` method of the continuous mode.
    t_eval : sequence of float, optional
        Extra times (within ``[0, t_end]``) to record from the dense output (continuous mode).
    max_switches : int
        Safety stop for chattering across a breakpoint.
    plant : Plant, optional
        A prebuilt plant (saves the SymPy work when simulating many starts).
    controller : callable, optional
        Sampled mode only: ``controller(x0, u0)`` returns an object with ``step(x, dt) -> u``
        and ``surface(x) -> s``, e.g. the ``Controller`` class of a generated Python module
        (:func:`load_generated_controller`). :class:`ismpc_gen.reference.Controller` by default.
        For a design with an equilibrium the generated class takes physical values: it is
        wrapped so the loop (in deviations) can drive it.
    physical : bool
        For a design written in physical coordinates (``design.equilibrium``): ``x0`` and
        ``u0`` are physical values (the default) or, False, deviations from the equilibrium.
        The result's arrays are deviations either way (``SimResult.x_physical`` adds it).

    Returns
    -------
    SimResult
    """
    if mode not in MODES:
        raise InputError(f"unknown mode {mode!r}; expected one of {', '.join(MODES)}",
                         field="--mode")
    if method not in METHODS:
        raise InputError(f"unknown method {method!r}; expected one of {', '.join(METHODS)}",
                         field="method")
    t_end, note, tol = _horizon_and_tolerances(design, t_end, x_tol, s_tol, rtol, atol)
    n = design.n
    eq = design.xbar_eq if design.equilibrium and physical else None
    units = dict(design.units)
    x0v = _vector(x0, design.states, "--x0", units, None if eq is None else eq[:n])
    u0v = _vector(u0, design.inputs, "--u0", units, None if eq is None else eq[n:])
    if controller is not None and design.equilibrium:
        controller = _physical_controller(controller, design.xbar_eq, n)
    plant = plant if plant is not None else Plant(design)
    c = reference.constants(design)
    if mode == "continuous":
        res = _continuous(design, c, plant, x0v, u0v, float(t_end), tol, method, t_eval,
                          max_switches)
    else:
        dt = float(design.sample_time if sample_time is None else sample_time)
        if not (math.isfinite(dt) and dt > 0):
            raise InputError(f"sample_time must be positive, got {sample_time!r}",
                             field="--sample-time")
        res = _sampled(design, c, plant, x0v, u0v, float(t_end), dt, tol, controller)
    if note or design.equilibrium:
        from dataclasses import replace

        res = replace(res, t_end_note=note,
                      equilibrium=design.xbar_eq if design.equilibrium else None)
    return res


def _horizon_and_tolerances(design: Design, t_end, x_tol, s_tol, rtol, atol):
    """``(t_end, how it was chosen, tolerances)`` of a run (see :func:`simulate`)."""
    frac = float(X_TOL if x_tol is None else x_tol)
    if not (math.isfinite(frac) and frac > 0):
        raise InputError(f"must be a positive fraction of each half-width, got {x_tol!r}",
                         field="--x-tol", hint="e.g. 0.01: every state within 1% of its "
                         "half-width of X")
    note = ""
    if t_end is None:
        t_end, note = default_horizon(design, frac)
    if not (math.isfinite(t_end) and t_end > 0):
        raise InputError(f"t_end must be a positive number, got {t_end!r}", field="--t-end")
    half = (design.upper - design.lower) / 2.0
    tol = {
        "s": float(design.delta if s_tol is None else s_tol),
        "x": frac, "x_abs": [float(frac * h) for h in half[:design.n]],
        "rtol": float(rtol), "atol": float(atol),
    }
    return float(t_end), note, tol


def _physical_controller(cls, xbar_eq: np.ndarray, n: int):
    """A generated ``Controller`` class of a physical-coordinates design, driven in
    deviations: the loop passes deviations, the class sees physical values."""
    x_eq, u_eq = [float(v) for v in xbar_eq[:n]], [float(v) for v in xbar_eq[n:]]

    class _InDeviations:
        def __init__(self, x0, u0):
            self.ctl = cls([a + b for a, b in zip(x0, x_eq)],
                           [a + b for a, b in zip(u0, u_eq)])

        @property
        def u(self):
            return [a - b for a, b in zip(self.ctl.u, u_eq)]

        @property
        def status(self):
            return self.ctl.status

        def surface(self, x):
            return self.ctl.surface([a + b for a, b in zip(x, x_eq)])

        def step(self, x, dt):
            u = self.ctl.step([a + b for a, b in zip(x, x_eq)], dt)
            return [a - b for a, b in zip(u, u_eq)]

    return _InDeviations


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


#: The non-terminal level events of the continuous mode: ``||s||`` and ``||x||`` crossing
#: their tolerances, up (+1) and down (-1) separately.
_LEVELS = (("s", +1), ("s", -1), ("x", +1), ("x", -1))


@dataclass(frozen=True, eq=False)
class _Loop:
    """The continuous closed loop over ``z = [x; u; I]`` (plant, law and integral surface)."""

    c: reference.Constants
    plant: Plant
    xb0: np.ndarray          # [x0; u0]
    n: int
    m: int
    N: int

    def surface(self, z):
        """``s = S (xbar - xbar0) - I`` (eq. ``resurf``)."""
        return self.c.S @ (z[:self.N] - self.xb0) - z[self.N:]

    def rhs(self, t, z, slab):
        """``zdot`` on ``slab``: plant, input law (eq. ``cont``), integral term."""
        N = self.N
        xb = z[:N]
        s = self.c.S @ (xb - self.xb0) - z[N:]
        return np.concatenate([self.plant.f(xb), reference.udot(self.c, slab, xb, s),
                               reference.surface_rate(self.c, slab, xb)])

    def jac(self, t, z, slab):
        """Jacobian of :meth:`rhs`: the plant's exactly, the law's by forward differences."""
        n, m, N = self.n, self.m, self.N
        S, c, xb0 = self.c.S, self.c, self.xb0
        xb = z[:N]
        J = np.zeros((N + m, N + m))
        J[:n, :N] = self.plant.jacobian(xb)
        s = S @ (xb - xb0) - z[N:]
        base = reference.udot(c, slab, xb, s)
        for k in range(N + m):
            h = 1e-7 * max(1.0, abs(z[k]))
            zp = z.copy()
            zp[k] += h
            sp_ = S @ (zp[:N] - xb0) - zp[N:]
            J[n:N, k] = (reference.udot(c, slab, zp[:N], sp_) - base) / h
        J[N:, :N] = c.M[slab]
        return J


@dataclass(frozen=True, eq=False)
class _Piece:
    """The loop restricted to one slab, in the ``f(t, z)`` form ``solve_ivp`` calls."""

    loop: _Loop
    slab: int

    def rhs(self, t, z):
        return self.loop.rhs(t, z, self.slab)

    def jac(self, t, z):
        return self.loop.jac(t, z, self.slab)


def _face_event(design: Design, k: int, upper: bool):
    """Terminal event: ``xbar_k`` reaches its upper (or lower) face of X x U from inside."""
    if upper:
        def ev(t, z):
            return design.upper[k] - z[k]
    else:
        def ev(t, z):
            return z[k] - design.lower[k]
    ev.terminal = True
    ev.direction = -1
    return ev


def _face_events(design: Design) -> tuple[list, list[str]]:
    """Every face of X x U as a terminal event, and the faces' names (``"x1 upper"``)."""
    names = design.states + design.inputs
    N = design.N
    faces = [_face_event(design, k, up) for k in range(N) for up in (False, True)]
    face_names = [f"{names[k]} {'upper' if up else 'lower'}" for k in range(N)
                  for up in (False, True)]
    return faces, face_names


def _level_event(loop: _Loop, tol: dict, kind: str, direction: int):
    """Non-terminal event: ``||s||`` (kind ``"s"``) crossing its tolerance, or (``"x"``) the
    largest ``|x_k| / tol_k`` crossing 1 (every state against its own tolerance)."""
    if kind == "s":
        def ev(t, z):
            return float(np.linalg.norm(loop.surface(z))) - tol["s"]
    else:
        n, scale = loop.n, np.asarray(tol["x_abs"], float)

        def ev(t, z):
            return float(np.max(np.abs(z[:n]) / scale)) - 1.0
    ev.terminal = False
    ev.direction = direction
    return ev


def _boundary_events(c, slab: int, came_from: tuple[int, int] | None, N: int
                     ) -> tuple[list, list[tuple[int, int]]]:
    """Terminal events at the slab's breakpoints, and per event ``(boundary, next slab)``.

    Just after crossing a boundary the event on it is offset by a tiny hysteresis, so the
    integrator does not stop at once on the boundary it started from.
    """
    theta, bps, L = c.theta, c.breakpoints, c.slab_count
    hyst = 1e-10 * (1.0 + abs(bps).max())
    evs, bnd_idx = [], []
    if slab > 0:
        b = float(bps[slab])
        off = hyst if came_from == (slab, +1) else 0.0

        def lo_ev(t, z, b=b, off=off):
            return float(theta @ z[:N]) - b + off
        lo_ev.terminal = True
        lo_ev.direction = -1
        evs.append(lo_ev)
        bnd_idx.append((slab, slab - 1))
    if slab < L - 1:
        b = float(bps[slab + 1])
        off = hyst if came_from == (slab + 1, -1) else 0.0

        def hi_ev(t, z, b=b, off=off):
            return float(theta @ z[:N]) - b - off
        hi_ev.terminal = True
        hi_ev.direction = +1
        evs.append(hi_ev)
        bnd_idx.append((slab + 1, slab + 1))
    return evs, bnd_idx


def _record_piece(trace: _Trace, sol, te: np.ndarray, n_faces: int, slab: int) -> None:
    """Record one integrated piece: the solver's points, the requested extra times ``te``
    inside it, and the tolerance crossings (the level events after the ``n_faces`` faces)."""
    t_stop = float(sol.t[-1])
    pts_t = list(sol.t[1:])
    pts_z = [sol.y[:, k] for k in range(1, sol.y.shape[1])]
    te = te[te < t_stop]
    if te.size:
        pts_t += list(te)
        pts_z += [sol.sol(tk) for tk in te]
    for q, (kind, d) in enumerate(_LEVELS):
        store = trace.s_cross if kind == "s" else trace.x_cross
        for tk, zk in zip(sol.t_events[n_faces + q], sol.y_events[n_faces + q]):
            store.append((float(tk), d))
            pts_t.append(float(tk))
            pts_z.append(zk)
    order = np.argsort(pts_t, kind="stable")
    for k in order:
        trace.t.append(float(pts_t[k]))
        trace.z.append(np.asarray(pts_z[k], float))
        trace.region.append(slab)


def _terminal_hit(evs: list, sol) -> int | None:
    """Index of the terminal event that stopped the piece (None if none fired)."""
    for k, ev in enumerate(evs):
        if ev.terminal and len(sol.t_events[k]):
            return k
    return None


def _continuous(design, c, plant, x0, u0, t_end, tol, method, t_eval, max_switches):
    m, N = design.m, design.N
    xb0 = np.concatenate([x0, u0])
    loop = _Loop(c=c, plant=plant, xb0=xb0, n=design.n, m=m, N=N)
    bps = c.breakpoints
    half = (design.upper - design.lower) / 2.0
    iscale = np.abs(c.S) @ half
    atol_vec = tol["atol"] * np.concatenate([half, np.maximum(iscale, 1e-300)])
    trace = _Trace()
    extra_t = np.unique(np.clip(np.asarray(t_eval if t_eval is not None else [], float),
                                0.0, t_end))
    bound = _box_bound(design, xb0)
    i = reference.locate(c, xb0)[0]
    z0 = np.concatenate([xb0, np.zeros(m)])
    trace.t.append(0.0)
    trace.z.append(z0.copy())
    trace.region.append(i)
    if bound is not None:
        return _finish(design, "continuous", trace, {"time": 0.0, "bound": bound}, x0, u0,
                       t_end, None, tol, "left_region", f"the start is outside X x U ({bound})",
                       ())
    # Event functions over z = [x; u; I]. Box faces first (terminal), then the tolerance
    # levels, then the slab's boundaries.
    faces, face_names = _face_events(design)
    level_evs = [_level_event(loop, tol, k, d) for k, d in _LEVELS]
    t0 = 0.0
    status, message, left = "completed", "", None
    nfev = njev = steps = pieces = 0
    came_from: tuple[int, int] | None = None     # (boundary index, side) just crossed
    while True:
        pieces += 1
        slab = i
        bnd_evs, bnd_idx = _boundary_events(c, slab, came_from, N)
        evs = list(faces) + level_evs + bnd_evs
        piece = _Piece(loop, slab)
        te = extra_t[(extra_t > t0) & (extra_t < t_end)]
        sol = solve_ivp(piece.rhs, (t0, t_end), z0, method=method, rtol=tol["rtol"],
                        atol=atol_vec, events=evs,
                        jac=piece.jac if method != "LSODA" else None, dense_output=True)
        nfev += sol.nfev
        njev += sol.njev
        steps += len(sol.t) - 1
        t_stop = float(sol.t[-1])
        _record_piece(trace, sol, te, len(faces), slab)
        if sol.status == -1:
            status, message = "failed", f"integrator failed at t={t_stop:.6g}: {sol.message}"
            break
        if sol.status == 0:
            break
        hit = _terminal_hit(evs, sol)
        if hit is None:                      # pragma: no cover - solve_ivp guarantees one
            break
        z0 = sol.y_events[hit][-1].copy()
        t0 = float(sol.t_events[hit][-1])
        if hit < len(faces):
            left = {"time": t0, "bound": face_names[hit]}
            status = "left_region"
            message = f"left X x U at t={t0:.6g} s ({face_names[hit]})"
            break
        # Region switch.
        bnd, new = bnd_idx[hit - len(faces) - len(_LEVELS)]
        came_from = (bnd, +1 if new > slab else -1)
        trace.switches.append({"time": t0, "from": int(slab), "to": int(new)})
        i = new
        if len(trace.switches) >= max_switches:
            status = "failed"
            message = (f"{max_switches} region switches by t={t0:.6g} s: the trajectory chatters "
                       f"across breakpoint {bps[bnd]:.6g}. Consider a larger delta")
            break
        if t0 >= t_end:
            break
    stats = {"nfev": int(nfev), "njev": int(njev), "steps": int(steps), "pieces": pieces}
    return _finish(design, "continuous", trace, left, x0, u0, t_end, None, tol, status, message,
                   (), stats=stats, surface=loop.surface)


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


def sampled_loop_warnings(design: Design, dt: float, max_norm_xbar: float | None = None
                          ) -> list[str]:
    """Stability of the sampled input loop: ``u_{k+1} = (I + dt G_i) u_k + ...``.

    Forward Euler on ``udot = G_i u + ...`` is unstable when ``|1 + dt lambda(G_i)| > 1``
    (``dt |G_i| > 2`` for a real negative ``G_i``). The smoothed switching term adds a gain up to
    ``(gamma + alpha_i + upsilon_coeff_i ||xbar||) / delta`` on ``s``; ``dt`` times it above 2
    makes ``s`` oscillate inside the boundary layer. Returns one warning per offending slab,
    each with what to do; none when the implemented-loop certificate covers ``dt`` (up to its
    largest certified sample time): then the loop is proved, whatever these factors say.
    """
    n = design.n
    imp = None if design.certificate is None else design.certificate.implemented
    top = 0.0 if imp is None else float(imp.max_sample_time or 0.0)
    if imp is not None and imp.holds and dt <= max(top, design.sample_time) * (1 + 1e-12):
        return []
    out = []
    for sl in design.slabs:
        G = sl.K[:, n:]
        lam = np.linalg.eigvals(G)
        rho = float(np.max(np.abs(1.0 + dt * lam)))
        if rho > 1.0:
            # |1 + dt lam| < 1 iff dt < -2 Re(lam) / |lam|^2, possible only when Re(lam) < 0
            if np.all(lam.real < 0.0):
                hint = (f"consider sample_time < "
                        f"{float(np.min(-2.0 * lam.real / np.abs(lam) ** 2)):.3g} s")
            else:
                hint = (f"G_{sl.index} has an eigenvalue with Re >= 0, so no sample time makes "
                        "this factor contract (only the feedback through x can stabilise the "
                        "sampled loop): consider a sample time the implemented-loop "
                        "certificate covers" + (f" (<= {top:.3g})" if top > 0 else
                                                " (`ismpc-gen certify DIR` says which)"))
            out.append(f"sample_time {dt:.3g} s: the sampled input loop of slab {sl.index} is "
                       f"unstable (max |1 + dt eig(G_{sl.index})| = {rho:.3g} > 1, "
                       f"dt*|G| = {dt * float(np.max(np.abs(lam))):.3g}); {hint}")
        if max_norm_xbar is not None:
            k = (design.gamma + sl.alpha + sl.upsilon_coeff * max_norm_xbar) / design.delta
            if dt * k > 2.0:
                out.append(f"sample_time {dt:.3g} s: the smoothed switching term of slab "
                           f"{sl.index} has gain {k:.3g}/s (dt*gain = {dt * k:.3g} > 2): s "
                           "oscillates in the boundary layer; consider a smaller sample_time "
                           "or a larger delta")
    return out


def _sampled(design, c, plant, x0, u0, t_end, dt, tol, controller=None):
    steps = int(round(t_end / dt))
    if steps < 1:
        raise InputError(f"t_end {t_end} is shorter than one sample ({dt})", field="--t-end")
    if controller is None:
        ctrl = reference.Controller(c, x0, u0)
    else:
        ctrl = controller(list(map(float, x0)), list(map(float, u0)))
    F = plant.integrator(dt, tol["rtol"], tol["atol"])
    trace = _Trace()
    x = x0.copy()
    left = None
    status, message = "completed", ""
    max_norm = 0.0
    s_prev = None
    x_prev = None
    for k in range(steps + 1):
        tk = k * dt
        s = np.array(ctrl.surface(list(map(float, x))), dtype=float).ravel()
        xb = np.concatenate([x, np.array(ctrl.u, dtype=float).ravel()])
        max_norm = max(max_norm, float(np.linalg.norm(xb)))
        bound = _box_bound(design, xb)
        region = reference.locate(c, xb)[0]
        trace.t.append(tk)
        trace.z.append(np.concatenate([xb, s]))
        trace.region.append(region)
        if trace.region[-2:-1] and trace.region[-2] != region:
            trace.switches.append({"time": tk, "from": int(trace.region[-2]), "to": int(region)})
        sn, xn = float(np.linalg.norm(s)), float(_x_measure(x, tol))
        if s_prev is not None and (s_prev < tol["s"]) != (sn < tol["s"]):
            trace.s_cross.append((tk, -1 if sn < tol["s"] else +1))
        if x_prev is not None and (x_prev < 1.0) != (xn < 1.0):
            trace.x_cross.append((tk, -1 if xn < 1.0 else +1))
        s_prev, x_prev = sn, xn
        if bound is not None:
            left = {"time": tk, "bound": bound}
            status, message = "left_region", f"left X x U at t={tk:.6g} s ({bound})"
            break
        if k == steps:
            break
        u = np.array(ctrl.step(list(map(float, x)), dt), dtype=float).ravel()
        if not np.all(np.isfinite(u)) or getattr(ctrl, "status", 0) & reference.NONFINITE:
            status, message = "failed", f"the controller overflowed at t={tk:.6g} s"
            break
        xu = np.concatenate([x, u])
        bound_u = _box_bound(design, xu)
        if bound_u is not None and bound_u.split()[0] in design.inputs:
            # u jumps at the sample instant: the held input leaves U there.
            trace.t.append(tk)
            trace.z.append(np.concatenate([xu, np.ravel(ctrl.surface(list(map(float, x))))]))
            trace.region.append(region)
            left = {"time": tk, "bound": bound_u}
            status, message = "left_region", f"left X x U at t={tk:.6g} s ({bound_u})"
            break
        x_next = np.array(F(x0=x, p=u)["xf"], dtype=float).ravel()
        if not np.all(np.isfinite(x_next)):
            status, message = "failed", f"the plant integration failed at t={tk:.6g} s"
            break
        hit = _exit_within(design, plant, x, x_next, u, tk, dt, tol)
        if hit is not None:
            t_hit, bnd, x_hit = hit
            trace.t.append(t_hit)
            trace.z.append(np.concatenate([x_hit, u,
                                           np.ravel(ctrl.surface(list(map(float, x_hit))))]))
            trace.region.append(region)
            left = {"time": t_hit, "bound": bnd}
            status, message = "left_region", f"left X x U at t={t_hit:.6g} s ({bnd})"
            break
        x = x_next
    warnings = sampled_loop_warnings(design, dt, max_norm)
    return _finish(design, "sampled", trace, left, x0, u0, steps * dt, dt, tol, status,
                   message, warnings, stats={"samples": len(trace.t)})


def _exit_within(design, plant, x, x_next, u, tk, dt, tol):
    """Locate an exit of X within one held-input interval with an event function.

    Refines with ``solve_ivp`` when the end point is outside X, or when either end is closer
    to a face than ``dt`` times the speed (an excursion that comes back within the sample).
    """
    n = design.n
    lo, hi = design.lower[:n], design.upper[:n]
    speed = np.maximum(np.abs(plant.f(np.concatenate([x, u]))),
                       np.abs(plant.f(np.concatenate([x_next, u]))))
    margin = 2.0 * dt * speed
    near = np.minimum(np.minimum(x - lo, hi - x), np.minimum(x_next - lo, hi - x_next))
    if np.all(near > margin):
        return None
    names = design.states

    def face(k, upper):
        def ev(t, y):
            return (hi[k] - y[k]) if upper else (y[k] - lo[k])
        ev.terminal = True
        ev.direction = -1
        return ev

    evs = [face(k, up) for k in range(n) for up in (False, True)]
    sol = solve_ivp(lambda t, y: plant.f(np.concatenate([y, u])), (tk, tk + dt), x,
                    method="DOP853", rtol=tol["rtol"], atol=tol["atol"], events=evs)
    for k, tev in enumerate(sol.t_events):
        if len(tev):
            j, up = divmod(k, 2)
            return float(tev[0]), f"{names[j]} {'upper' if up else 'lower'}", sol.y_events[k][0]
    return None


def load_generated_controller(path: str | Path):
    """The ``Controller`` class of a generated pure-Python module (``python/<name>.py``).

    Loaded from its file, without importing the render stage, for
    ``simulate(..., mode="sampled", controller=...)``.
    """
    import importlib.util

    p = Path(path)
    spec = importlib.util.spec_from_file_location(f"_ismpc_generated_{p.stem}", p)
    if spec is None or spec.loader is None:
        raise InputError(f"cannot load {p} as a Python module", field="controller")
    module = importlib.util.module_from_spec(spec)
    try:
        spec.loader.exec_module(module)
    except (OSError, SyntaxError) as exc:
        raise InputError(f"cannot load {p}: {exc}", field="controller") from None
    if not hasattr(module, "Controller"):
        raise InputError(f"{p} defines no Controller class", field="controller",
                         hint="Consider re-rendering it with `ismpc-gen render`")
    return module.Controller


# ----------------------------------------------------------------------------- outputs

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
    from . import plots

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
