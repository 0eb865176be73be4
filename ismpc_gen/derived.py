"""One truth: the derived part of a design record, rebuilt from its primary data.

Every leaf of ``design.json`` is of exactly one of three kinds (:func:`classify`):

- **primary**: what the record is made of, and what the checks judge: the spec text and the
  model it defines (``system``), the box (``region``), the partition, each slab's PALM (A, B,
  C at its operating point) and error brackets, the bounds stage's eps records, the gains
  (K, D, S, gamma, delta, the sample time, and the step's integrand correction dM, dc and
  input hold H: part of the controller, chosen at design time; the certificate is derived for
  the stored one), the solver's certificate data (scaling, margin, W, H, lambda, decay rate,
  P, eta, the eps Theorem 2 used, its form, rows and Young weight) and the verdict's value.
  ``certify`` re-checks them: LMIs by eigenvalues, the eps against the bounds and (the
  interval prover) against ``system.dynamics``, the PALM against the dynamics, and the model
  and box against the spec text (:func:`spec_rows`).
- **derived**: every number the tool computes from the primary data: each slab's index,
  ends, direction, eq. ``par3`` ellipsoid (Q, f), origin flag and eps pair; Theorem 1's
  alpha_i and upsilon_i; the stored eigenvalues of every LMI; the certified invariant set (its
  P, level, axis intercepts and extent); the whole implemented-loop certificate (every
  level, half-width, rate, bound on s, sample time and constant); the verdict's reason and
  attained ratio; the spec hash. :func:`derive` rebuilds them, and :func:`compare` names
  every stored leaf that differs. ``design`` writes the derived part with the same
  :func:`derive`, so a record is consistent by construction and an edit of any derived leaf
  is refused.
- **history**: ``provenance`` (the tool, solver and library versions, the options as given,
  the design search's attempts and the region search's probes). It says how the design was
  found; nothing certified depends on it, and ``certify`` does not read it.

A leaf of none of the kinds is refused too (``record.unknown``): a field added to the record
later must be classified here before any record carrying it is certified.

Floats are compared with a relative tolerance of :data:`RTOL` (1e-9, far above the last-ulp
noise of another BLAS kernel, ~1e-13 measured, far below any edit that changes a claim), the
largest certified sample time with :data:`RTOL_BISECTION` (it is the end of a bisection
stopped at 1e-6) and stored eigenvalues with an absolute :data:`ATOL_EIG` as well.
"""

from __future__ import annotations

import copy
import functools
import hashlib
import json
import math
import re
from typing import Any

import numpy as np

from . import certify, implemented
from . import verdict as verdict_mod
from .cells import cell_cuts, holds_origin, separating_slab
from .certify import LmiCheck
from .design import lookup, lookup_or
from .spec_text import record_spec, region_scale, scaled_region, spec_box

__all__ = ["DERIVED", "HISTORY", "PRIMARY", "check_record", "classify", "compare", "derive",
           "fill", "leaves", "overrides", "region_scale", "scaled_region", "spec_box",
           "spec_rows", "verdict_record", "verdict_row"]

RTOL = 1e-9
RTOL_BISECTION = 1e-5
ATOL_EIG = 1e-10

_I = r"\[\d+\]"
#: Primary leaves (regular expressions over leaf paths such as ``slabs[3].A[1][0]``).
PRIMARY = (
    r"schema",
    r"system\.(name|spec)", rf"system\.(states|inputs){_I}", r"system\.spec_overrides(\..+)?",
    rf"system\.parameters{_I}\.(name|expr)", r"system\.dynamics\.\w+", r"system\.units\.\w+",
    r"system\.equilibrium\.\w+", r"system\.time_unit",
    rf"region\.(lower|upper){_I}",
    rf"partition\.(theta|breakpoints){_I}",
    rf"partition\.directions{_I}\.(index|along)", rf"partition\.directions{_I}\.breakpoints{_I}",
    rf"slabs{_I}\.(A|B){_I}{_I}", rf"slabs{_I}\.(C|operating_point){_I}",
    rf"slabs{_I}\.error_(ratio|abs)(\.(lower|upper))?",
    r"bounds\.eps_(f0|f|g)\.(value|lower|upper|method)",
    r"bounds\.(mode|split|tolerance|weight)", rf"bounds\.tradeoff({_I})*",
    rf"gains\.K{_I}{_I}{_I}", rf"gains\.(D|S){_I}{_I}", r"gains\.(gamma|delta|sample_time)",
    rf"gains\.integrand_dM{_I}{_I}{_I}", rf"gains\.integrand_dc{_I}{_I}",
    rf"gains\.input_hold{_I}{_I}{_I}",
    rf"certificate\.scaling{_I}", r"certificate\.margin",
    rf"certificate\.lemma1\.(W{_I}{_I}|H{_I}{_I}{_I}|lambda{_I}|decay_rate)",
    rf"certificate\.theorem2\.(P{_I}{_I}|eta0|eta({_I})*|eps{_I}{_I}|form|rows({_I})?"
    r"|young_weight)",
    rf"certificate\.sampled_lyapunov\.(P{_I}{_I}|eta{_I}{_I}|sample_time|decay)",
    r"certificate\.verdict\.value",
    r"certificate\.(invariant_set|implemented|lemma1\.max_eig|theorem2\.max_eig)",
    r"certificate",
)
#: Derived leaves: rebuilt by :func:`derive` and compared by :func:`compare`.
DERIVED = (
    r"system\.spec_sha256",
    rf"slabs{_I}\.(index|lower|upper|f|contains_origin|eps\.(f|g))",
    rf"slabs{_I}\.theta{_I}", rf"slabs{_I}\.Q{_I}{_I}",
    rf"slabs{_I}\.cuts{_I}\.(index|lower|upper)",
    rf"gains\.(alpha|upsilon_coeff){_I}",
    rf"certificate\.(lemma1|theorem2|invariant_set)\.max_eig{_I}\.(label|slab|value)",
    rf"certificate\.invariant_set\.(P{_I}{_I}|level|axis_intercepts{_I}|extent{_I})",
    r"certificate\.implemented\..+",
    r"certificate\.verdict\.(reason|attained_ratio)",
)
#: History: how the design was found, not what is certified.
HISTORY = (r"provenance(\..+|\[.+)?",)

_KINDS = tuple((kind, re.compile("|".join(f"(?:{p})" for p in pats)))
               for kind, pats in (("primary", PRIMARY), ("derived", DERIVED),
                                  ("history", HISTORY)))


def classify(path: str) -> str | None:
    """``"primary"``, ``"derived"``, ``"history"`` or None (no kind) for a leaf path."""
    for kind, rx in _KINDS:
        if rx.fullmatch(path):
            return kind
    return None


def leaves(tree: Any, prefix: str = ""):
    """``(path, value)`` for every leaf of a JSON tree (an empty list or object is a leaf)."""
    if isinstance(tree, dict) and tree:
        for k in sorted(tree):
            yield from leaves(tree[k], f"{prefix}.{k}" if prefix else str(k))
    elif isinstance(tree, list) and tree:
        for i, v in enumerate(tree):
            yield from leaves(v, f"{prefix}[{i}]")
    else:
        yield prefix, tree


# ----------------------------------------------------------------------------- the spec text

def spec_rows(tree: dict) -> list[LmiCheck]:
    """The model and the box against the spec text the record carries.

    ``record.spec``: ``system.spec`` is there, parses, and names the record's states, inputs,
    parameters and dynamics; ``record.region``: the record's box is the spec's box scaled
    about the origin by some 0 < s <= 1 (what "on the spec's box" or "on the spec's box scaled
    by s" says everywhere comes from this comparison, never from provenance).
    """
    text = lookup_or(tree, "system.spec")
    if not isinstance(text, str):
        return [_fail("record.spec", "the record carries no spec text (system.spec): "
                      "regenerate it with `ismpc-gen design`")]
    try:
        sp = record_spec(text)
    except Exception as exc:  # noqa: BLE001 - any failure to parse is a refusal
        msg = getattr(exc, "message", None) or str(exc)
        return [_fail("record.spec", f"system.spec does not parse: {msg}")]
    over = lookup_or(tree, "system.spec_overrides", {})
    try:
        if not isinstance(over, dict):
            raise TypeError("system.spec_overrides is not an object")
        sp = _with_overrides(text, over)
    except Exception as exc:  # noqa: BLE001 - an override the spec refuses is a refusal
        msg = getattr(exc, "message", None) or str(exc)
        return [_fail("record.spec", f"system.spec_overrides do not apply to the spec: {msg}")]
    opts = sp.design
    want = {"system.name": sp.name, "system.states": list(sp.states),
            "system.inputs": list(sp.inputs),
            "system.parameters": [{"name": k, "expr": e} for k, e in sp.parameter_exprs],
            "system.dynamics": dict(zip(sp.states, sp.dynamics_text)),
            "system.units": dict(sp.units) if sp.units else None,
            "system.equilibrium": dict(sp.equilibrium) if sp.equilibrium else None,
            "system.time_unit": sp.time_unit or None,
            "gains.sample_time": float(opts.sample_time),
            "bounds.mode": str(opts.bounds)}
    for key in ("gamma", "delta"):
        if key in opts.given:
            want[f"gains.{key}"] = float(getattr(opts, key))
    if opts.eps is not None:       # explicit eps: the record's are the spec's
        want.update({f"bounds.{k}.value": float(v)
                     for k, v in zip(("eps_f0", "eps_f", "eps_g"), opts.eps)})
    bad = [k for k, v in want.items() if not _same(lookup_or(tree, k), v)]
    rows = [LmiCheck("record.spec", None, float(len(bad)), not bad, None,
                     "the model, units, sample time and eps mode are the spec text's" if not bad
                     else f"{', '.join(bad)} differ from the spec text the record carries "
                     "(with its system.spec_overrides)")]
    s = region_scale(tree)
    ok = s is not None and s <= 1.0
    rows.append(LmiCheck("record.region", None, 0.0 if ok else 1.0, ok, None,
                         ("the spec's own box" if s == 1.0 else f"the spec's box scaled by {s:g}")
                         if ok else "region.lower/upper are not the spec's box scaled about the "
                         "origin by one factor s in (0, 1]"))
    return rows


def _same(a, b) -> bool:
    if isinstance(b, float) and isinstance(a, (int, float)) and not isinstance(a, bool):
        return float(a) == b
    return a == b


@functools.lru_cache(maxsize=16)
def _with_overrides_cached(text: str, over: str):
    from .spec import with_options

    return with_options(record_spec(text), json.loads(over))


def _with_overrides(text: str, over: dict):
    """The spec the design was made from: the text with its ``[design]`` overrides (the API's
    keyword options), validated as the spec's own keys are."""
    return _with_overrides_cached(text, json.dumps(over, sort_keys=True))


def overrides(spec) -> dict:
    """The ``[design]`` keys of an effective spec that differ from its text's own (the API's
    keyword options): ``system.spec_overrides`` of the record."""
    from .spec import parse_spec

    base = parse_spec(spec.source, origin=spec.origin).design
    out = {}
    for k in sorted(vars(spec.design)):
        if k == "given":
            continue
        v, w = getattr(spec.design, k), getattr(base, k)
        if v != w:
            out[k] = list(v) if isinstance(v, tuple) else v
    return out


def _fail(label: str, detail: str) -> LmiCheck:
    return LmiCheck(label, None, math.inf, False, None, detail)


# ----------------------------------------------------------------------------- derive

def _rows(checks) -> list[dict]:
    return [{"label": c.label, "slab": c.slab, "value": float(c.max_eig)} for c in checks]


def _slab_part(tree: dict) -> dict:
    theta = [float(v) for v in lookup(tree, "partition.theta")]
    bps = [float(v) for v in lookup(tree, "partition.breakpoints")]
    eps = lookup(tree, "certificate.theorem2.eps")
    dirs = [(int(d["index"]), [float(v) for v in d["breakpoints"]])
            for d in lookup_or(tree, "partition.directions", None) or ()]
    out = {}
    for i in range(len(lookup(tree, "slabs"))):
        if not dirs:
            lo, hi = bps[i], bps[i + 1]
            out[f"slabs[{i}]"] = {
                "index": i, "lower": lo, "upper": hi, "theta": list(theta),
                "Q": [[2.0 * t / (hi - lo) for t in theta]], "f": -(hi + lo) / (hi - lo),
                "contains_origin": bool(lo < 0.0 < hi),
                "eps": {"f": float(eps[i][0]), "g": float(eps[i][1])}}
            continue
        kt, cuts = cell_cuts(dirs, i)       # a cell (ismpc_gen.cells)
        lo, hi = bps[kt], bps[kt + 1]
        Q, f = separating_slab(theta, lo, hi, cuts)
        out[f"slabs[{i}]"] = {
            "index": i, "lower": lo, "upper": hi, "theta": list(theta),
            "cuts": [{"index": j, "lower": a, "upper": b} for j, a, b in cuts],
            "Q": Q.tolist(), "f": f, "contains_origin": holds_origin(lo, hi, cuts),
            "eps": {"f": float(eps[i][0]), "g": float(eps[i][1])}}
    return out


def _theorem1(tree: dict) -> dict:
    """alpha_i = eps_g,i ||S_x E||, upsilon_i = eps_f,i ||S_x E|| (eqs. ``cont``, ``errd``)."""
    n = len(lookup(tree, "system.states"))
    S = np.asarray(lookup(tree, "gains.S"), float)
    rows = lookup_or(tree, "certificate.theorem2.rows")
    E = np.eye(n) if rows is None else np.eye(n)[:, [int(r) for r in rows]]
    Sx = S[:, :n] @ E
    nS = float(np.linalg.norm(Sx, 2)) if Sx.size else 0.0
    eps = lookup(tree, "certificate.theorem2.eps")
    origin = [bool(s["contains_origin"]) for s in lookup(tree, "slabs")]
    return {"gains.alpha": [0.0 if o else float(e[1]) * nS for o, e in zip(origin, eps)],
            "gains.upsilon_coeff": [float(e[0]) * nS for e in eps]}


def _invariant(tree: dict) -> dict:
    """The certified set {V <= level} of Theorem 2's P, the largest box-inscribed level."""
    P = np.asarray(lookup(tree, "certificate.theorem2.P"), float)
    lower = np.asarray(lookup(tree, "region.lower"), float)
    upper = np.asarray(lookup(tree, "region.upper"), float)
    Pinv = np.linalg.inv(P)
    reach = np.minimum(-lower, upper)
    level = float(np.min(reach ** 2 / np.diag(Pinv))) * (1.0 - 1e-9)
    d = np.diag(P)
    return {"P": P.tolist(), "level": level,
            "axis_intercepts": [float(math.sqrt(level / v)) if v > 0 and level > 0 else 0.0
                                for v in d],
            "extent": [float(math.sqrt(max(level, 0.0) * v)) for v in np.diag(Pinv)]}


def derive(tree: dict) -> dict:
    """The derived part of a record, rebuilt from its primary data.

    Returns
    -------
    dict
        ``path -> value`` for each derived subtree: ``slabs[i]`` (a dict of its derived keys),
        ``gains.alpha``, ``gains.upsilon_coeff``, ``certificate.lemma1.max_eig``,
        ``certificate.theorem2.max_eig``, ``certificate.invariant_set`` and
        ``certificate.implemented`` (when the record has a set), ``certificate.verdict``
        (reason and attained ratio) and ``system.spec_sha256`` (when it carries the text).

    Raises
    ------
    KeyError, TypeError, ValueError, IndexError, numpy.linalg.LinAlgError
        When the primary data are missing or malformed (:func:`compare` reports it).
    """
    out: dict[str, Any] = {}
    work = copy.deepcopy(tree)     # the record with what is derived so far put in place

    def put(part: dict) -> None:
        out.update(part)
        _merge(work, part)

    put(_slab_part(work))
    put(_theorem1(work))
    has_set = isinstance(lookup_or(work, "certificate.invariant_set"), dict)
    if has_set:    # the set's P is Theorem 2's and its level follows from P and the box
        put({"certificate.invariant_set": _invariant(work)})
    groups = certify.lmi_groups(work)
    put({"certificate.lemma1.max_eig": _rows(groups["lemma1"]),
         "certificate.theorem2.max_eig": _rows(groups["theorem2"])})
    if has_set:
        out["certificate.invariant_set"]["max_eig"] = _rows(
            c for c in groups["invariant_set"] if c.label != "invariant.lyapunov")
        put({"certificate.implemented": implemented.certificate(work)})
    text = lookup_or(work, "system.spec")
    if isinstance(text, str):
        put({"system.spec_sha256": hashlib.sha256(text.encode("utf-8")).hexdigest()})
    put({"certificate.verdict": verdict_record(work)})
    return out


_CACHE: dict[str, dict] = {}


def _derive_cached(tree: dict) -> dict:
    """:func:`derive`, memoised on everything that is not derived (the primary data and the
    history, canonical JSON): an edit of a derived leaf re-derives nothing, any other edit
    re-derives all. A fresh copy each call (callers may mutate it)."""
    rest = [(p, v) for p, v in leaves(tree) if classify(p) != "derived"]
    rest.append(("<set>", isinstance(lookup_or(tree, "certificate.invariant_set"), dict)))
    key = hashlib.sha256(json.dumps(rest, sort_keys=True, default=repr).encode()).hexdigest()
    if key not in _CACHE:
        if len(_CACHE) >= 8:
            _CACHE.pop(next(iter(_CACHE)))
        _CACHE[key] = derive(tree)
    return copy.deepcopy(_CACHE[key])


def _merge(tree: dict, part: dict) -> None:
    """Put derived subtrees into ``tree`` (in place): a slab's or the verdict's keys are
    merged into the stored node (its other keys are primary), anything else replaced."""
    for root, value in part.items():
        node = _node_at(tree, root) if root.startswith("slabs[") or root == \
            "certificate.verdict" else None
        if isinstance(node, dict):
            node.update(value)
            continue
        head, _, last = root.rpartition(".")
        parent = _node_at(tree, head) if head else tree
        if not isinstance(parent, dict):
            raise TypeError(f"{head} is not an object")
        parent[last] = value


def fill(tree: dict) -> dict:
    """Write :func:`derive`'s part into ``tree`` (in place; returned): how ``design`` builds
    the record, so that what it stores is what ``certify`` re-derives."""
    _merge(tree, derive(tree))
    return tree


def verdict_record(tree: dict) -> dict:
    """``certificate.verdict``'s reason and attained ratio for its stored value: what the
    design stage says of that value on the record's box (compared with the spec's)."""
    value = lookup_or(tree, "certificate.verdict.value")
    mode = str(lookup_or(tree, "bounds.mode"))
    v = verdict_mod.at_design(mode, scaled_region(tree), value=value)
    return {"reason": v.reason, "attained_ratio": verdict_mod.attained_ratio(tree)}


def _with(tree: dict, path: str, value) -> dict:
    """A shallow copy of ``tree`` with the node at dotted ``path`` replaced."""
    head, _, rest = path.partition(".")
    out = dict(tree)
    out[head] = value if not rest else _with(tree.get(head) or {}, rest, value)
    return out


# ----------------------------------------------------------------------------- compare

def _close(path: str, a, b) -> bool:
    if isinstance(a, bool) or isinstance(b, bool) or a is None or b is None \
            or isinstance(a, str) or isinstance(b, str):
        return a == b and type(a) is type(b)
    if isinstance(a, (int, float)) and isinstance(b, (int, float)):
        a, b = float(a), float(b)
        if not (math.isfinite(a) and math.isfinite(b)):
            return a == b
        rtol = RTOL_BISECTION if path.endswith("max_sample_time") else RTOL
        atol = ATOL_EIG if ".max_eig[" in path else 0.0
        return abs(a - b) <= rtol * max(abs(a), abs(b)) + atol
    return False


def _node_at(tree: Any, path: str):
    """The node at a path such as ``slabs[3]`` or ``certificate.implemented`` (KeyError when
    absent)."""
    node = tree
    for part in re.findall(r"[^.\[\]]+|\[\d+\]", path):
        if part.startswith("["):
            i = int(part[1:-1])
            if not isinstance(node, list) or i >= len(node):
                raise KeyError(path)
            node = node[i]
        else:
            if not isinstance(node, dict) or part not in node:
                raise KeyError(path)
            node = node[part]
    return node


def compare(tree: dict, derived: dict | None = None) -> list[LmiCheck]:
    """``record.derived``: every derived leaf of ``tree`` against :func:`derive`; and
    ``record.unknown``: leaves of no kind.

    One failing row per differing leaf (at most 20, then one row with the count), naming the
    field, the stored and the re-derived value. ``derived`` may be passed when already built
    (it depends on the primary data only).
    """
    if derived is None:
        try:
            derived = _derive_cached(tree)
        except (KeyError, TypeError, ValueError, IndexError, ZeroDivisionError,
                np.linalg.LinAlgError) as exc:
            what = exc.args[0] if isinstance(exc, KeyError) and exc.args else \
                f"{type(exc).__name__}: {exc}"
            return [_fail("record.derived", f"the derived part cannot be rebuilt from the "
                          f"primary data ({what})")]
    bad: list[str] = []
    seen: set[str] = set()
    for root, value in derived.items():
        want = dict(leaves(value, root))
        try:
            have = dict(leaves(_node_at(tree, root), root))
        except KeyError:
            have = {}
        if isinstance(value, dict) and root in ("certificate.verdict",):
            have = {k: v for k, v in have.items() if k != "certificate.verdict.value"}
        if root.startswith("slabs["):      # the slab's primary keys are judged elsewhere
            have = {k: v for k, v in have.items() if k in want or classify(k) == "derived"}
        seen.update(have)
        for k in sorted(set(want) | set(have)):
            if k not in have:
                bad.append(f"{k}: missing (re-derived {_show(want[k])})")
            elif k not in want:
                bad.append(f"{k}: not part of the record (stored {_show(have[k])})")
            elif not _close(k, have[k], want[k]):
                bad.append(f"{k}: stored {_show(have[k])}, re-derived {_show(want[k])}")
    unknown = [p for p, _ in leaves(tree) if classify(p) is None]
    stray = [p for p, _ in leaves(tree) if classify(p) == "derived" and p not in seen]
    rows = [LmiCheck("record.derived", None, float(len(bad)), False, None,
                     f"{b} (a derived number must follow from the record's primary data)")
            for b in bad[:20]]
    if len(bad) > 20:
        rows.append(_fail("record.derived", f"{len(bad) - 20} more derived fields differ"))
    rows += [_fail("record.unknown", f"{p}: not a field of the design record (schema "
                   "ismpc-gen/design/1)") for p in (unknown + stray)[:20]]
    if not rows:
        rows.append(LmiCheck("record.derived", None, 0.0, True, None,
                             f"{len(seen)} derived fields re-derived from the primary data"))
    return rows


def _show(v) -> str:
    if isinstance(v, float):
        return f"{v:.10g}"
    s = repr(v)
    return s if len(s) <= 60 else s[:57] + "..."


def check_record(data: dict) -> tuple[LmiCheck, ...]:
    """Everything ``certify`` checks without the interval prover: the LMIs and record checks
    (:func:`ismpc_gen.certify.check_tree`), the model and box against the spec text
    (:func:`spec_rows`) and every derived field (:func:`compare`). ``render``, ``check``,
    ``report``, ``simulate`` and ``verify`` refuse a record for which a row fails."""
    rows = tuple(certify.check_tree(data)) + tuple(spec_rows(data)) + tuple(compare(data))
    return rows + (verdict_row(data, rows),)


def verdict_row(data: dict, rows) -> LmiCheck:
    """``record.verdict``: the stored verdict is one of the three values and claims no more
    than these checks give (the interval proof aside: ``certify`` compares that too)."""
    stored = lookup_or(data, "certificate.verdict.value")
    if stored not in verdict_mod.VALUES:
        return _fail("record.verdict", f"certificate.verdict.value {_show(stored)} is not one of "
                     f"{', '.join(verdict_mod.VALUES)}")
    again = verdict_mod.decide(data, rows).value
    ok = verdict_mod.VALUES.index(stored) >= verdict_mod.VALUES.index(again)
    return LmiCheck("record.verdict", None, 0.0 if ok else 1.0, ok, None,
                    f"design.json claims {stored!r}" + ("" if ok else
                                                       f", but the checks give {again!r}"))
