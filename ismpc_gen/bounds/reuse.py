"""The bounds file (``ismpc-gen bounds SPEC --json``) and its reuse by ``design --bounds FILE``.

The file is :func:`~ismpc_gen.bounds.records.bounds_to_dict`'s tree (the keys design.json
carries) plus what rebuilding the stage's :class:`Bounds` record exactly needs: the schema, the
spec's sha256, the mode, the bounds-relevant ``[design]`` options, the per-slab pairs, the full
brackets (argmax, counts, times) and the trade-off curve. :func:`bounds_from_file` checks the
file against the spec it is to be used with (sha256, mode, options, the PALM itself) and
raises :class:`~ismpc_gen.errors.InputError` (exit 2) naming what differs.
"""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np

from ..errors import InputError
from ..model import Palm
from .records import Bounds, Bracket, EpsValue, SlabBounds, bounds_to_dict

BOUNDS_SCHEMA = "ismpc-gen/bounds/1"
#: The ``[design]`` options the bounds stage reads: a file is valid for a spec only if equal.
BOUNDS_OPTIONS = ("bounds", "eps", "eps_split", "eps_weight", "per_slab_eps")
FIELD = "--bounds"


def _bracket(b: Bracket | None) -> dict | None:
    if b is None:
        return None
    return {"lower": float(b.lower), "upper": float(b.upper),
            "argmax": None if b.argmax is None else [float(v) for v in b.argmax],
            "seconds": float(b.seconds), "evaluations": int(b.evaluations),
            "boxes": int(b.boxes), "converged": bool(b.converged)}


def _options(palm: Palm) -> dict:
    o = palm.spec.design
    out = {}
    for k in BOUNDS_OPTIONS:
        v = getattr(o, k, None)
        out[k] = list(v) if isinstance(v, tuple) else v
    return out


def bounds_file_dict(bounds: Bounds) -> dict:
    """The ``bounds --json`` tree: :func:`bounds_to_dict` plus what :func:`bounds_from_file`
    needs to rebuild ``bounds`` exactly (schema, ``spec_sha256``, mode, options, per-slab pairs,
    full brackets, trade-off curve)."""
    palm = bounds.palm
    tree = bounds_to_dict(bounds)
    tree.update({
        "schema": BOUNDS_SCHEMA,
        "spec_name": palm.spec.name,
        "spec_sha256": palm.spec.source_sha256,
        "mode": bounds.mode,
        "options": _options(palm),
        "tolerance": float(bounds.tolerance),
        "split": bounds.split,
        "weight": float(bounds.weight),
        "seconds": float(bounds.seconds),
        "evaluations": int(bounds.evaluations),
        "enclosures": bounds.enclosures,
        "tradeoff": [[float(a), float(b)] for a, b in bounds.tradeoff],
        "slab_bounds": [{"index": sb.index, "eps_f": float(sb.eps_f), "eps_g": float(sb.eps_g),
                         "error_ratio": _bracket(sb.error_ratio),
                         "error_abs": _bracket(sb.error_abs)} for sb in bounds.slabs],
    })
    return tree


def _read(path: str | Path) -> dict:
    p = Path(path)
    try:
        text = p.read_text(encoding="utf-8")
    except OSError as exc:
        raise InputError(f"cannot read {p}: {exc.strerror}", field=FIELD) from None
    try:
        tree = json.loads(text)
    except json.JSONDecodeError as exc:
        raise InputError(f"{p} is not valid JSON ({exc.msg} at line {exc.lineno})",
                         field=FIELD, hint="Write it with `ismpc-gen bounds SPEC --json > FILE`"
                         ) from None
    if not isinstance(tree, dict) or tree.get("schema") != BOUNDS_SCHEMA:
        got = tree.get("schema") if isinstance(tree, dict) else None
        raise InputError(f"{p} is not a bounds file (schema {got!r}, expected "
                         f"{BOUNDS_SCHEMA!r})", field=FIELD,
                         hint="Write it with `ismpc-gen bounds SPEC --json > FILE`")
    return tree


def _same(a, b) -> bool:
    """Exact equality of JSON-like trees (floats compared as floats, nan never equal)."""
    if isinstance(a, (list, tuple)) and isinstance(b, (list, tuple)):
        return len(a) == len(b) and all(_same(x, y) for x, y in zip(a, b))
    if isinstance(a, dict) and isinstance(b, dict):
        return a.keys() == b.keys() and all(_same(a[k], b[k]) for k in a)
    return a == b


def check_bounds_file(tree: dict, palm: Palm, path: str = "FILE") -> None:
    """Raise :class:`InputError` naming the first difference between a bounds file and the spec
    (sha256, mode, bounds options, region, partition and PALM matrices)."""
    spec = palm.spec
    redo = f"Recompute it: `ismpc-gen bounds {spec.origin.removeprefix('builtin:')} --json > " \
           f"{path}`"
    sha = tree.get("spec_sha256")
    if sha != spec.source_sha256:
        raise InputError(f"{path} was computed from a spec with sha256 {str(sha)[:12]}..., but "
                         f"{spec.origin} has sha256 {spec.source_sha256[:12]}... (the spec "
                         "changed, or it is another spec)", field=FIELD, hint=redo)
    if tree.get("mode") != spec.design.bounds:
        raise InputError(f"{path} holds {tree.get('mode')!r} bounds, but the spec's "
                         f"design.bounds is {spec.design.bounds!r}", field=FIELD,
                         hint=f"{redo} (without --mode), or set design.bounds")
    mine = _options(palm)
    theirs = tree.get("options") or {}
    for k in BOUNDS_OPTIONS:
        if not _same(theirs.get(k), mine[k]):
            raise InputError(f"{path} was computed with design.{k} = {theirs.get(k)!r}, the "
                             f"design uses {mine[k]!r}", field=FIELD, hint=redo)
    want = bounds_to_dict(_placeholder(palm))
    if not _same(tree.get("region"), want["region"]):
        raise InputError(f"{path}: the region differs from the spec's", field=FIELD, hint=redo)
    slabs = tree.get("slabs") or []
    if len(slabs) != len(palm.slabs):
        raise InputError(f"{path} has {len(slabs)} slabs, the spec's partition "
                         f"{len(palm.slabs)}", field=FIELD, hint=redo)
    for s, got in zip(palm.slabs, slabs):
        ref = want["slabs"][s.index]
        for key in ("lower", "upper", "theta", "operating_point", "A", "B", "C"):
            if not _same(got.get(key), ref[key]):
                raise InputError(f"{path}: slab {s.index}'s {key} differs from the PALM of the "
                                 "spec (another tool version?)", field=FIELD, hint=redo)


def _placeholder(palm: Palm) -> Bounds:
    """A :class:`Bounds` with zero brackets, for the spec's side of the comparison."""
    z = Bracket(0.0, 0.0)
    e = EpsValue(0.0, None, None, "certified")
    return Bounds(palm, "certified", tuple(SlabBounds(s.index, z, None, 0.0, 0.0)
                                           for s in palm.slabs), e, e, e)


def _to_bracket(raw, what: str) -> Bracket | None:
    if raw is None:
        return None
    try:
        am = raw.get("argmax")
        return Bracket(float(raw["lower"]), float(raw["upper"]),
                       None if am is None else tuple(float(v) for v in am),
                       float(raw.get("seconds", 0.0)), int(raw.get("evaluations", 0)),
                       int(raw.get("boxes", 0)), bool(raw.get("converged", True)))
    except (KeyError, TypeError, ValueError, AttributeError):
        raise InputError(f"{what} is not a bracket {{lower, upper, ...}}", field=FIELD) from None


def _to_eps(raw, what: str) -> EpsValue:
    try:
        return EpsValue(float(raw["value"]), None if raw["lower"] is None else float(raw["lower"]),
                        None if raw["upper"] is None else float(raw["upper"]), str(raw["method"]))
    except (KeyError, TypeError, ValueError):
        raise InputError(f"{what} is not an eps {{value, lower, upper, method}}",
                         field=FIELD) from None


def bounds_from_file(path: str | Path, palm: Palm) -> Bounds:
    """The :class:`Bounds` stored by ``bounds SPEC --json`` in ``path``, for ``palm``.

    Parameters
    ----------
    path
        The file (:func:`bounds_file_dict`'s tree).
    palm
        The PALM of the spec the design is for (with the options the design uses).

    Returns
    -------
    Bounds
        The record the bounds stage would have returned (``reused`` counts every sup).

    Raises
    ------
    InputError
        Unreadable file, another schema, or a file of another spec, mode, option value or
        PALM (the message names what differs).
    """
    tree = _read(path)
    check_bounds_file(tree, palm, str(path))
    raw = tree.get("slab_bounds")
    if not isinstance(raw, list) or len(raw) != len(palm.slabs):
        raise InputError(f"{path}: slab_bounds must have one entry per slab", field=FIELD)
    slabs = []
    for s, r in zip(palm.slabs, raw):
        what = f"{path}: slab_bounds[{s.index}]"
        ratio = _to_bracket(r.get("error_ratio"), f"{what}.error_ratio")
        if ratio is None:
            raise InputError(f"{what}.error_ratio is missing", field=FIELD)
        slabs.append(SlabBounds(s.index, ratio, _to_bracket(r.get("error_abs"),
                                                             f"{what}.error_abs"),
                                float(r["eps_f"]), float(r["eps_g"])))
    eps = tree.get("bounds") or {}
    b = {k: _to_eps(eps.get(k), f"{path}: bounds.{k}") for k in ("eps_f0", "eps_f", "eps_g")}
    reused = sum(1 if s.contains_origin else 2 for s in palm.slabs)
    return Bounds(palm, str(tree["mode"]), tuple(slabs), b["eps_f0"], b["eps_f"], b["eps_g"],
                  tuple((float(a), float(c)) for a, c in tree.get("tradeoff") or ()),
                  float(tree.get("seconds", 0.0)), str(tree.get("split", "tradeoff")),
                  float(tree.get("weight", 0.0)), float(tree.get("tolerance", 0.01)),
                  int(tree.get("evaluations", 0)), None, reused,
                  enclosures=str(tree.get("enclosures", "classic")))


# =============================================================================== scale

#: A slab's error slope sup ||e||/||xbar|| beyond this many times its model's slope
#: ||[A_i B_i]||_2 is reported as too large to be usable (see :func:`scale_warnings`).
EPS_SCALE_LIMIT = 10.0


def _dominant_term(palm: Palm, point) -> str:
    """The additive term of f with the largest magnitude at ``point``, as text."""
    import sympy as sp

    best = (-1.0, "", "")
    env = dict(zip(palm.symbols, (float(v) for v in point)))
    for name, expr in zip(palm.spec.states, palm.spec.dynamics):
        for term in sp.Add.make_args(sp.expand(expr)):
            try:
                v = abs(complex(term.subs(env).evalf()))
            except (TypeError, ValueError, ZeroDivisionError, OverflowError):
                continue
            if math.isfinite(v) and v > best[0]:
                best = (v, sp.sstr(term), name)
    if best[0] < 0:
        return ""
    at = ", ".join(f"{n}={v:.3g}" for n, v in zip(palm.names, point))
    return f"the term {best[1]} of dynamics.{best[2]} dominates ({best[0]:.3g} at {at})"


def scale_warnings(bounds: Bounds) -> list[str]:
    """Warnings for eps so large that no design can use them.

    The rule (measured, per slab j): the certified error slope ``r_j = sup ||e_j||/||xbar||``
    (the upper end of the slab's ``error_ratio`` bracket; on the origin slab it is eps_f0)
    against the slope of the slab's own linear model, ``L_j = ||[A_j B_j]||_2``. When
    ``r_j > EPS_SCALE_LIMIT * L_j``, the approximation error grows ten times faster than the
    model that is to dominate it: Theorem 2 must absorb an error term larger than the dynamics
    it is stated for, and no gain of the design search does (certified designs of the corpus
    have ``r_j / L_j`` below 0.4). Each warning names the slab, the numbers and the additive
    term of f that is largest where the error is attained (the bracket's argmax, else the
    box corner of largest norm).

    Returns
    -------
    list of str
        One line per offending slab (the worst first), empty when the eps are usable.
    """
    palm = bounds.palm
    found = []
    for sb in bounds.slabs:
        s = palm.slabs[sb.index]
        L = float(np.linalg.norm(np.hstack([s.A, s.B]), 2))
        r = float(sb.error_ratio.upper)
        if not (r > EPS_SCALE_LIMIT * max(L, 1e-300)):
            continue
        found.append((r / max(L, 1e-300), sb, s, L, r))
    found.sort(key=lambda t: -t[0] if math.isfinite(t[0]) else -math.inf)
    out = []
    for ratio, sb, s, L, r in found:
        point = sb.error_ratio.argmax
        if point is None:
            point = np.where(np.abs(palm.lower) > np.abs(palm.upper), palm.lower, palm.upper)
        what = "eps_f0" if s.contains_origin else f"eps_f of slab {s.index}"
        dom = _dominant_term(palm, point)
        out.append(f"slab {s.index}: sup ||e||/||xbar|| = {r:.3g} ({what}) is {ratio:.3g} x "
                   f"its model's slope ||[A B]||_2 = {L:.3g} (usable: <= {EPS_SCALE_LIMIT:g} "
                   f"x): no design can dominate an error this large"
                   + (f"; {dom}" if dom else "")
                   + ". Consider a smaller region (the error grows with the box) or more slabs")
    return out
