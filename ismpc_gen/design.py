"""The solved design as one typed record, and its file form ``design.json``.

``design.json`` (schema ``ismpc-gen/design/1``) is the single source of truth for rendering and
simulation: keys sorted, floats printed by ``repr`` (shortest round-trip), no timestamps. Every
matrix is in physical (unscaled) coordinates; the solver's scaling is stored separately in
``certificate.scaling``.

Readers use the typed record (:class:`Design` and its frozen sub-records :class:`Certificate`,
:class:`BoundsInfo`, :class:`Provenance`), never the raw tree. :func:`from_dict` validates what
rendering and simulation rely on (schema, shapes, finiteness) and raises
:class:`~ismpc_gen.errors.DesignFileError` otherwise; the certificate, bounds and provenance
views are read leniently (an absent or unreadable part is ``None`` or empty), because judging
them is :mod:`ismpc_gen.certify`'s business: it re-checks ``Design.data`` as untrusted input,
walking it with :func:`lookup` / :func:`lookup_or`, the one accessor of the tree.

This module imports no stage (the spec text a record carries is parsed by
:func:`ismpc_gen.spec_text.record_spec`, which imports the spec stage lazily), so the
independent checker can use it. A record is
assembled from a synthesis by :mod:`ismpc_gen.assemble`.
"""

from __future__ import annotations

import hashlib
import json
import math
from collections.abc import Mapping
from dataclasses import dataclass, field
from pathlib import Path
from types import MappingProxyType
from typing import Any

import numpy as np

from .cells import record_directions
from .errors import DesignFileError

SCHEMA = "ismpc-gen/design/1"


# ----------------------------------------------------------------------------- tree accessor

class MissingKey(KeyError):
    """A dotted path that is absent from a design tree; ``args[0]`` is the path."""


def lookup(tree: Any, path: str) -> Any:
    """The node at dotted ``path`` (``"certificate.theorem2.P"``) of a design tree.

    Raises
    ------
    MissingKey
        When a part of the path is absent or a node on the way is not an object.
    """
    node: Any = tree
    for part in path.split("."):
        if not isinstance(node, dict) or part not in node:
            raise MissingKey(path)
        node = node[part]
    return node


def lookup_or(tree: Any, path: str, default: Any = None) -> Any:
    """Like :func:`lookup`, but ``default`` when the path is absent or its value is null."""
    try:
        v = lookup(tree, path)
    except MissingKey:
        return default
    return default if v is None else v


# ----------------------------------------------------------------------------- typed records

@dataclass(frozen=True)
class Bracket:
    """``[lower, upper]`` of a sup: attained lower end, certified upper end (either may be
    absent)."""

    lower: float | None = None
    upper: float | None = None


@dataclass(frozen=True)
class EpsBound:
    """One global eps of the bounds stage (``bounds.eps_f0`` ...): the value used, its bracket
    and how it was obtained (``method``: the bounds mode)."""

    value: float | None = None
    lower: float | None = None
    upper: float | None = None
    method: str | None = None


@dataclass(frozen=True, eq=False)
class DesignSlab:
    index: int
    lower: float
    upper: float
    theta: np.ndarray            # (N,)
    operating_point: np.ndarray  # (N,)
    contains_origin: bool
    A: np.ndarray                # (n, n)
    B: np.ndarray                # (n, m)
    C: np.ndarray                # (n,)
    Q: np.ndarray                # (1, N)
    f: float
    K: np.ndarray                # (m, N)
    D: np.ndarray                # (m,)
    alpha: float
    upsilon_coeff: float
    error_ratio: Bracket | None = None   # sup ||e_i|| / ||xbar|| on the slab
    error_abs: Bracket | None = None     # sup ||e_i|| on the slab
    eps: tuple[float | None, float | None] | None = None   # (eps_f, eps_g) Theorem 2 used
    # the step integrates (M_i + dM) xbar + c_i + dc (gains.integrand_dM / integrand_dc):
    # the one-sample drift of s on the slab's PALM taken out; zeros: the rectangle rule
    dM: np.ndarray | None = None     # (m, N)
    dc: np.ndarray | None = None     # (m,)
    H: np.ndarray | None = None      # (m, m) gains.input_hold; None: forward Euler
    #: a cell's added directions: (xbar index, lower, upper) each; () for a slab
    cuts: tuple[tuple[int, float, float], ...] = ()


@dataclass(frozen=True)
class BoundsInfo:
    """``bounds``: the eps mode (``"certified"``, ``"sampled"``, ``"explicit"``) and the three
    global eps. Every field is None when the record does not hold it."""

    mode: str | None = None
    eps_f0: EpsBound | None = None
    eps_f: EpsBound | None = None
    eps_g: EpsBound | None = None

    def eps(self, key: str) -> EpsBound | None:
        """The global eps named ``key`` (``"eps_f0"``, ``"eps_f"`` or ``"eps_g"``)."""
        return {"eps_f0": self.eps_f0, "eps_f": self.eps_f, "eps_g": self.eps_g}[key]


@dataclass(frozen=True)
class StoredVerdict:
    """``certificate.verdict`` as the design stage recorded it (see :mod:`ismpc_gen.verdict`)."""

    value: str
    reason: str = ""
    attained_ratio: float | None = None


@dataclass(frozen=True, eq=False)
class InvariantSet:
    """The certified set of initial states ``{xbar : xbar^T P xbar <= level}``."""

    P: np.ndarray                                # (N, N)
    level: float
    #: per variable, where the set meets its axis (the other variables 0): sqrt(level / P_kk)
    axis_intercepts: tuple[float, ...] | None = None
    #: per variable, the set's true extent (the others free): sqrt(level (P^-1)_kk); every
    #: point of the set has |xbar_k| <= extent[k], and the bound is attained
    extent: tuple[float, ...] | None = None


@dataclass(frozen=True)
class StoredCheck:
    """One stored ``max_eig`` row of the certificate: ``part`` is ``"lemma1"``,
    ``"theorem2"`` or ``"invariant_set"``."""

    part: str
    label: str | None
    slab: int | None
    value: float


@dataclass(frozen=True)
class LoopLevel:
    """One level of ``certificate.implemented`` (at the spec's sample time, or dt -> 0)."""

    holds: bool = False
    sample_time: float | None = None
    level: float | None = None
    extent: tuple[float, ...] | None = None      # of {V <= level}: sqrt(level (P^-1)_kk)
    ultimate_level: float | None = None
    s_max: float | None = None
    reason: str = ""


@dataclass(frozen=True)
class ImplementedLoop:
    """``certificate.implemented``: the loop the generated code closes
    (:mod:`ismpc_gen.implemented`). Not trusted: ``certify`` re-derives it."""

    holds: bool = False                          # at the spec's sample time
    loop: str = ""
    rounding: str = ""
    reason: str = ""
    sampled: LoopLevel | None = None
    continuous: LoopLevel | None = None
    max_sample_time: float | None = None
    lyapunov: str = "theorem2"                   # the sampled argument's P: "theorem2" | "sampled"


@dataclass(frozen=True, eq=False)
class Certificate:
    """``certificate``: the stored verdict, Theorem 2's form, the margin, the stored LMI
    values and the certified set. Not trusted: :mod:`ismpc_gen.certify` re-checks the tree."""

    verdict: StoredVerdict | None = None
    form: str | None = None                      # Theorem 2 form: "paper" | "exact"
    margin: float | None = None
    invariant_set: InvariantSet | None = None
    checks: tuple[StoredCheck, ...] = ()
    implemented: ImplementedLoop | None = None
    young_weight: float = 1.0                    # Theorem 2's Young weight (1: eq. lmi2)


@dataclass(frozen=True)
class Attempt:
    """One row of the design search (``provenance.attempts``)."""

    slabs: Any = None
    lemma1: Any = None
    eps: Any = None
    result: Any = None
    max_eig: float | None = None
    eps_scale: float | None = None
    half_widths: tuple[float, ...] | None = None
    box_scale: float = 1.0          # the row ran on the spec's box scaled by this


@dataclass(frozen=True)
class SearchInfo:
    """``provenance.search``: what the design search chose."""

    lemma1: Any = None
    eps: Any = None
    eps_scale: float | None = None


@dataclass(frozen=True)
class Provenance:
    """``provenance``: the design options as stored, the search and its attempts."""

    options: Mapping[str, Any] = field(default_factory=lambda: MappingProxyType({}))
    search: SearchInfo | None = None
    attempts: tuple[Attempt, ...] = ()
    solver: str | None = None


@dataclass(frozen=True, eq=False)
class Design:
    """Typed view of design.json.

    Readers use the attributes (the certificate, bounds and provenance as the frozen records
    :class:`Certificate`, :class:`BoundsInfo`, :class:`Provenance`). ``data`` is the full JSON
    tree: it is what is written back (:meth:`to_json`) and what :mod:`ismpc_gen.certify`
    re-checks as untrusted input; nothing else reads it.
    """

    name: str
    states: tuple[str, ...]
    inputs: tuple[str, ...]
    parameters: tuple[tuple[str, str], ...]   # (name, expression text) in declaration order
    dynamics: tuple[str, ...]                 # expression text per state, as in the spec
    lower: np.ndarray                         # (N,) box over xbar
    upper: np.ndarray
    theta: np.ndarray                         # (N,)
    breakpoints: np.ndarray                   # (l+2,)
    slabs: tuple[DesignSlab, ...]
    S: np.ndarray                             # (m, N)
    gamma: float
    delta: float
    sample_time: float
    data: dict                                # the whole JSON tree (certify's input)
    spec_sha256: str = ""
    bounds: BoundsInfo = BoundsInfo()
    certificate: Certificate | None = None    # None: the record carries no certificate
    provenance: Provenance = Provenance()
    units: tuple[tuple[str, str], ...] = ()   # system.units: (variable, unit) in xbar order
    #: system.equilibrium: (variable, physical value) in xbar order; () when the model is
    #: written in deviations. Every array of the record is in deviations from it.
    equilibrium: tuple[tuple[str, float], ...] = ()
    time_unit: str = ""                       # system.time_unit ("" : not given, seconds)
    #: partition.directions: a partition into cells, as (xbar index, breakpoints) per added
    #: direction; the cells are row-major, theta's slab first. () for the paper's slabs
    directions: tuple[tuple[int, np.ndarray], ...] = ()

    @property
    def xbar_eq(self) -> np.ndarray:
        """The equilibrium over xbar = [x; u] (zeros without one)."""
        eq = dict(self.equilibrium)
        return np.array([float(eq.get(v, 0.0)) for v in self.states + self.inputs])

    @property
    def time(self) -> str:
        """The time unit for printing (``s`` unless the spec names another)."""
        return self.time_unit or "s"

    def unit(self, name: str) -> str:
        """The unit of a state or input ("" when the spec gives none)."""
        return dict(self.units).get(name, "")

    @property
    def n(self) -> int:
        return len(self.states)

    @property
    def m(self) -> int:
        return len(self.inputs)

    @property
    def N(self) -> int:
        return self.n + self.m

    @property
    def origin_slab(self) -> int:
        return next(s.index for s in self.slabs if s.contains_origin)

    @property
    def invariant_set(self) -> InvariantSet | None:
        """The certified set of initial states, or None when the design has none."""
        return None if self.certificate is None else self.certificate.invariant_set

    def to_json(self) -> bytes:
        return dumps(self.data)

    def __repr__(self) -> str:
        v = None if self.certificate is None or self.certificate.verdict is None else \
            self.certificate.verdict.value
        return (f"<design record {self.name!r}: {v or 'no certificate'}; states "
                f"{', '.join(self.states)}; inputs {', '.join(self.inputs)}; "
                f"{len(self.slabs)} slabs>")

    @property
    def sha256(self) -> str:
        return hashlib.sha256(self.to_json()).hexdigest()


# ----------------------------------------------------------------------------- JSON helpers

def _plain(obj: Any) -> Any:
    """numpy -> lists of Python floats; tuples -> lists; reject non-finite floats."""
    if isinstance(obj, np.ndarray):
        return _plain(obj.tolist())
    if isinstance(obj, (np.floating, float)):
        v = float(obj)
        if not math.isfinite(v):
            raise DesignFileError(f"non-finite number {v!r} cannot be stored in design.json")
        return 0.0 if v == 0.0 else v      # no negative zero: keeps bytes stable
    if isinstance(obj, (np.integer,)):
        return int(obj)
    if isinstance(obj, (np.bool_,)):
        return bool(obj)
    if isinstance(obj, dict):
        return {str(k): _plain(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [_plain(v) for v in obj]
    return obj


def dumps(data: dict) -> bytes:
    """Canonical bytes of a design tree: sorted keys, one-space indent, trailing newline."""
    text = json.dumps(_plain(data), sort_keys=True, indent=1, allow_nan=False,
                      ensure_ascii=True)
    return (text + "\n").encode("ascii")


# ----------------------------------------------------------------------------- loading

def _get(tree: dict, path: str):
    """:func:`lookup`, a missing key reported as a :class:`DesignFileError`."""
    try:
        return lookup(tree, path)
    except MissingKey:
        raise DesignFileError(f"missing key {path!r}", field="design.json") from None


def _array(tree: dict, path: str, shape: tuple[int, ...], value=None) -> np.ndarray:
    raw = _get(tree, path) if value is None else value
    try:
        arr = np.array(raw, dtype=float)
    except (TypeError, ValueError):
        raise DesignFileError(f"{path} is not a numeric array", field="design.json") from None
    if arr.shape != shape:
        raise DesignFileError(f"{path} has shape {arr.shape}, expected {shape}",
                              field="design.json")
    if not np.all(np.isfinite(arr)):
        raise DesignFileError(f"{path} holds a non-finite number", field="design.json")
    return arr


def _num(tree: dict, path: str, value=None) -> float:
    raw = _get(tree, path) if value is None else value
    if isinstance(raw, bool) or not isinstance(raw, (int, float)) or not math.isfinite(raw):
        raise DesignFileError(f"{path} must be a finite number, got {raw!r}", field="design.json")
    return float(raw)


# ----------------------------------------------------------------------------- lenient views

def _number_or_none(v: Any) -> float | None:
    """``float(v)`` for a JSON number, else None (a view, not a validation)."""
    if isinstance(v, bool) or not isinstance(v, (int, float)):
        return None
    return float(v)


def _node(tree: Any, path: str) -> dict:
    """The object at ``path``, or ``{}`` when it is absent, null or not an object."""
    v = lookup_or(tree, path, {})
    return v if isinstance(v, dict) else {}


def _bracket_view(raw: Any) -> Bracket | None:
    if not isinstance(raw, dict) or not raw:
        return None
    return Bracket(lower=_number_or_none(raw.get("lower")),
                   upper=_number_or_none(raw.get("upper")))


def _eps_bound_view(raw: Any) -> EpsBound | None:
    if not isinstance(raw, dict):
        return None
    method = raw.get("method")
    return EpsBound(value=_number_or_none(raw.get("value")),
                    lower=_number_or_none(raw.get("lower")),
                    upper=_number_or_none(raw.get("upper")),
                    method=None if method is None else str(method))


def _slab_eps_view(raw: Any) -> tuple[float | None, float | None] | None:
    if not isinstance(raw, dict):
        return None
    return _number_or_none(raw.get("f")), _number_or_none(raw.get("g"))


def bounds_view(data: dict) -> BoundsInfo:
    """The ``bounds`` part of a design tree as a :class:`BoundsInfo` (lenient)."""
    b = _node(data, "bounds")
    mode = b.get("mode")
    return BoundsInfo(mode=None if mode is None else str(mode),
                      eps_f0=_eps_bound_view(b.get("eps_f0")),
                      eps_f=_eps_bound_view(b.get("eps_f")),
                      eps_g=_eps_bound_view(b.get("eps_g")))


def _verdict_view(raw: Any) -> StoredVerdict | None:
    if not isinstance(raw, dict) or not raw:
        return None
    value = raw.get("value")
    return StoredVerdict(value=value, reason=str(raw.get("reason", "")),
                         attained_ratio=_number_or_none(raw.get("attained_ratio")))


def _invariant_view(raw: Any) -> InvariantSet | None:
    if not isinstance(raw, dict) or not raw:
        return None
    try:
        P = np.array(raw["P"], dtype=float)
        level = float(raw["level"])
    except (KeyError, TypeError, ValueError):
        return None
    return InvariantSet(P=P, level=level, axis_intercepts=_floats(raw.get("axis_intercepts")),
                        extent=_floats(raw.get("extent")))


def _floats(raw: Any) -> tuple[float, ...] | None:
    try:
        return None if raw is None else tuple(float(v) for v in raw)
    except (TypeError, ValueError):
        return None


def _loop_level_view(raw: Any) -> LoopLevel | None:
    if not isinstance(raw, dict) or not raw:
        return None
    return LoopLevel(holds=bool(raw.get("holds")),
                     sample_time=_number_or_none(raw.get("sample_time")),
                     level=_number_or_none(raw.get("level")),
                     extent=_floats(raw.get("extent")),
                     ultimate_level=_number_or_none(raw.get("ultimate_level")),
                     s_max=_number_or_none(raw.get("s_max")), reason=str(raw.get("reason", "")))


def _implemented_view(raw: Any) -> ImplementedLoop | None:
    if not isinstance(raw, dict) or not raw:
        return None
    return ImplementedLoop(holds=bool(raw.get("holds")), loop=str(raw.get("loop", "")),
                           rounding=str(raw.get("rounding", "")),
                           reason=str(raw.get("reason", "")),
                           sampled=_loop_level_view(raw.get("sampled")),
                           continuous=_loop_level_view(raw.get("continuous")),
                           max_sample_time=_number_or_none(raw.get("max_sample_time")),
                           lyapunov=str(raw.get("lyapunov", "theorem2")))


def _stored_checks(cert: dict) -> tuple[StoredCheck, ...]:
    out = []
    for part in ("lemma1", "theorem2", "invariant_set"):
        node = cert.get(part)
        rows = node.get("max_eig") if isinstance(node, dict) else None
        for c in rows or ():
            if not isinstance(c, dict) or _number_or_none(c.get("value")) is None:
                continue
            out.append(StoredCheck(part=part, label=c.get("label"), slab=c.get("slab"),
                                   value=float(c["value"])))
    return tuple(out)


def certificate_view(data: dict) -> Certificate | None:
    """The ``certificate`` part of a design tree (lenient); None when there is none."""
    cert = lookup_or(data, "certificate", None)
    if not isinstance(cert, dict) or not cert:
        return None
    form = lookup_or(cert, "theorem2.form", None)
    return Certificate(verdict=_verdict_view(cert.get("verdict")),
                       form=None if form is None else str(form),
                       margin=_number_or_none(cert.get("margin")),
                       invariant_set=_invariant_view(cert.get("invariant_set")),
                       checks=_stored_checks(cert),
                       implemented=_implemented_view(cert.get("implemented")),
                       young_weight=float(_number_or_none(
                           lookup_or(cert, "theorem2.young_weight", 1.0)) or 1.0))


def _attempt_view(raw: dict) -> Attempt:
    hw = raw.get("half_widths")
    return Attempt(slabs=raw.get("slabs"), lemma1=raw.get("lemma1"), eps=raw.get("eps"),
                   result=raw.get("result"), max_eig=_number_or_none(raw.get("max_eig")),
                   eps_scale=_number_or_none(raw.get("eps_scale")),
                   half_widths=None if not isinstance(hw, list)
                   else tuple(float(v) for v in hw),
                   box_scale=_number_or_none(raw.get("box_scale")) or 1.0)


def provenance_view(data: dict) -> Provenance:
    """The ``provenance`` part of a design tree (lenient)."""
    prov = _node(data, "provenance")
    opts = prov.get("options")
    srch = prov.get("search")
    return Provenance(
        options=MappingProxyType(dict(opts) if isinstance(opts, dict) else {}),
        search=None if not isinstance(srch, dict) or not srch else SearchInfo(
            lemma1=srch.get("lemma1"), eps=srch.get("eps"),
            eps_scale=_number_or_none(srch.get("eps_scale"))),
        attempts=tuple(_attempt_view(a) for a in prov.get("attempts") or ()
                       if isinstance(a, dict)),
        solver=None if prov.get("solver") is None else str(prov["solver"]))


#: What reading a damaged tree may raise besides DesignFileError (a wrong type where the schema
#: has a number, a list or an object): each becomes a DesignFileError naming it.
MALFORMED = (TypeError, ValueError, KeyError, AttributeError, IndexError, ZeroDivisionError,
             OverflowError, np.linalg.LinAlgError)


def malformed(exc: BaseException, where: str = "design.json") -> DesignFileError:
    """The one-line refusal of a record that a reader could not read (see :data:`MALFORMED`)."""
    what = f"missing {exc.args[0]}" if isinstance(exc, KeyError) and exc.args else \
        f"{type(exc).__name__}: {exc}"
    return DesignFileError(f"malformed record ({what})", field=where,
                           hint="Consider regenerating it with `ismpc-gen design`")


def from_dict(data: dict) -> Design:
    """Validate a design tree (schema, shapes, finiteness) and build the typed record.

    Raises
    ------
    DesignFileError
        On any damage: a wrong schema, shape, type or value, naming what it found.
    """
    try:
        return _from_dict(data)
    except DesignFileError:
        raise
    except MALFORMED as exc:
        raise malformed(exc) from None


def _from_dict(data: dict) -> Design:
    if not isinstance(data, dict):
        raise DesignFileError("top level must be a JSON object", field="design.json")
    schema = data.get("schema")
    if schema != SCHEMA:
        raise DesignFileError(f"schema is {schema!r}, this tool reads {SCHEMA!r}",
                              field="design.json",
                              hint="Consider regenerating it with `ismpc-gen design`")
    states = tuple(_get(data, "system.states"))
    inputs = tuple(_get(data, "system.inputs"))
    n, m = len(states), len(inputs)
    N = n + m
    name = _get(data, "system.name")
    if not isinstance(name, str) or not name.isidentifier():
        raise DesignFileError(f"system.name {name!r} is not an identifier", field="design.json")
    raw_slabs = _get(data, "slabs")
    directions = record_directions(lookup_or(data, "partition.directions", None), N)
    cells = math.prod(len(b) - 1 for _, b in directions)
    if not isinstance(raw_slabs, list) or len(raw_slabs) % cells:
        raise DesignFileError(f"slabs must hold one entry per cell, a multiple of {cells}",
                              field="design.json")
    bps = _array(data, "partition.breakpoints", (len(raw_slabs) // cells + 1,))
    if not np.all(np.diff(bps) > 0):
        raise DesignFileError("partition.breakpoints are not strictly increasing",
                              field="design.json")
    K = _get(data, "gains.K")
    D = _get(data, "gains.D")
    alpha = _get(data, "gains.alpha")
    ups = _get(data, "gains.upsilon_coeff")
    gains = _get(data, "gains")
    dM = gains.get("integrand_dM") if isinstance(gains, dict) else None
    dc = gains.get("integrand_dc") if isinstance(gains, dict) else None
    hold = gains.get("input_hold") if isinstance(gains, dict) else None
    if (dM is None) != (dc is None):
        raise DesignFileError("gains.integrand_dM and gains.integrand_dc come together (or "
                              "neither: the rectangle rule)", field="design.json")
    for key, seq in (("gains.K", K), ("gains.D", D), ("gains.alpha", alpha),
                     ("gains.upsilon_coeff", ups)) + (
            (("gains.integrand_dM", dM), ("gains.integrand_dc", dc)) if dM is not None else ()) + (
            (("gains.input_hold", hold),) if hold is not None else ()):
        if not isinstance(seq, list) or len(seq) != len(raw_slabs):
            raise DesignFileError(f"{key} must have one entry per slab ({len(raw_slabs)})",
                                  field="design.json")
    slabs = [_design_slab(data, i, s, (n, m, N), (K, D, alpha, ups, dM, dc, hold))
             for i, s in enumerate(raw_slabs)]
    if sum(s.contains_origin for s in slabs) != 1:
        raise DesignFileError("exactly one slab must contain the origin", field="design.json")
    S = _array(data, "gains.S", (m, N))
    if abs(np.linalg.det(S[:, n:])) < 1e-300:
        raise DesignFileError("gains.S: S_u is singular", field="design.json")
    dyn = _get(data, "system.dynamics")
    if not isinstance(dyn, dict) or sorted(dyn) != sorted(states):
        raise DesignFileError("system.dynamics must have one entry per state",
                              field="design.json")
    params = tuple((p["name"], str(p["expr"])) for p in _get(data, "system.parameters"))
    lower = _array(data, "region.lower", (N,))
    upper = _array(data, "region.upper", (N,))
    if not np.all(lower < upper):
        raise DesignFileError("region.lower must be below region.upper", field="design.json")
    sample_time = _num(data, "gains.sample_time")
    gamma = _num(data, "gains.gamma")
    delta = _num(data, "gains.delta")
    for key, val in (("gains.sample_time", sample_time), ("gains.gamma", gamma),
                     ("gains.delta", delta)):
        if val <= 0:
            raise DesignFileError(f"{key} must be positive, got {val!r}", field="design.json")
    return Design(
        name=name, states=states, inputs=inputs, parameters=params,
        dynamics=tuple(str(dyn[s]) for s in states),
        lower=lower, upper=upper,
        theta=_array(data, "partition.theta", (N,)), breakpoints=bps,
        slabs=tuple(slabs), S=S, gamma=gamma, delta=delta, sample_time=sample_time, data=data,
        spec_sha256=str(lookup_or(data, "system.spec_sha256", "")),
        bounds=bounds_view(data), certificate=certificate_view(data),
        provenance=provenance_view(data), units=_units_view(data, states + inputs),
        equilibrium=_equilibrium_view(data, states + inputs),
        time_unit=str(lookup_or(data, "system.time_unit", "") or ""),
        directions=directions,
    )


def _design_slab(data: dict, i: int, s, dims, per_slab) -> DesignSlab:
    """``slabs[i]`` with its gains (``per_slab``: the gains lists K, D, alpha, upsilon_coeff,
    integrand_dM, integrand_dc, input_hold, the last three possibly None)."""
    n, m, N = dims
    K, D, alpha, ups, dM, dc, hold = per_slab
    p = f"slabs[{i}]"
    if not isinstance(s, dict):
        raise DesignFileError(f"{p} is not an object", field="design.json")
    try:
        return DesignSlab(
            index=i, lower=_num(s, "lower"), upper=_num(s, "upper"),
            theta=_array(s, "theta", (N,)),
            operating_point=_array(s, "operating_point", (N,)),
            contains_origin=bool(_get(s, "contains_origin")),
            A=_array(s, "A", (n, n)), B=_array(s, "B", (n, m)), C=_array(s, "C", (n,)),
            Q=_array(s, "Q", (1, N)), f=_num(s, "f"),
            K=_array(data, f"gains.K[{i}]", (m, N), K[i]),
            D=_array(data, f"gains.D[{i}]", (m,), D[i]),
            alpha=_num(data, f"gains.alpha[{i}]", alpha[i]),
            upsilon_coeff=_num(data, f"gains.upsilon_coeff[{i}]", ups[i]),
            error_ratio=_bracket_view(s.get("error_ratio")),
            error_abs=_bracket_view(s.get("error_abs")),
            eps=_slab_eps_view(s.get("eps")),
            dM=None if dM is None else _array(data, f"gains.integrand_dM[{i}]", (m, N),
                                              dM[i]),
            dc=None if dc is None else _array(data, f"gains.integrand_dc[{i}]", (m,),
                                              dc[i]),
            H=None if hold is None else _array(data, f"gains.input_hold[{i}]", (m, m),
                                               hold[i]),
            cuts=tuple((int(c["index"]), _num(c, "lower"), _num(c, "upper"))
                       for c in s.get("cuts") or ()),
        )
    except DesignFileError as exc:
        raise DesignFileError(f"{p}: {exc.message}", field="design.json") from None


def _equilibrium_view(data: dict, names) -> tuple[tuple[str, float], ...]:
    raw = lookup_or(data, "system.equilibrium", None)
    if not isinstance(raw, dict):
        return ()
    try:
        return tuple((n, _num(raw, n)) for n in names)
    except DesignFileError as exc:
        raise DesignFileError(f"system.equilibrium: {exc.message}", field="design.json") from None


def _units_view(data: dict, names) -> tuple[tuple[str, str], ...]:
    raw = lookup_or(data, "system.units", None)
    if not isinstance(raw, dict):
        return ()
    return tuple((n, str(raw[n])) for n in names if n in raw)


def load(path: str | Path) -> Design:
    """Read and validate a design.json."""
    p = Path(path)
    if p.is_dir():
        p = p / "design.json"
    try:
        text = p.read_text(encoding="utf-8")
    except OSError as exc:
        raise DesignFileError(f"cannot read {p}: {exc.strerror}", field="design.json") from None
    except UnicodeDecodeError:
        raise DesignFileError(f"{p.name} is not UTF-8 text", field="design.json") from None

    def _no_constant(name: str):      # NaN, Infinity: not JSON numbers, never a design's
        raise ValueError(f"{name} is not a JSON number")

    try:
        data = json.loads(text, parse_constant=_no_constant)
    except (ValueError, RecursionError) as exc:
        if not isinstance(exc, json.JSONDecodeError):
            raise DesignFileError(f"{p.name} is not a design record ({exc})",
                                  field="design.json") from None
        raise DesignFileError(f"{p.name} is not valid JSON ({exc.msg} at line {exc.lineno})",
                              field="design.json",
                              hint="Consider regenerating it with `ismpc-gen design`") from None
    return from_dict(data)


def save(design: Design, path: str | Path) -> None:
    Path(path).write_bytes(design.to_json())


# ----------------------------------------------------------------------------- call hook

# ``ismpc_gen.design(spec, **options)`` runs the pipeline while ``ismpc_gen.design.Design``
# stays the record: this module's class is the package root's call hook, which imports the API
# at call time only (so this module imports no stage, and the checker's import stays light).
import sys as _sys  # noqa: E402

from . import DesignModule  # noqa: E402

_sys.modules[__name__].__class__ = DesignModule
