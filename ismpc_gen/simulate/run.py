"""A run: :func:`simulate` (the mode, the start in deviations, the horizon and tolerances),
and the ``Controller`` class of a generated Python module, loaded from its file
(:func:`load_generated_controller`) or driven in deviations."""

from __future__ import annotations

import math
from collections.abc import Sequence
from pathlib import Path

import numpy as np

from .. import reference
from ..design import Design
from ..errors import InputError
from .continuous import _continuous
from .horizon import horizon_and_tolerances
from .inputs import _vector
from .plant import Plant
from .result import SimResult
from .sampled import _sampled

MODES = ("continuous", "sampled")
METHODS = ("Radau", "BDF", "LSODA")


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
    t_end, note, tol = horizon_and_tolerances(design, t_end, x_tol, s_tol, rtol, atol)
    n = design.n
    eq = design.xbar_eq if design.equilibrium and physical else None
    units = dict(design.units)
    x0v = _vector(x0, design.states, "--x0", units, None if eq is None else eq[:n])
    u0v = _vector(u0, design.inputs, "--u0", units, None if eq is None else eq[n:])
    if controller is not None and design.equilibrium:
        controller = _physical_controller(controller, design.xbar_eq, n)
    plant = plant if plant is not None else Plant(design)
    # continuous: the law of eqs. cont + resurf itself; sampled: the generated step's constants
    c = reference.constants(design, step=mode != "continuous")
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
