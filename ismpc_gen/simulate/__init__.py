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

CasADi objects are built and used inside this package only.

The package: ``result`` (:class:`SimResult`, its summary and outputs), ``inputs`` (a start as
text, a mapping or an array), ``horizon`` (the default ``t_end`` and the tolerances of a run),
``plant`` (:class:`Plant`), ``trace`` (what a run records, the result built from it),
``continuous`` (the ODE loop and its events), ``sampled`` (the sampled loop) and ``run``
(:func:`simulate`, the generated controller class).
"""

from __future__ import annotations

from .horizon import (
    HORIZON_MARGIN,
    NOMINAL_SHARE,
    X_TOL,
    default_horizon,
    horizon_and_tolerances,
)
from .inputs import DEGREE, RADIAN, parse_assignments
from .plant import Plant
from .result import (
    COMPUTED_DIGITS,
    NOISE_FLOOR,
    SimResult,
    _c,  # noqa: F401  (montecarlo writes its records with the same digits)
    _r,  # noqa: F401
    certified_level,
    summary_bytes,
    summary_lines,
    write_outputs,
)
from .run import METHODS, MODES, load_generated_controller, simulate
from .sampled import sampled_loop_warnings
from .trace import _crossing_time  # noqa: F401  (batchsim's crossing times)

__all__ = [
    "COMPUTED_DIGITS",
    "DEGREE",
    "HORIZON_MARGIN",
    "METHODS",
    "MODES",
    "NOISE_FLOOR",
    "NOMINAL_SHARE",
    "RADIAN",
    "X_TOL",
    "Plant",
    "SimResult",
    "certified_level",
    "default_horizon",
    "horizon_and_tolerances",
    "load_generated_controller",
    "parse_assignments",
    "sampled_loop_warnings",
    "simulate",
    "summary_bytes",
    "summary_lines",
    "write_outputs",
]
