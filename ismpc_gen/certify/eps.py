"""Where Theorem 2's eps come from (:mod:`ismpc_gen.certify`, eq. ``erro1``): the pair each
slab uses against the bounds record (``bounds.record``, ``theorem2.eps``) and against the
attained lower ends of the sups (``bounds.attained``)."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ..checks import LmiCheck
from ..design import lookup, lookup_or
from ..options import BOUNDS_MODES, CERTIFIED, EXPLICIT
from .records import RTOL, _rel_gap, _row, _short


def _bracket(entry, key: str) -> float | None:
    b = entry.get(key) if isinstance(entry, dict) else None
    if not isinstance(b, dict) or b.get("lower") is None:
        return None
    return float(b["lower"])


def slab_radii(theta: np.ndarray, lo: float, hi: float, lower: np.ndarray,
           upper: np.ndarray, cuts=()) -> tuple[float, float]:
    """(lower bound of min ||xbar||, upper bound of max ||xbar||) on {lo <= theta^T xbar <= hi}
    intersected with the box; for a cell also with its added intervals ``cuts`` (``(xbar
    index, lower, upper)`` or the record's ``{"index", "lower", "upper"}``)."""
    tn = float(np.linalg.norm(theta))
    rmin = 0.0 if lo <= 0.0 <= hi else min(abs(lo), abs(hi)) / tn
    a, b = np.array(lower, dtype=float), np.array(upper, dtype=float)
    for c in cuts:
        j, cl, ch = (int(c["index"]), float(c["lower"]), float(c["upper"])) \
            if isinstance(c, dict) else (int(c[0]), float(c[1]), float(c[2]))
        a[j], b[j] = max(a[j], cl), min(b[j], ch)
        if not cl <= 0.0 <= ch:         # |xbar_j| >= its distance from 0 on the cell
            rmin = max(rmin, min(abs(cl), abs(ch)))
    nz = np.flatnonzero(theta)
    if nz.size == 1:                        # a slab on one coordinate: clip that axis
        k = int(nz[0])
        e1, e2 = sorted((lo / theta[k], hi / theta[k]))
        a[k], b[k] = max(a[k], e1), min(b[k], e2)
    rmax = float(np.linalg.norm(np.maximum(np.abs(a), np.abs(b))))
    return rmin, rmax


def brackets_cover(entry: dict, a: float, b: float, rmin: float, rmax: float) -> bool:
    """Do the slab's certified sups alone prove ``||e|| <= a ||xbar|| + b`` on the slab?

    ``||e|| <= min(R ||xbar||, A)`` with R, A the upper ends of ``error_ratio``/``error_abs``;
    ``min(R r, A) - a r - b`` is concave in r, so it is checked at r_min, r_max and the kink.
    """
    er, ea = entry.get("error_ratio") or {}, entry.get("error_abs") or {}
    if er.get("upper") is None or ea.get("upper") is None:
        return False
    R, A = float(er["upper"]), float(ea["upper"])
    pts = [rmin, rmax] + ([min(max(A / R, rmin), rmax)] if R > 0 else [])
    return all(min(R * r, A) <= a * r + b for r in pts)


def _eps_checks(data: dict, raw: list, eps: list, lower: np.ndarray,
                upper: np.ndarray) -> list[LmiCheck]:
    """Where Theorem 2's eps come from (eq. ``erro1``): ``bounds.record``, ``theorem2.eps`` and
    ``bounds.attained`` rows.

    ``theorem2.eps`` (slab i): the pair used equals ``slabs[i].eps``; without ``per_slab_eps``
    it is >= the global value (``bounds.eps_f0.value`` on the origin slab, ``eps_f``/``eps_g``
    elsewhere); in mode "certified" it is >= the certified upper bound it stands for
    (``bounds.eps_*.upper``; on the origin slab also ``slabs[o].error_ratio.upper``).

    ``bounds.attained`` (slab i): necessary conditions from the *attained* lower bounds. Origin:
    eps_f0 >= sup ||e_0||/||xbar|| >= lower. Slab j with (a, b): ||e|| <= a ||xbar|| + b on the
    slab needs ``ratio_lower <= a + b / r_min`` and ``abs_lower <= a r_max + b`` (r_min, r_max
    bounds of ||xbar|| on the slab in the box). Failing them, the certificate does not cover
    the plant: a failure in mode "certified", a warning (ok stays True) for explicit or
    sampled eps, which the user chose.
    """
    mode = str(lookup(data, "bounds.mode"))
    ev = {k: lookup(data, f"bounds.{k}") for k in EPS_KEYS}
    out = [_bounds_record_row(data, mode, ev)]
    L = len(raw)
    if len(eps) != L:
        out.append(_row("theorem2.eps", None, float("inf"), False,
                        f"{len(eps)} eps pairs for {L} slabs"))
        return out
    ctx = _EpsContext(
        certified=mode == CERTIFIED,
        per_slab=bool(lookup_or(data, "provenance.options.per_slab_eps", False)),
        theta=np.asarray(lookup(data, "partition.theta"), float), lower=lower, upper=upper,
        value={k: float(v["value"]) for k, v in ev.items()},
        upper_end={k: (None if v.get("upper") is None else float(v["upper"]))
                   for k, v in ev.items()})
    for i, s in enumerate(raw):
        out.append(_slab_eps_row(ctx, i, s, eps[i]))
    # necessary conditions from the attained lower bounds
    f0_lower = ev["eps_f0"].get("lower")
    for i, s in enumerate(raw):
        out.append(_attained_row(ctx, mode, i, s, eps[i], f0_lower))
    return out


#: The warning of a per-slab pair the stored brackets do not imply (the bounds stage proved the
#: pair itself): only ``certify``'s interval proof settles it, so only ``certify --fast`` (which
#: skips that proof) prints it; the readers that refuse uncertified records do not.
PAIR_BY_PROOF = ("per-slab pair not implied by the stored brackets (the bounds stage proved the "
                 "pair itself): `ismpc-gen certify DIR` without --fast proves it from "
                 "system.dynamics")


#: The global eps of the bounds stage, in the order (eps_f0, eps_f, eps_g).
EPS_KEYS = ("eps_f0", "eps_f", "eps_g")


@dataclass(frozen=True, eq=False)
class _EpsContext:
    """What every slab's eps check reads: the mode, the options, the partition and box, and
    the global eps (their values and certified upper ends)."""

    certified: bool
    per_slab: bool
    theta: np.ndarray
    lower: np.ndarray
    upper: np.ndarray
    value: dict
    upper_end: dict


def _bounds_record_row(data: dict, mode: str, ev: dict) -> LmiCheck:
    """``bounds.record``: a known mode, every eps obtained by it, explicit eps as given."""
    methods = {str(v.get("method")) for v in ev.values()}
    ok = mode in BOUNDS_MODES and methods == {mode}
    detail = f"bounds.mode {mode!r}, eps methods {sorted(methods)}"
    if ok and mode == EXPLICIT:
        given = lookup_or(data, "provenance.options.eps", None)
        values = [float(ev[k]["value"]) for k in EPS_KEYS]
        if given is not None and _rel_gap(values, given) > RTOL:
            ok = False
            detail += f"; eps values {values} differ from options.eps {list(given)}"
    return _row("bounds.record", None, 0.0 if ok else 1.0, ok, detail)


def _slab_eps_row(ctx: _EpsContext, i: int, s: dict, pair) -> LmiCheck:
    """``theorem2.eps`` of slab i: see :func:`_eps_checks`."""
    a, b = (float(v) for v in pair)
    origin = bool(s["contains_origin"])
    stored = s.get("eps") or {}
    short, why = -np.inf, []
    if not (np.isfinite(a) and np.isfinite(b) and a >= 0 and b >= 0):
        short, why = np.inf, [f"eps ({a:.4g}, {b:.4g}) must be finite and >= 0"]
    g = _rel_gap([a, b], [float(stored.get("f", np.nan)), float(stored.get("g", np.nan))])
    if not g <= RTOL:
        short = max(short, g if np.isfinite(g) else np.inf)
        why.append(f"eps used ({a:.6g}, {b:.6g}) differ from slabs[{i}].eps "
                   f"({stored.get('f')}, {stored.get('g')})")
    need: list[tuple[str, float, float]] = []     # (what, required, used)
    if not ctx.per_slab:
        if origin:
            need.append(("bounds.eps_f0.value", ctx.value["eps_f0"], a))
        else:
            need += [("bounds.eps_f.value", ctx.value["eps_f"], a),
                     ("bounds.eps_g.value", ctx.value["eps_g"], b)]
    warning = None
    if ctx.certified:
        short, warning = _certified_needs(ctx, i, s, a, b, origin, need, why, short)
    for what, req, used in need:
        sh = _short(req, used)
        if sh > RTOL:
            why.append(f"eps {used:.6g} below {what} = {req:.6g}")
        short = max(short, sh)
    return _row("theorem2.eps", i, 0.0 if short == -np.inf else short, short <= RTOL,
                "; ".join(why) or f"eps ({a:.6g}, {b:.6g}) as recorded in bounds", warning)


def _certified_needs(ctx: _EpsContext, i: int, s: dict, a: float, b: float, origin: bool,
                     need: list, why: list, short: float) -> tuple[float, str | None]:
    """Mode "certified": add to ``need`` the certified upper ends slab i's pair must reach
    (``why`` gets what is missing). Returns the updated shortfall and the warning, if any."""
    up = ctx.upper_end
    if origin:
        er = s.get("error_ratio") or {}
        for what, v in (("bounds.eps_f0.upper", up["eps_f0"]),
                        (f"slabs[{i}].error_ratio.upper", er.get("upper"))):
            if v is None:
                short = np.inf
                why.append(f"{what} is missing (certified mode)")
            else:
                need.append((what, float(v), a))
    elif not ctx.per_slab:
        for key, used in (("eps_f", a), ("eps_g", b)):
            if up[key] is None:
                short = np.inf
                why.append(f"bounds.{key}.upper is missing")
            else:
                need.append((f"bounds.{key}.upper", up[key], used))
    elif not brackets_cover(s, a, b, *slab_radii(ctx.theta, float(s["lower"]),
                                                 float(s["upper"]), ctx.lower, ctx.upper,
                                                 s.get("cuts") or ())):
        return short, PAIR_BY_PROOF
    return short, None


def _attained_row(ctx: _EpsContext, mode: str, i: int, s: dict, pair,
                  f0_lower) -> LmiCheck:
    """``bounds.attained`` of slab i: the pair is not below the attained lower bounds."""
    a, b = (float(v) for v in pair)
    lo, hi = float(s["lower"]), float(s["upper"])
    rl = _bracket(s, "error_ratio")
    conds: list[tuple[str, float, float]] = []
    if s["contains_origin"]:
        lows = [v for v in (rl, f0_lower) if v is not None]
        if lows:
            conds.append(("sup ||e_0||/||xbar||", max(float(v) for v in lows), a))
    else:
        rmin, rmax = slab_radii(ctx.theta, lo, hi, ctx.lower, ctx.upper, s.get("cuts") or ())
        al = _bracket(s, "error_abs")
        if rl is not None and rmin > 0:
            conds.append(("sup ||e||/||xbar|| (vs eps_f + eps_g/r_min)", rl, a + b / rmin))
        if al is not None:
            conds.append(("sup ||e|| (vs eps_f r_max + eps_g)", al, a * rmax + b))
    short, why = -np.inf, []
    for what, req, have in conds:
        sh = _short(req, have)
        short = max(short, sh)
        if sh > RTOL:
            why.append(f"{what}: attained {req:.4g} > {have:.4g}")
    bad = short > RTOL
    msg = "; ".join(why)
    if bad and not ctx.certified:
        msg = (f"{mode} eps do not bound the PALM error on slab {i} ({msg}): the certificate "
               "does not cover the plant")
    return _row("bounds.attained", i, short if conds else 0.0, not (bad and ctx.certified),
                msg or "eps not below the attained lower bounds",
                msg if bad and not ctx.certified else None)
