"""The horizon and tolerances of a run: the default ``t_end`` from the design's own decay
(:func:`default_horizon`) and the tolerances a run is judged by
(:func:`horizon_and_tolerances`)."""

from __future__ import annotations

import math

import numpy as np

from ..design import Design
from ..errors import InputError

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
    from ..design import lookup_or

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


def horizon_and_tolerances(design: Design, t_end, x_tol, s_tol, rtol, atol):
    """The horizon of a run and the tolerances it is judged by (see
    :func:`ismpc_gen.simulate.simulate`).

    Parameters
    ----------
    design : Design
    t_end : float or None
        The end time in the design's time unit; None for :func:`default_horizon`.
    x_tol : float or None
        "Converged": every state within this fraction of its own half-width of X; None for
        :data:`X_TOL`.
    s_tol : float or None
        "Sliding reached": the tolerance on ``||s||``; None for ``design.delta``.
    rtol, atol : float
        The integrator's tolerances (recorded as they are).

    Returns
    -------
    t_end : float
        The end time.
    note : str
        How the default ``t_end`` was chosen ("" when it was given).
    tolerances : dict
        ``{"s", "x", "x_abs", "rtol", "atol"}``: ``x_abs`` is ``x_tol`` times each state's
        half-width of X.

    Raises
    ------
    InputError
        ``x_tol`` or ``t_end`` not a positive finite number (naming ``--x-tol``, ``--t-end``).
    """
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
