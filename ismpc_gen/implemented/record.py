"""The record of :mod:`ismpc_gen.implemented`: ``certificate.implemented`` of a design.json
tree, its re-check against the record (:func:`checks`) and the plain lines that say which loop
is certified (:func:`summary`, :func:`rounding_text`)."""

from __future__ import annotations

import math

import numpy as np

from ..certify import LmiCheck
from .ellipsoid import _axis_widths, set_extent
from .levels import LoopLevel, _sampled, _sampled_level, at_sample_time, max_sample_time
from .loopdata import box_level, loop_data
from .rounding import ROUNDING_PRECISIONS

#: What the certificate covers, word for word in design.json, report.md and the headers.
LOOP = ("the generated step: sgn(s) smoothed to s/(||s|| + delta), u += dt H_i udot (H_i: the "
        "input's own loop held exactly over the design's dt, gains.input_hold; I: forward "
        "Euler), the plant input held between samples (zero-order hold)")
#: The record's text when the precision is not known (no certificate could be derived).
ROUNDING = ("rounding is not covered: neither of the step's single- or double-precision "
            "operations nor of its precomputed constants (M_i = S [A_i B_i; K_i], c_i, S_u^-1)")
#: What the rounding claim does not cover, word for word in the summary.
NOT_COVERED = ("not covered: the conversion of the sensor value to that precision, the slab "
               "lookup when theta^T xbar is within rounding of a breakpoint, subnormal or "
               "flushed-to-zero intermediate results, the continuous-time limit (exact "
               "arithmetic)")
#: A partition into cells: its lookup's part of :data:`NOT_COVERED`.
CELL_LOOKUP = ("the cell lookup when theta^T xbar or an added direction's coordinate is")


def loop_set(data: dict) -> tuple[np.ndarray, float]:
    """``(P, c)`` of the set ``{xbar^T P xbar <= c}`` the implemented-loop argument at the
    spec's sample time keeps the loop in (between samples too): Theorem 2's ``P`` and the ideal
    level, or, where ``certificate.implemented.lyapunov`` is ``"sampled"``, the record's
    ``P_d`` and its box-inscribed level. The start set and the ultimate set
    (``certificate.implemented.sampled``) are level sets of the same ``P``."""
    cert = data["certificate"]
    if (cert.get("implemented") or {}).get("lyapunov") == "sampled":
        P = np.asarray(cert["sampled_lyapunov"]["P"], float)
        lower, upper = data["region"]["lower"], data["region"]["upper"]
        return P, box_level(P, lower, upper)
    return (np.asarray(cert["theorem2"]["P"], float), float(cert["invariant_set"]["level"]))


def _finite(v: float) -> float | None:
    return float(v) if math.isfinite(v) else None


def _level_record(P: np.ndarray, lv: LoopLevel) -> dict:
    """One level of the record; ``None`` where a bound is infinite (JSON has no inf)."""
    ok = lv.holds
    return {"sample_time": lv.dt, "holds": ok, "s_max": _finite(lv.s_max),
            "rho": _finite(lv.rho), "level": lv.level,
            "extent": set_extent(P, lv.level) if ok else None,
            "axis_intercepts": _axis_widths(P, lv.level) if ok else None,
            "ultimate_level": _finite(lv.ultimate) if ok else None,
            "ultimate_extent": set_extent(P, (math.sqrt(lv.ultimate) + lv.rho) ** 2)
            if ok else None,
            "reason": lv.reason}


def certificate(data: dict, precision: str = "single") -> dict:
    """``certificate.implemented`` of a design.json tree (see the module docstring), the
    rounding of the step rendered in ``precision`` (single: the firmware build) covered."""
    lyap = "sampled" if (data.get("certificate") or {}).get("sampled_lyapunov") else "theorem2"
    try:
        k0 = loop_data(data, precision=precision)
        # the sampled-data argument uses the record's P_d where it has one (module docstring
        # of ismpc_gen.implemented, "Lyapunov matrix"); the limit dt -> 0 is Theorem 2's P
        k = k0 if lyap == "theorem2" else loop_data(data, precision=precision, lyapunov=lyap)
    except (KeyError, ValueError, TypeError, IndexError, np.linalg.LinAlgError) as exc:
        return {"loop": LOOP, "rounding": ROUNDING, "holds": False,
                "reason": f"cannot be derived from the record: {exc}"}
    dt = float(data["gains"]["sample_time"])
    cont = at_sample_time(k0, 0.0)
    nums = _sampled(k, dt)
    samp = _sampled_level(dt, nums)
    sb = None if isinstance(nums, str) else nums.s
    rd = k.rounding
    return {
        "loop": LOOP, "rounding": rd.precision, "holds": samp.holds,
        "reason": samp.reason,
        "form": "paper" if k.paper_form else "exact",
        "lyapunov": lyap,
        "continuous": _level_record(k0.P, cont),
        "sampled": _level_record(k.P, samp),
        "max_sample_time": max_sample_time(k, dt),
        "argument": ("sampled-data (steps 2, 3'): each slab's one-sample linear map of s and "
                     "of the state exact; rounding (step 2') as bounded disturbances"),
        "constants": {"a_max": k.a_max, "matched_error": k.a_e, "decay": list(k.mu),
                      "slabs_in_set": list(k.in_set),
                      "sampled_decay": None if isinstance(nums, str) else [
                          r.mu_d for r in nums.rates],
                      "f_max": k.f_max, "L_x": k.L_x, "L_u": k.L_u,
                      "enclosed_on": set_extent(k.P, k.c),
                      "s_sampling": None if sb is None else sb.d,
                      # sqrt(V(xbar_k)) <= s_sampling_cap at every sample, proved back by
                      # the state argument (sampled_bounds, "the cap on v")
                      "s_sampling_cap": None if sb is None or not math.isfinite(sb.v)
                      else sb.v,
                      "rounding_unit": rd.unit, "rounding_chain": rd.chain,
                      "rounding_gamma": rd.gamma_k,
                      "rounding_u": None if sb is None else sb.eu,
                      "rounding_integral": None if sb is None else sb.eI,
                      "rounding_s": None if sb is None else sb.ds},
    }


def _rel(a: float, b: float) -> float:
    """Signed relative excess of ``a`` over ``b``."""
    if a == b:
        return 0.0
    return (a - b) / max(abs(b), 1e-300)


def checks(data: dict) -> list[LmiCheck]:
    """Re-derive ``certificate.implemented`` and compare it with the record.

    Rows: ``implemented.loop`` (the stored claim at the spec's sample time is re-proved: the
    stored level is at most the re-derived one) and ``implemented.max_dt`` (the stored largest
    sample time is at most the re-derived one). A record without the field gives one row that
    says the implemented loop is not certified (not a failure of the ideal-loop certificate).
    """
    stored = (data.get("certificate") or {}).get("implemented")
    if not stored:
        return [LmiCheck("implemented.loop", None, 0.0, True,
                         "the record has no implemented-loop certificate",
                         "only the ideal sliding motion (s = 0) is certified")]
    prec = stored.get("rounding")
    again = certificate(data, precision=prec if prec in ROUNDING_PRECISIONS else "single")
    out = []
    s_lv = (stored.get("sampled") or {}).get("level", 0.0) if stored.get("holds") else 0.0
    a_lv = again["sampled"]["level"] if again.get("holds") else 0.0
    ok = bool(not stored.get("holds") or (again.get("holds") and s_lv <= a_lv * (1 + 1e-9)))
    detail = (f"level {a_lv:.6g} at dt = {data['gains']['sample_time']:g} s re-derived "
              f"(record {s_lv:.6g})" if ok else
              f"the record claims level {s_lv:.6g} but the re-derivation gives "
              f"{a_lv:.6g}: {again.get('reason', '')}")
    out.append(LmiCheck("implemented.loop", None, _rel(s_lv, a_lv) if a_lv else
                        (0.0 if not s_lv else math.inf), ok, None, detail))
    s_dt = float(stored.get("max_sample_time", 0.0))
    a_dt = float(again.get("max_sample_time", 0.0))
    ok_dt = s_dt <= a_dt * (1 + 1e-6)
    out.append(LmiCheck("implemented.max_dt", None, _rel(s_dt, a_dt) if a_dt else
                        (0.0 if not s_dt else math.inf), ok_dt, None,
                        f"largest certified sample time {a_dt:.4g} s (record {s_dt:.4g} s)"))
    return out


def _axes(names, hw) -> str:
    return ", ".join(f"|{k}| <= {v:.4g}" for k, v in zip(names, hw))


def summary(data: dict) -> list[str]:
    """Plain lines saying which loop is certified (design, certify, report.md, the headers)."""
    imp = (data.get("certificate") or {}).get("implemented")
    if not imp:
        return ["implemented loop: not certified (the record has no implemented-loop "
                "certificate); only the ideal sliding motion s = 0 is"]
    names = list(data["system"]["states"]) + list(data["system"]["inputs"])
    dt = float(data["gains"]["sample_time"])
    mode = str((data.get("bounds") or {}).get("mode"))
    cond = "" if mode == "certified" else f", for the stored {mode} eps only"
    lines = [f"implemented loop ({imp['loop']}{cond}):"]
    samp, cont = imp.get("sampled") or {}, imp.get("continuous") or {}
    sampled_p = imp.get("lyapunov") == "sampled"
    V = ("V_d(xbar) <= {lv:.6g} (V_d = xbar^T P_d xbar, P_d = certificate.sampled_lyapunov.P "
         "solved for the sampled loop, s(0) = 0)" if sampled_p else
         "V(xbar) <= {lv:.6g} (V = xbar^T P xbar, s(0) = 0)")
    if imp.get("holds"):
        lines.append(f"  certified at the spec's sample time {dt:g} s: starts with "
                     f"{V.format(lv=samp['level'])} stay in "
                     f"X x U; that start set has extent (others free) "
                     f"{_axes(names, samp['extent'])} and meets each axis (others 0) at "
                     + ", ".join(f"{k} {v:.4g}" for k, v in zip(names,
                                                               samp['axis_intercepts'])))
        ult, rho = samp.get("ultimate_level"), samp.get("rho")
        vd = "V_d" if sampled_p else "V"
        line = (f"  ultimate set, proved for W = {vd}(xbar - R2 S_u^-1 s), not {vd}(xbar): W "
                f"at the samples enters W <= {ult:.3g}")
        if rho is not None and samp.get("ultimate_extent"):
            line += (f"; with ||R2 S_u^-1 s||_P <= rho = {rho:.3g}, then {vd}(xbar) <= "
                     f"(sqrt({ult:.3g}) + rho)^2 = {(math.sqrt(ult) + rho) ** 2:.3g} at the "
                     f"samples: {_axes(names, samp['ultimate_extent'])}")
        lines.append(line)
    else:
        lines.append(f"  NOT certified at the spec's sample time {dt:g} s: "
                     f"{samp.get('reason') or imp.get('reason', '')}")
    consts = imp.get("constants") or {}
    dec = consts.get("sampled_decay")
    if dec:
        on = consts.get("slabs_in_set")
        cont_dec = consts["decay"] if on is None else [consts["decay"][i] for i in on]
        where = "" if on is None or len(on) == len(consts["decay"]) else (
            f" (the {len(on)} of {len(consts['decay'])} slabs that meet the set)")
        if sampled_p:
            lines.append(f"  decay of V_d per slab over one sample of {dt:g} s: at least "
                         f"{min(dec):.3g}/s{where}")
        else:
            lines.append(f"  decay of V per slab at {dt:g} s: at least {min(dec):.3g}/s "
                         f"(continuous time: at least {min(cont_dec):.3g}/s){where}")
    d, cap = consts.get("s_sampling"), consts.get("s_sampling_cap")
    if imp.get("holds") and d is not None and cap is not None:
        vd = "V_d" if sampled_p else "V"
        lines.append(f"  sampling error of s per sample <= {d:.3g}, bounded on sqrt({vd}(xbar_k))"
                     f" <= {cap:.4g} at the samples, which the state argument proves back")
    top = float(imp.get("max_sample_time") or 0.0)
    if top > 0.0:
        lines.append(f"  largest certified sample time {top:.3g} s ({top / dt:.3g} x the spec's)")
    if cont.get("holds"):
        which = ", Theorem 2's P" if sampled_p else ""
        lines.append(f"  continuous-time limit (dt -> 0{which}): V <= {cont['level']:.6g}, "
                     f"|s| <= {cont['s_max']:.3g}")
    elif cont:
        lines.append(f"  not certified even as dt -> 0: {cont.get('reason', '')}")
    lines.append("  " + rounding_text(imp, cells=bool(
        (data.get("partition") or {}).get("directions"))))
    return lines


def rounding_text(imp: dict, cells: bool = False) -> str:
    """What the record's claim covers of rounding (one line of :func:`summary`); ``cells``: a
    partition into cells, whose lookup also compares each added coordinate."""
    prec = imp.get("rounding")
    if prec not in ROUNDING_PRECISIONS:
        return str(prec or ROUNDING)
    k = imp.get("constants") or {}
    eu, ei = k.get("rounding_u"), k.get("rounding_integral")
    nums = (f" (per step |u_k+1| off by <= {eu:.2g}, the integral term by <= {ei:.2g})"
            if eu is not None and ei is not None else "")
    return (f"rounding of the {prec}-precision step (its operations in any order and its "
            f"printed constants; M_i, c_i, S_u^-1 as computed in double at render time) is "
            f"covered as a bounded disturbance of u, of the integral term and of s{nums}"
            + (" (a double-precision build rounds less: it is covered too)"
               if prec == "single" else "") + "; "
            + (NOT_COVERED.replace("the slab lookup when theta^T xbar is", CELL_LOOKUP)
               if cells else NOT_COVERED))
