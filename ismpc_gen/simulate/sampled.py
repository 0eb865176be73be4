"""The sampled loop: the controller stepping every ``sample_time`` with the input held, the
plant integrated between the samples (an exit of X within a sample located by an event
function), and the warnings of an unstable sampled input loop."""

from __future__ import annotations

import numpy as np
from scipy.integrate import solve_ivp

from .. import reference
from ..design import Design
from ..errors import InputError
from .trace import _box_bound, _finish, _Trace, _x_measure


def sampled_loop_warnings(design: Design, dt: float, max_norm_xbar: float | None = None
                          ) -> list[str]:
    """Stability of the sampled input loop: ``u_{k+1} = (I + dt H_i G_i) u_k + ...``.

    The step updates ``u`` by ``dt H_i udot`` (``H_i`` the record's ``gains.input_hold``, the
    identity without it). Its input loop contracts when ``|1 + dt lambda(H_i G_i)| < 1``: with
    the hold ``phi(G_i dt)`` at the same ``dt`` this is ``e^{G_i dt}``, stable whenever ``G_i``
    is; forward Euler (``H = I``) is unstable when ``|1 + dt lambda(G_i)| > 1`` (``dt |G_i| >
    2`` for a real negative ``G_i``), and so is a hold made for another ``dt``. The smoothed
    switching term adds a gain up to ``(gamma + alpha_i + upsilon_coeff_i ||xbar||) / delta``
    on ``s``; ``dt`` times it above 2 makes ``s`` oscillate inside the boundary layer. Returns
    one warning per offending slab, each with what to do; none when the implemented-loop
    certificate covers ``dt`` (up to its largest certified sample time): then the loop is
    proved, whatever these factors say.
    """
    n = design.n
    imp = None if design.certificate is None else design.certificate.implemented
    top = 0.0 if imp is None else float(imp.max_sample_time or 0.0)
    if imp is not None and imp.holds and dt <= max(top, design.sample_time) * (1 + 1e-12):
        return []
    out = []
    for sl in design.slabs:
        G = reference.step_gains(sl.H, sl.K, sl.D)[0][:, n:]    # H_i G_i: the step's input loop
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
