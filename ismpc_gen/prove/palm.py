"""The model of a design.json re-derived from its text (:mod:`ismpc_gen.prove`): the exact
dynamics and Jacobian, every slab's PALM at its operating point (eq. ``pls``) and its (Q_i,
f_i) (eq. ``par3``), checked against what the record stores (``proof.partition``,
``proof.palm``)."""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import sympy as sp

from ..cells import cell_count, cell_cuts, cut_box, holds_origin, separating_slab
from ..checks import LmiCheck
from ..expr import rational_text
from .tape import _rat, exact

PALM_RTOL = 1e-9          # stored A/B/C/Q/f against the re-derivation


@dataclass(frozen=True, eq=False)
class RecordPalm:
    """The model of a design.json re-derived from its text, next to what the record stores.

    ``f`` and ``jacobian`` are exact (every float of the parsed expression as its rational).
    ``derived[i]`` holds the re-derived ``A, B, C`` (at ``slabs[i].operating_point``) and
    ``Q, f`` (eq. ``par3``, from ``partition``); ``stored[i]`` the record's.
    """

    states: tuple[str, ...]
    inputs: tuple[str, ...]
    symbols: tuple[sp.Symbol, ...]
    f: tuple[sp.Expr, ...]
    jacobian: tuple[tuple[sp.Expr, ...], ...]
    lower: np.ndarray
    upper: np.ndarray
    theta: np.ndarray
    breakpoints: np.ndarray
    stored: tuple[dict, ...]
    derived: tuple[dict, ...]
    eps: tuple[tuple[float, float], ...]
    rows: tuple[int, ...] | None
    mode: str
    #: partition.directions of a partition into cells ((xbar index, breakpoints)), or ()
    directions: tuple = ()

    @property
    def theta_slabs(self) -> int:
        """The slab count along theta (len(stored) over the cells per slab)."""
        return len(self.stored) // cell_count(self.directions)

    @property
    def n(self) -> int:
        return len(self.states)

    @property
    def N(self) -> int:
        return len(self.symbols)


def _eval30(e: sp.Expr, subs: dict) -> float:
    v = e.xreplace(subs) if subs else e
    return float(sp.N(v, 30))


def palm_from_record(data: dict) -> RecordPalm:
    """Re-parse ``system.parameters``/``system.dynamics`` and re-derive every slab's PALM
    (eq. ``pls``) at its stored operating point, and its (Q_i, f_i) (eq. ``par3``) from
    ``partition``. Raises KeyError/ValueError/TypeError or a SpecError on a malformed record."""
    from ..spec import parse_dynamics

    system = data["system"]
    states = tuple(str(s) for s in system["states"])
    inputs = tuple(str(s) for s in system["inputs"])
    params = [(str(p["name"]), p["expr"]) for p in system["parameters"]]
    dyn = system["dynamics"]
    texts = [dyn[s] for s in states] if isinstance(dyn, dict) else list(dyn)
    if len(texts) != len(states):
        raise ValueError(f"system.dynamics has {len(texts)} entries for {len(states)} states")
    # decimal literals as exact rationals *before* SymPy evaluates anything, so that a
    # parameter defined as an expression of others (an equilibrium input, say) stays exact
    # and f(0) = 0 holds exactly where the spec's algebra makes it so
    symbols, exprs = parse_dynamics(states, inputs,
                                    [(k, rational_text(str(v))) for k, v in params],
                                    [rational_text(str(t)) for t in texts])
    f = tuple(exact(e) for e in exprs)
    jac = tuple(tuple(sp.diff(e, s) for s in symbols) for e in f)
    n, N = len(states), len(symbols)
    lower = np.asarray(data["region"]["lower"], float)
    upper = np.asarray(data["region"]["upper"], float)
    theta = np.asarray(data["partition"]["theta"], float)
    bps = np.asarray(data["partition"]["breakpoints"], float).ravel()
    dirs = tuple((int(d["index"]), np.asarray(d["breakpoints"], float).ravel())
                 for d in data["partition"].get("directions") or ())
    raw = data["slabs"]
    t2 = data["certificate"]["theorem2"]
    eps = tuple((float(p[0]), float(p[1])) for p in t2["eps"])
    rows = t2.get("rows")
    rows = None if rows is None else tuple(int(r) for r in rows)
    stored, derived = [], []
    for i, s in enumerate(raw):
        op = np.asarray(s["operating_point"], float).ravel()
        if op.shape != (N,):
            raise ValueError(f"slabs[{i}].operating_point has {op.size} entries, expected {N}")
        subs = {sym: _rat(v) for sym, v in zip(symbols, op)}
        J = np.array([[_eval30(jac[k][j], subs) for j in range(N)] for k in range(n)])
        fo = np.array([_eval30(f[k], subs) for k in range(n)])
        # C = f(op) - J op, in 30 digits before rounding
        Cs = [_eval30(f[k].xreplace(subs) - sum((jac[k][j].xreplace(subs) * subs[symbols[j]]
                                                for j in range(N)), sp.Integer(0)), {})
              for k in range(n)]
        entry = {"A": J[:, :n], "B": J[:, n:], "C": np.array(Cs), "f(op)": fo,
                 "Jop": J @ op, "op": op}
        kt, cuts = cell_cuts(dirs, i) if dirs else (i, ())
        if kt + 1 < bps.size:
            lo, hi = float(bps[kt]), float(bps[kt + 1])
            Q, fq = separating_slab(theta, lo, hi, cuts)
            blo, bhi = cut_box(lower, upper, cuts)
            entry.update({"Q": Q, "f": fq, "lower": lo, "upper": hi,
                          "contains_origin": holds_origin(lo, hi, cuts), "cuts": cuts,
                          "box_lower": blo, "box_upper": bhi})
        derived.append(entry)
        stored.append({"A": np.asarray(s["A"], float).reshape(n, n),
                       "B": np.asarray(s["B"], float).reshape(n, N - n),
                       "C": np.asarray(s["C"], float).reshape(n),
                       "Q": np.asarray(s["Q"], float).reshape(1, -1), "f": float(s["f"]),
                       "lower": float(s["lower"]), "upper": float(s["upper"]),
                       "theta": np.asarray(s.get("theta", theta), float).ravel(),
                       "contains_origin": bool(s["contains_origin"]),
                       "cuts": tuple((int(c["index"]), float(c["lower"]), float(c["upper"]))
                                     for c in s.get("cuts") or ())})
    mode = str((data.get("bounds") or {}).get("mode"))
    return RecordPalm(states, inputs, tuple(symbols), f, jac, lower, upper, theta, bps,
                      tuple(stored), tuple(derived), eps, rows, mode, dirs)


def _gap(stored: np.ndarray, derived: np.ndarray, scale: float) -> float:
    stored = np.asarray(stored, float)
    derived = np.asarray(derived, float)
    if stored.shape != derived.shape:
        return math.inf
    d = float(np.max(np.abs(stored - derived))) if stored.size else 0.0
    if d == 0.0:
        return 0.0
    return d / scale if scale > 0 else math.inf


def palm_checks(rp: RecordPalm) -> list[LmiCheck]:
    """``proof.partition`` and one ``proof.palm`` row per slab (value: the largest relative
    gap between stored and re-derived numbers; ok when <= PALM_RTOL)."""
    out = []
    L = rp.theta_slabs
    bps, theta, lower, upper = rp.breakpoints, rp.theta, rp.lower, rp.upper
    lo_box = float(np.sum(np.minimum(theta * lower, theta * upper)))
    hi_box = float(np.sum(np.maximum(theta * lower, theta * upper)))
    scale = max(1.0, abs(lo_box), abs(hi_box))
    why = []
    if bps.size != L + 1:
        why.append(f"{bps.size} breakpoints for {L} slabs")
    if not np.all(np.isfinite(bps)) or not np.all(np.diff(bps) > 0):
        why.append("breakpoints do not strictly increase")
    if theta.shape != lower.shape or not np.any(theta != 0):
        why.append("theta must be a nonzero vector over xbar")
    gap = math.inf
    if not why:
        gap = max(float(bps[0]) - lo_box, hi_box - float(bps[-1])) / scale
        if gap > PALM_RTOL:
            why.append(f"breakpoints [{bps[0]:.6g}, {bps[-1]:.6g}] do not cover theta^T xbar "
                       f"over the box [{lo_box:.6g}, {hi_box:.6g}]")
    origins = sum(1 for s in rp.stored if s["contains_origin"])
    if origins != 1:
        why.append(f"{origins} slabs marked contains_origin (exactly one must be)")
    out.append(LmiCheck("proof.partition", None, float(gap if not why else max(gap, 1.0)),
                        not why, None,
                        "; ".join(why) or f"{L + 1} increasing breakpoints cover theta^T xbar "
                        f"over the box [{lo_box:.6g}, {hi_box:.6g}]"))
    names = rp.symbols
    for i, (s, d) in enumerate(zip(rp.stored, rp.derived)):
        gaps: dict[str, float] = {}
        sAB = max(float(np.max(np.abs(d["A"]))), float(np.max(np.abs(d["B"])))
                  if d["B"].size else 0.0)
        sAB = sAB if sAB > 0 else 1.0
        gaps["A"] = _gap(s["A"], d["A"], sAB)
        gaps["B"] = _gap(s["B"], d["B"], sAB)
        sC = max(float(np.max(np.abs(d["C"]))), float(np.max(np.abs(d["f(op)"]))),
                 float(np.max(np.abs(d["Jop"]))))
        gaps["C"] = _gap(s["C"], d["C"], sC)
        if "Q" in d:
            gaps["Q"] = _gap(s["Q"], d["Q"], max(1.0, float(np.max(np.abs(d["Q"])))))
            gaps["f"] = _gap(s["f"], d["f"], max(1.0, abs(d["f"])))
            gaps["lower/upper"] = max(_gap(s["lower"], d["lower"], max(1.0, abs(d["lower"]))),
                                      _gap(s["upper"], d["upper"], max(1.0, abs(d["upper"]))))
            gaps["theta"] = _gap(s["theta"], theta, max(1.0, float(np.max(np.abs(theta)))))
            gaps["contains_origin"] = 0.0 if s["contains_origin"] == d["contains_origin"] \
                else math.inf
            same = len(s["cuts"]) == len(d["cuts"]) and all(
                a[0] == b[0] for a, b in zip(s["cuts"], d["cuts"]))
            gaps["cuts"] = max([_gap(np.array(a[1:]), np.array(b[1:]), max(1.0, *map(abs, b[1:])))
                                for a, b in zip(s["cuts"], d["cuts"])], default=0.0) \
                if same else math.inf
        else:
            gaps["partition"] = math.inf
        bad = {k: v for k, v in gaps.items() if not v <= PALM_RTOL}
        worst = max(gaps.values())
        at = ", ".join(f"{nm}={v:.6g}" for nm, v in zip(names, d["op"]))
        if bad:
            detail = (f"slabs[{i}]: " + "; ".join(
                f"{k} differs from the re-derivation by {v:.3g} (relative)" for k, v in bad.items())
                + f" (A/B/C = df/dx, df/du, f - J xbar* of system.dynamics at {at}; Q/f/lower/"
                "upper from partition, eq. par3)")
        else:
            detail = (f"A/B/C re-derived from system.dynamics at {at} (eq. pls), Q/f from the "
                      "breakpoints (eq. par3): agree")
        out.append(LmiCheck("proof.palm", i, float(worst), not bad, None, detail))
    return out
