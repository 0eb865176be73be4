"""Load and validate a TOML spec (or a built-in example name) into a frozen :class:`Spec`.

Validation happens here, before any numeric work; every failure is a one-line
:class:`~ismpc_gen.errors.SpecError` that names its field.
"""

from __future__ import annotations

import difflib
import hashlib
import importlib.resources
import math
import re
from dataclasses import dataclass, replace
from pathlib import Path

import numpy as np
import sympy as sp

try:
    import tomllib
except ModuleNotFoundError:  # pragma: no cover - Python 3.10
    import tomli as tomllib  # type: ignore[no-redef]

from . import equilibrium as _eq
from . import expr as _expr
from . import options as _opt
from .backends import registry
from .errors import SpecError, did_you_mean
from .walker import iv_eval


@dataclass(frozen=True)
class DesignOptions:
    """The ``[design]`` table. Defaults, allowed values and meanings are
    :data:`ismpc_gen.options.OPTIONS` (one table, read here and by every stage)."""

    gamma: float = _opt.default("gamma")
    delta: float = _opt.default("delta")
    sample_time: float = _opt.default("sample_time")
    bounds: str = _opt.default("bounds")                         # one of options.BOUNDS_MODES
    eps: tuple[float, float, float] | None = _opt.default("eps")  # (eps_f0, eps_f, eps_g)
    offsets: tuple[tuple[float, ...], ...] | None = _opt.default("offsets")   # per slab
    eps_split: str = _opt.default("eps_split")
    eps_weight: float | None = _opt.default("eps_weight")
    per_slab_eps: bool = _opt.default("per_slab_eps")
    gain_bound: float | None = _opt.default("gain_bound")
    decay_rate: float = _opt.default("decay_rate")
    margin: float = _opt.default("margin")
    input_speed: float | None = _opt.default("input_speed")
    refine_limit: int = _opt.default("refine_limit")
    invariant_set: bool = _opt.default("invariant_set")
    sliding_form: str = _opt.default("sliding_form")
    uncertain_rows: str = _opt.default("uncertain_rows")
    coupling: str = _opt.default("coupling")
    speed_limit: float | None = _opt.default("speed_limit")
    alternations: int = _opt.default("alternations")
    search: bool = _opt.default("search")
    condition_bound: float | None = _opt.default("condition_bound")
    budget: float = _opt.default("budget")
    region: str = _opt.default("region")
    region_objective: str = _opt.default("region_objective")
    sliding_decay: float | None = _opt.default("sliding_decay")
    young_weight: float | None = _opt.default("young_weight")
    given: tuple[str, ...] = _opt.default("given")   # the [design] keys the spec set explicitly


@dataclass(frozen=True, eq=False)
class Spec:
    """A validated plant spec. Expressions are SymPy, parameters already substituted."""

    name: str
    states: tuple[str, ...]
    inputs: tuple[str, ...]
    parameters: tuple[tuple[str, float], ...]       # in declaration order, evaluated
    parameter_exprs: tuple[tuple[str, str], ...]    # as written in the spec
    dynamics: tuple[sp.Expr, ...]                   # one per state, in the xbar symbols
    dynamics_text: tuple[str, ...]                  # as written in the spec
    symbols: tuple[sp.Symbol, ...]                  # xbar symbols: states then inputs
    lower: tuple[float, ...]                        # box over xbar
    upper: tuple[float, ...]
    theta: tuple[float, ...]                        # over xbar
    breakpoints: tuple[float, ...]                  # ascending, l+2 values for l+1 slabs
    operating_points: tuple[tuple[float, ...], ...]  # full xbar per slab
    design: DesignOptions
    source: str                                     # the TOML text (or the example's text)
    source_sha256: str
    origin: str                                     # file path or "builtin:NAME"
    units: tuple[tuple[str, str], ...] = ()         # [units]: (variable, unit), xbar order
    #: [equilibrium]: (variable, value) over xbar, physical; () when the spec has none (then
    #: the model is written in deviations). With one, ``dynamics``, ``lower``/``upper``,
    #: ``breakpoints`` and ``operating_points`` are the physical ones shifted to deviations
    #: from it (x = x_eq + dx, u = u_eq + du), and ``dynamics_text`` is the shifted text
    equilibrium: tuple[tuple[str, float], ...] = ()
    physical_dynamics_text: tuple[str, ...] = ()    # [dynamics] as written (with [equilibrium])
    time_unit: str = ""                              # [units] time = "..." ("" if not given)

    @property
    def variables(self) -> tuple[str, ...]:
        return self.states + self.inputs


# ============================================================================ loading





#: The paper's two examples, shipped as ``ismpc_gen/examples/NAME.toml``.
PAPER_EXAMPLES = ("chua", "pendulum", "pendulum_paper")
#: The plant corpus, shipped as ``ismpc_gen/examples/corpus/NAME.toml`` (its README.md lists the
#: physics and sources). Usable by plain name, like the paper's examples.
CORPUS = ("attitude_tanh", "ball_beam", "boost", "cartpole_reduced", "cstr", "dc_motor",
          "duffing", "flexible_joint", "maglev", "pendulum_actuator", "quadtank", "tank",
          "three_tank", "vanderpol")
#: Every built-in example name: the paper's first, then the corpus.
EXAMPLES = PAPER_EXAMPLES + CORPUS

#: Words no spec name may take, and identifiers the generated code defines: from every
#: registered backend (:mod:`ismpc_gen.backends.registry`).
RESERVED_WORDS = registry.LiveTuple(lambda: tuple(sorted(registry.keywords())))
GENERATED_NAMES = registry.LiveTuple(lambda: tuple(sorted(registry.generated_names())))

#: The top-level keys and sections a spec may have (any other is an error naming the nearest).
TOP_KEYS = {"name", "states", "inputs", "parameters", "dynamics", "region", "partition", "design",
             "units", "equilibrium"}
#: The ``[units]`` key that names the time unit (unless a state or input is called so).
TIME_KEY = "time"
#: A unit string: printable ASCII, short, safe inside a C comment and a Markdown table.
_UNIT = re.compile(r"[A-Za-z0-9 ./^()%+-]{1,16}")
#: The keys of the ``[partition]`` section.
PARTITION_KEYS = {"theta", "breakpoints", "operating_points", "slabs"}
_DESIGN_NUMBERS = set(_opt.names("number"))
#: String options and their allowed values.
_DESIGN_CHOICES = {k: _opt.choices(k) for k in _opt.names("choice")}
#: The keys of the ``[design]`` section: every option of the table (:mod:`ismpc_gen.options`).
DESIGN_KEYS = set(_opt.spec_keys())
#: What a missing required section must hold (the hint of its error).
_SECTION_HINTS = {
    "dynamics": 'Give one expression per state, e.g. [dynamics] x1 = "x2"',
    "region": "Give a bound [lower, upper] per state and input, e.g. [region] x1 = [-1, 1]",
    "partition": "It needs theta (the direction the slabs cut along) and either slabs = N "
                 "(uniform slabs) or breakpoints and operating_points; e.g. the lines "
                 "`theta = { x1 = 1 }` and `slabs = 7` under [partition]",
}


def example_path(name: str) -> Path | None:
    """Path of a built-in example spec, or None."""
    if name in PAPER_EXAMPLES:
        res = importlib.resources.files("ismpc_gen") / "examples" / f"{name}.toml"
    elif name in CORPUS:
        res = importlib.resources.files("ismpc_gen") / "examples" / "corpus" / f"{name}.toml"
    else:
        return None
    return Path(str(res))


def load_spec(source: str | Path) -> Spec:
    """Load a spec from a TOML path or a built-in example name (``pendulum``, ``chua``, or a
    corpus plant such as ``duffing``; see :data:`EXAMPLES`).

    Raises
    ------
    SpecError
        On the first validation failure, naming the field.
    """
    src = str(source)
    path = Path(src)
    if path.is_file():
        origin = src
    elif (ex := example_path(src)) is not None:
        path, origin = ex, f"builtin:{src}"
    else:
        import difflib

        close = difflib.get_close_matches(src, EXAMPLES, n=3, cutoff=0.6)
        hint = ("Did you mean " + " or ".join(map(repr, close)) + "? " if close else "") + \
            f"Consider one of the built-in examples: {', '.join(EXAMPLES)}"
        raise SpecError(f"no such file or built-in example: {src!r}", field="spec", hint=hint)
    try:
        raw = path.read_bytes()
    except OSError as exc:
        raise SpecError(f"cannot read {src}: {exc.strerror}", field="spec") from None
    try:
        text = raw.decode("utf-8")
    except UnicodeDecodeError:
        raise SpecError("file is not UTF-8 text", field="spec") from None
    return parse_spec(text, origin=origin)


def parse_spec(text: str, *, origin: str = "<string>") -> Spec:
    """Parse and validate spec TOML text."""
    try:
        data = tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        msg = str(exc).replace("\n", " ")
        raise SpecError(f"invalid TOML: {msg}", field="spec") from None
    return Validator(data, text, origin).run()


def _is_number(v: object) -> bool:
    return isinstance(v, (int, float)) and not isinstance(v, bool)


class Validator:
    """The checks of one parsed spec, section by section, into a :class:`Spec`.

    Every error is a :class:`~ismpc_gen.errors.SpecError` naming its field (and, for an
    unknown key, the nearest known one).

    Parameters
    ----------
    data : dict
        The parsed TOML tree.
    text : str
        The spec's text (hashed into ``source_sha256``, kept as ``source``).
    origin : str
        Where the text came from (a file path, ``builtin:NAME`` or ``"<string>"``).

    Notes
    -----
    :meth:`run` does the work; :meth:`check_name` reads no state and may be called on the
    class with ``self=None`` (``Validator.check_name(None, name, field)``).
    """

    def __init__(self, data: dict, text: str, origin: str):
        self.d = data
        self.text = text
        self.origin = origin
        self.unit_of: dict[str, str] = {}        # [units] per variable
        self.eq_exact: dict[str, sp.Expr] | None = None   # [equilibrium], exact
        self.pexact: dict[str, sp.Expr] = {}     # parameters from exact rationals
        self.pexprs: list[tuple[str, str]] = []  # parameters as written (for pexact)

    def quantity(self, value: object, var: str | None, field: str, names=None, *,
                 shift: bool = True) -> float:
        """A number that may carry ``var``'s unit (or deg for a variable in rad), in
        deviations from ``[equilibrium]`` (``shift``) when the spec has one."""
        val, factor = (value, sp.Integer(1)) if var is None else \
            _eq.split_unit(value, var, self.unit_of.get(var, ""), field)
        v = self.number(val, field, names)
        if self.eq_exact is None and factor == 1:
            return v
        e = self.exact(val, field) * factor
        if shift and var is not None and self.eq_exact is not None:
            e = e - self.eq_exact[var]
        return float(sp.N(e, 30))

    def exact(self, value: object, field: str) -> sp.Expr:
        """``value`` (already validated by :meth:`number`) with its decimals as exact
        rationals and the parameters as the spec's algebra defines them."""
        if len(self.pexact) < len(self.pexprs):      # the parameters as the proof reads them
            for k, e in self.pexprs[len(self.pexact):]:
                self.pexact[k] = _expr.parse(_eq.rational_text(e), self.pexact,
                                             field=f"parameters.{k}")
        text = _eq.rational_text(value if isinstance(value, str) else repr(value))
        return _expr.parse(text, self.pexact, field=field)

    # ------------------------------------------------------------------ helpers
    def table(self, key: str, *, required: bool = True) -> dict:
        v = self.d.get(key)
        if v is None:
            if required:
                states = self.d.get("states")
                first = states[0] if isinstance(states, list) and states and \
                    isinstance(states[0], str) else "x1"
                raise SpecError("missing section", field=key,
                                hint=_SECTION_HINTS.get(key, "Add it").replace("x1", first))
            return {}
        if not isinstance(v, dict):
            raise SpecError(f"must be a table, got {type(v).__name__}", field=key)
        return v

    def number(self, value: object, field: str, names=None) -> float:
        e = _expr.parse(value, names or {}, field=field)
        if e.free_symbols:
            raise SpecError(f"must be a constant, but uses {sorted(map(str, e.free_symbols))}",
                            field=field)
        try:
            v = float(e)
        except (TypeError, ValueError):
            raise SpecError(f"{value!r} is not a real number", field=field) from None
        if not math.isfinite(v):
            raise SpecError(f"{value!r} is not finite", field=field)
        return v

    def check_name(self, name: object, field: str) -> str:
        """``name`` if it may name a state, input or parameter.

        Parameters
        ----------
        name : object
            The name as the spec gives it.
        field : str
            The field for the error (``states[0]``).

        Returns
        -------
        str
            ``name``.

        Raises
        ------
        SpecError
            Not a string, not an ASCII identifier, a keyword of some backend's language
            (:data:`RESERVED_WORDS`), a reserved function or constant, or an identifier of
            the generated code (:data:`GENERATED_NAMES`, or a leading underscore).
        """
        if not isinstance(name, str):
            raise SpecError(f"names must be strings, got {name!r}", field=field)
        if not name.isidentifier() or not name.isascii():
            raise SpecError(f"{name!r} is not a valid identifier", field=field)
        if name in RESERVED_WORDS:
            raise SpecError(f"{name!r} is a {registry.languages()} keyword", field=field,
                            hint="Consider another name")
        if name in _expr.RESERVED or name in _expr.NON_SMOOTH:
            raise SpecError(f"{name!r} is a reserved function or constant name", field=field)
        if name in GENERATED_NAMES or name.startswith("_"):
            raise SpecError(f"{name!r} collides with an identifier of the generated code",
                            field=field)
        return name

    # ------------------------------------------------------------------ main
    def run(self) -> Spec:
        """Validate every section and build the :class:`Spec` (raises SpecError)."""
        d = self.d
        extra = sorted(set(d) - TOP_KEYS)
        if extra:
            raise SpecError(f"unknown key {extra[0]!r}", field="spec",
                            hint=did_you_mean(extra[0], TOP_KEYS, known="Known keys"))
        name = self.system_name()
        states = self.name_list("states")
        inputs = self.name_list("inputs")
        seen = self.distinct_names(name, states, inputs)
        symbols = tuple(sp.Symbol(s, real=True) for s in states + inputs)
        symmap = dict(zip(states + inputs, symbols))
        pvals, pexprs, pfloats = self.parameters(seen)
        self.pexprs = list(pexprs)
        variables = states + inputs
        units, time_unit = self.units(variables)
        self.unit_of = dict(units)
        equilibrium = self.equilibrium(variables, pvals, pexprs, symmap)
        dynamics, dyn_text = self.dynamics(states, {**pvals, **symmap})
        phys_text: tuple[str, ...] = ()
        if equilibrium is not None:
            phys_text = tuple(dyn_text)
            dyn_text = [_eq.deviation_text(t, equilibrium) for t in phys_text]
            dynamics = [_expr.parse(t, {**pvals, **symmap}, field=f"dynamics.{s}")
                        for s, t in zip(states, dyn_text)]
        lower, upper = self.region(variables, symmap, pvals)
        lo_a, hi_a = np.array(lower), np.array(upper)
        self.origin_inside(variables, lo_a, hi_a, pexprs, dyn_text, states, inputs)

        if equilibrium is not None:
            self.equilibrium_holds(states, phys_text, symmap)
        _check_dynamics(dynamics, symbols, lo_a, hi_a, states,
                        hint=None if equilibrium is not None else
                        lambda: _eq.suggest(dyn_text, pexprs, states, inputs, lo_a, hi_a, units))

        design = self.design_options()
        theta, bps, ops = self.partition(variables, symmap, pvals, lo_a, hi_a)
        n_slabs = len(bps) - 1
        if design.offsets is not None:
            design = replace(design, offsets=self.offsets(design.offsets, n_slabs, len(inputs),
                                                          bps))
        digest = hashlib.sha256(self.text.encode("utf-8")).hexdigest()
        return Spec(
            name=name, states=states, inputs=inputs, parameters=tuple(pfloats),
            parameter_exprs=tuple(pexprs), dynamics=tuple(dynamics),
            dynamics_text=tuple(dyn_text), symbols=symbols, lower=tuple(lower),
            upper=tuple(upper), theta=theta, breakpoints=bps, operating_points=ops,
            design=design, source=self.text, source_sha256=digest, origin=self.origin,
            units=units, time_unit=time_unit, physical_dynamics_text=phys_text,
            equilibrium=() if self.eq_exact is None else tuple(
                (v, float(sp.N(self.eq_exact[v], 30)) + 0.0) for v in variables),
        )

    # ------------------------------------------------------------------ [equilibrium]
    def equilibrium(self, variables, pvals, pexprs, symmap) -> dict[str, str] | None:
        """``[equilibrium]``: one value or expression per state and input (the parameters
        and the other entries may appear, without a cycle; a value may carry its unit).
        Sets ``eq_exact`` and returns the offsets of the shift (variable -> the text of its
        equilibrium over the parameters; variables at 0 are left out), or None."""
        raw = self.d.get("equilibrium")
        if raw is None:
            return None
        if not isinstance(raw, dict):
            raise SpecError("must be a table of variable = value", field="equilibrium",
                            hint='e.g. [equilibrium] h = 12.4, v = "a*sqrt(2*g*h)/kp"')
        for key in raw:
            if key not in symmap:
                raise SpecError(f"{key!r} is not a state or input", field=f"equilibrium.{key}",
                                hint=did_you_mean(key, variables, known="States and inputs"))
        entries = {}
        for v in variables:
            field = f"equilibrium.{v}"
            if v not in raw:
                raise SpecError("missing: [equilibrium] names the operating point of every "
                                "state and input", field=field)
            if isinstance(raw[v], (dict, list, bool)):
                raise SpecError("must be a number or an expression string", field=field)
            val, factor = _eq.split_unit(raw[v], v, self.unit_of.get(v, ""), field)
            e = _expr.parse(val, {**pvals, **symmap}, field=field)
            deps = [w for w in variables if symmap[w] in e.free_symbols]
            entries[v] = (val, factor, deps)
        texts: dict[str, str] = {}

        def resolve(v, chain):
            if v in texts:
                return
            if v in chain:
                raise SpecError("refers to itself: " + " -> ".join(chain[chain.index(v):] + [v]),
                                field=f"equilibrium.{chain[0]}")
            val, factor, deps = entries[v]
            for w in deps:
                resolve(w, chain + [v])
            t = _eq.substitute(val, {w: f"({texts[w]})" for w in deps}, keep=False)
            texts[v] = t if factor == 1 else f"({t})*pi/180"

        self.eq_exact = {}
        for v in variables:
            resolve(v, [])
            field = f"equilibrium.{v}"
            self.number(texts[v], field, pvals)          # a finite real constant
            self.eq_exact[v] = self.exact(texts[v], field)
        return {v: f"({texts[v]})" for v in variables if self.eq_exact[v] != 0}

    def equilibrium_holds(self, states, phys_text, symmap) -> None:
        """f(x_eq, u_eq) = 0: proved by an arb enclosure, then exactly (see
        :func:`ismpc_gen.equilibrium.check_zero`)."""
        at = {symmap[v]: e for v, e in self.eq_exact.items()}
        values = [_expr.parse(_eq.rational_text(t), {**self.pexact, **symmap},
                              field=f"dynamics.{s}").xreplace(at)
                  for s, t in zip(states, phys_text)]
        _eq.check_zero(values, states)

    def origin_inside(self, variables, lo, hi, pexprs, dyn_text, states, inputs) -> None:
        """The box holds 0 (the equilibrium, with [equilibrium]) in its interior; without
        [equilibrium] the error names an equilibrium inside the box and the table to add."""
        for k, v in enumerate(variables):
            if lo[k] < 0 < hi[k]:
                continue
            field = f"region.{v}"
            if self.eq_exact is not None:
                eq = float(sp.N(self.eq_exact[v], 30))
                raise SpecError(f"[{lo[k] + eq:.6g}, {hi[k] + eq:.6g}] does not contain the "
                                f"equilibrium {v} = {eq:.6g} in its interior", field=field,
                                hint="The operating point must lie inside X x U")
            hint = _eq.suggest(dyn_text, pexprs, states, inputs, lo, hi, dict(self.unit_of))
            raise SpecError(f"[{lo[k]:.6g}, {hi[k]:.6g}] does not contain 0 in its interior",
                            field=field, hint="The origin must lie inside X x U"
                            + (f". {hint}" if hint else ""))

    def units(self, names) -> tuple[tuple[tuple[str, str], ...], str]:
        """Optional ``[units]``: a unit string per state or input (header comments, report
        tables, plot axes, values that carry it; angles are shown in degrees only for
        variables in ``rad``), and ``time`` (the unit of t, unless a variable is named so).
        Returns ``(units in xbar order, time unit or "")``."""
        raw = self.d.get("units")
        if raw is None:
            return (), ""
        if not isinstance(raw, dict):
            raise SpecError("must be a table of variable = \"unit\"", field="units",
                            hint='e.g. [units] x1 = "rad", u = "N m"')
        time_unit = ""
        if isinstance(raw.get(TIME_KEY), str) and TIME_KEY not in names:
            raw = dict(raw)
            time_unit = raw.pop(TIME_KEY)
            if not _UNIT.fullmatch(time_unit):
                raise SpecError(f"{time_unit!r} is not a unit string (1-16 characters of "
                                "letters, digits, spaces and . / ^ ( ) % + -)",
                                field=f"units.{TIME_KEY}")
        for key, unit in raw.items():
            if key not in names:
                close = difflib.get_close_matches(str(key), names, n=1)
                raise SpecError(f"unknown variable {key!r}", field=f"units.{key}",
                                hint=(f"Did you mean {close[0]!r}? " if close else "")
                                + f"Known: {', '.join(names)}, and time (the unit of t)")
            if not isinstance(unit, str) or not _UNIT.fullmatch(unit):
                raise SpecError(f"{unit!r} is not a unit string (1-16 characters of letters, "
                                "digits, spaces and . / ^ ( ) % + -)", field=f"units.{key}")
        return tuple((n, raw[n]) for n in names if n in raw), time_unit

    def system_name(self) -> str:
        """``name``: a lowercase identifier, not a keyword (it becomes the code's prefix)."""
        name = self.d.get("name")
        if name is None:
            raise SpecError("missing", field="name")
        if not isinstance(name, str) or not re.fullmatch(r"[a-z][a-z0-9_]{0,31}", name):
            raise SpecError(f"{name!r} must be a lowercase identifier ([a-z][a-z0-9_]*, at most "
                            "32 characters): it becomes the C/Python prefix", field="name")
        if name in RESERVED_WORDS:
            raise SpecError(f"{name!r} is a {registry.languages()} keyword", field="name")
        return name

    @staticmethod
    def distinct_names(name: str, states, inputs) -> dict[str, str]:
        """State and input names are distinct, also as upper-case C macros. Returns name ->
        the key that declared it."""
        seen: dict[str, str] = {}
        upper: dict[str, str] = {}
        for field, names in (("states", states), ("inputs", inputs)):
            for k, nm in enumerate(names):
                if nm in seen:
                    raise SpecError(f"duplicate name {nm!r} (also in {seen[nm]})",
                                    field=f"{field}[{k}]")
                if nm.upper() in upper:
                    raise SpecError(f"{nm!r} and {upper[nm.upper()]!r} give the same generated "
                                    f"C macro {name.upper()}_ISMPC_IDX_{nm.upper()}",
                                    field=f"{field}[{k}]")
                seen[nm] = field
                upper[nm.upper()] = nm
        return seen

    def parameters(self, seen: dict[str, str]):
        """``[parameters]`` in order, each may use earlier ones: (SymPy values, expression
        texts, float values). ``seen`` gains the parameter names."""
        params = self.table("parameters", required=False)
        pvals: dict[str, sp.Expr] = {}
        pexprs: list[tuple[str, str]] = []
        pfloats: list[tuple[str, float]] = []
        for pname, pval in params.items():
            field = f"parameters.{pname}"
            self.check_name(pname, field)
            if pname in seen:
                raise SpecError(f"duplicate name {pname!r} (also in {seen[pname]})", field=field)
            if isinstance(pval, (dict, list)):
                raise SpecError("must be a number or an expression string", field=field)
            e = _expr.parse(pval, pvals, field=field)
            v = self.number(pval, field, pvals)
            seen[pname] = "parameters"
            pvals[pname] = e
            pexprs.append((pname, pval if isinstance(pval, str) else repr(pval)))
            pfloats.append((pname, v))
        return pvals, pexprs, pfloats

    def dynamics(self, states, names: dict) -> tuple[list, list[str]]:
        """``[dynamics]``: one expression per state (SymPy, and the text as written)."""
        dyn = self.table("dynamics")
        for key in dyn:
            if key not in states:
                raise SpecError(f"{key!r} is not a state", field=f"dynamics.{key}",
                                hint="There must be one entry per state. "
                                + did_you_mean(key, states, known="States"))
        dynamics, dyn_text = [], []
        for s in states:
            field = f"dynamics.{s}"
            if s not in dyn:
                raise SpecError("missing (one expression per state)", field=field)
            val = dyn[s]
            if isinstance(val, (dict, list)):
                raise SpecError("must be an expression string", field=field)
            dynamics.append(_expr.parse(val, names, field=field))
            dyn_text.append(val if isinstance(val, str) else repr(val))
        return dynamics, dyn_text

    def region(self, variables, symmap, pvals) -> tuple[list[float], list[float]]:
        """``[region]``: a bound [lower, upper] per state and input (in deviations from
        [equilibrium] when the spec has one; :meth:`origin_inside` checks they hold 0)."""
        reg = self.table("region")
        for key in reg:
            if key not in symmap:
                raise SpecError(f"{key!r} is not a state or input", field=f"region.{key}",
                                hint=did_you_mean(key, variables, known="States and inputs"))
        lower, upper = [], []
        for v in variables:
            field = f"region.{v}"
            if v not in reg:
                raise SpecError("missing bound [lower, upper]", field=field)
            b = reg[v]
            if not isinstance(b, list) or len(b) != 2:
                raise SpecError(f"must be [lower, upper], got {b!r}", field=field)
            lo = self.quantity(b[0], v, field + "[0]", pvals)
            hi = self.quantity(b[1], v, field + "[1]", pvals)
            if not lo < hi:
                raise SpecError(f"lower {lo:.6g} >= upper {hi:.6g}", field=field)
            lower.append(lo)
            upper.append(hi)
        return lower, upper

    def name_list(self, key: str) -> tuple[str, ...]:
        v = self.d.get(key)
        if v is None:
            raise SpecError("missing", field=key)
        if not isinstance(v, list) or not v:
            raise SpecError("must be a non-empty list of names", field=key)
        if len(v) > 32:
            raise SpecError("at most 32 names", field=key)
        return tuple(self.check_name(nm, f"{key}[{k}]") for k, nm in enumerate(v))

    # ------------------------------------------------------------------ partition
    def partition(self, variables, symmap, pvals, lo, hi):
        """``[partition]``: (theta, breakpoints, operating points), from ``slabs = N`` (uniform)
        or from explicit breakpoints and operating points."""
        part = self.table("partition")
        extra = sorted(set(part) - PARTITION_KEYS)
        if extra:
            raise SpecError(f"unknown key {extra[0]!r}", field="partition",
                            hint=did_you_mean(extra[0], PARTITION_KEYS, known="Known keys"))
        theta = self.theta(part, variables, symmap, pvals)
        self.theta_values = tuple(float(t) for t in theta)
        smin = float(np.sum(np.where(theta > 0, theta * lo, theta * hi)))
        smax = float(np.sum(np.where(theta > 0, theta * hi, theta * lo)))
        tol = 1e-9 * max(1.0, abs(smin), abs(smax))

        has_bp = "breakpoints" in part or "operating_points" in part
        if "slabs" in part and has_bp:
            raise SpecError("give either slabs or breakpoints/operating_points, not both",
                            field="partition.slabs")
        if "slabs" in part:
            bps, ops = _uniform_slabs(part["slabs"], theta, smin, smax, tol, lo, hi)
        else:
            bps = self.breakpoints(part, pvals, smin, smax, tol)
            ops = self.operating_points(part, variables, symmap, pvals, theta, bps, lo, hi, tol)
        return (tuple(map(float, theta)), tuple(map(float, bps)),
                tuple(tuple(map(float, o)) for o in ops))

    def theta(self, part: dict, variables, symmap, pvals) -> np.ndarray:
        """``partition.theta``: the coefficients over xbar, not all zero."""
        th = part.get("theta")
        if not isinstance(th, dict) or not th:
            raise SpecError("must be a table of coefficients, e.g. { x1 = 1 }",
                            field="partition.theta")
        theta = np.zeros(len(variables))
        for key, val in th.items():
            if key not in symmap:
                raise SpecError(f"{key!r} is not a state or input", field=f"partition.theta.{key}",
                                hint=did_you_mean(key, variables, known="States and inputs"))
            theta[variables.index(key)] = self.number(val, f"partition.theta.{key}", pvals)
        if not np.any(theta != 0):
            raise SpecError("theta is all zero", field="partition.theta")
        return theta

    def breakpoints(self, part: dict, pvals, smin: float, smax: float,
                    tol: float) -> np.ndarray:
        """``partition.breakpoints``: increasing, covering [smin, smax], none at the origin."""
        raw_bp = part.get("breakpoints")
        if not isinstance(raw_bp, list) or len(raw_bp) < 2:
            raise SpecError("must be a list of at least 2 numbers (or give slabs = N)",
                            field="partition.breakpoints")
        bps = np.array([self.quantity(v, None, f"partition.breakpoints[{k}]", pvals)
                        for k, v in enumerate(raw_bp)])
        if self.eq_exact is not None:      # physical theta^T xbar: shift by theta^T xbar_eq
            sig = sum((sp.Rational(float(t)) * self.eq_exact[v]
                       for t, v in zip(self.theta_values, self.eq_exact)), sp.Integer(0))
            bps = np.array([float(sp.N(self.exact(v, "partition.breakpoints") - sig, 30))
                            for v in raw_bp])
        for k in range(1, len(bps)):
            if not bps[k] > bps[k - 1]:
                raise SpecError(f"not strictly increasing: {bps[k]:.6g} after {bps[k - 1]:.6g}",
                                field=f"partition.breakpoints[{k}]")
        if bps[0] > smin + tol or bps[-1] < smax - tol:
            raise SpecError(f"[{bps[0]:.6g}, {bps[-1]:.6g}] does not cover theta^T xbar over the "
                            f"box, which ranges over [{smin:.6g}, {smax:.6g}]",
                            field="partition.breakpoints")
        for k in range(1, len(bps) - 1):
            if abs(bps[k]) <= tol:
                raise SpecError("the origin lies on a slab boundary",
                                field=f"partition.breakpoints[{k}]",
                                hint="Move the breakpoint so one slab holds the origin inside")
        return bps

    def operating_points(self, part: dict, variables, symmap, pvals, theta, bps, lo, hi,
                         tol: float) -> list[np.ndarray]:
        """``partition.operating_points``: one point per slab, in the box and in its slab (the
        origin for the slab that holds it)."""
        L = len(bps) - 1
        raw_op = part.get("operating_points")
        if not isinstance(raw_op, list):
            raise SpecError(f"must be a list with one table per slab ({L})",
                            field="partition.operating_points")
        if len(raw_op) != L:
            raise SpecError(f"has {len(raw_op)} entries for {L} slabs",
                            field="partition.operating_points")
        ops = []
        for k, op in enumerate(raw_op):
            field = f"partition.operating_points[{k}]"
            if not isinstance(op, dict):
                raise SpecError("must be a table such as { x1 = 0.5 }", field=field)
            pt = np.zeros(len(variables))
            for key, val in op.items():
                if key not in symmap:
                    raise SpecError(f"{key!r} is not a state or input", field=f"{field}.{key}",
                                    hint=did_you_mean(key, variables,
                                                      known="States and inputs"))
                pt[variables.index(key)] = self.quantity(val, key, f"{field}.{key}", pvals)
            _check_operating_point(pt, k, field, variables, theta, bps, lo, hi, tol)
            ops.append(pt)
        return ops

    # ------------------------------------------------------------------ design
    def design_options(self) -> DesignOptions:
        des = self.table("design", required=False)
        extra = sorted(set(des) - DESIGN_KEYS)
        if extra:
            raise SpecError(f"unknown key {extra[0]!r}", field="design",
                            hint=did_you_mean(extra[0], DESIGN_KEYS, known="Known keys"))
        kw: dict = {}
        for key in sorted(_DESIGN_NUMBERS & set(des)):
            v = des[key]
            if not _is_number(v) or not math.isfinite(v):
                raise SpecError(f"must be a finite number, got {v!r}", field=f"design.{key}")
            check = _opt.BY_NAME[key].check
            if check == "positive" and not v > 0:
                raise SpecError(f"must be positive, got {v!r}", field=f"design.{key}")
            if check == "nonnegative" and v < 0:
                raise SpecError(f"must be >= 0, got {v!r}", field=f"design.{key}")
            if check == "unit" and not 0 < v <= 1:
                raise SpecError(f"must be in (0, 1], got {v!r}", field=f"design.{key}")
            kw[key] = float(v)
        if "bounds" in des:
            b = des["bounds"]
            if isinstance(b, str):
                if b not in _opt.BOUNDS_WORDS:
                    words = ", ".join(f'"{w}"' for w in _opt.BOUNDS_WORDS)
                    raise SpecError(f"must be {words} or a table "
                                    f"{{ eps_f0, eps_f, eps_g }}, got {b!r}", field="design.bounds")
                kw["bounds"] = b
            elif isinstance(b, dict):
                keys = ("eps_f0", "eps_f", "eps_g")
                for key in b:
                    if key not in keys:
                        raise SpecError(f"unknown key {key!r} (expected eps_f0, eps_f, eps_g)",
                                        field="design.bounds",
                                        hint=did_you_mean(key, keys, known="Known keys"))
                vals = []
                for key in keys:
                    if key not in b:
                        raise SpecError("missing", field=f"design.bounds.{key}")
                    v = b[key]
                    if not _is_number(v) or not math.isfinite(v) or v < 0:
                        raise SpecError(f"must be a finite number >= 0, got {v!r}",
                                        field=f"design.bounds.{key}")
                    vals.append(float(v))
                kw["bounds"] = _opt.EXPLICIT
                kw["eps"] = tuple(vals)
            else:
                raise SpecError("must be a string or a table", field="design.bounds")
        for key, allowed in sorted(_DESIGN_CHOICES.items()):
            if key in des:
                if des[key] not in allowed:
                    choices = " or ".join(f'"{a}"' for a in allowed)
                    raise SpecError(f"must be {choices}, got {des[key]!r}", field=f"design.{key}")
                kw[key] = des[key]
        for key in _opt.names("bool"):
            if key in des:
                if not isinstance(des[key], bool):
                    raise SpecError("must be true or false", field=f"design.{key}")
                kw[key] = des[key]
        for key in _opt.names("count"):
            if key in des:
                r = des[key]
                if not isinstance(r, int) or isinstance(r, bool) or not 0 <= r <= _opt.MAX_COUNT:
                    raise SpecError(f"must be a whole number from 0 to {_opt.MAX_COUNT}, "
                                    f"got {r!r}",
                                    field=f"design.{key}")
                kw[key] = r
        if "offsets" in des:
            kw["offsets"] = des["offsets"]
        if "region_objective" in des:
            ro = des["region_objective"]
            names = list(self.d.get("states") or []) + list(self.d.get("inputs") or [])
            if ro not in names:
                raise SpecError(f"must name a state or input, got {ro!r}",
                                field="design.region_objective",
                                hint="Valid names: " + ", ".join(map(str, names)))
            kw["region_objective"] = ro
        kw["given"] = tuple(sorted(des))
        return DesignOptions(**kw)

    def offsets(self, raw, n_slabs: int, m: int, bps):
        field = "design.offsets"
        if not isinstance(raw, list):
            raise SpecError("must be a list with one entry per slab", field=field)
        if len(raw) != n_slabs:
            raise SpecError(f"has {len(raw)} entries for {n_slabs} slabs", field=field)
        out = []
        for k, v in enumerate(raw):
            f = f"{field}[{k}]"
            if m == 1 and _is_number(v):
                vec = [v]
            elif isinstance(v, list):
                vec = v
            else:
                raise SpecError(f"must be a list of {m} numbers (one per input)", field=f)
            if len(vec) != m:
                raise SpecError(f"has {len(vec)} values for {m} inputs", field=f)
            for x in vec:
                if not _is_number(x) or not math.isfinite(x):
                    raise SpecError(f"{x!r} is not a finite number", field=f)
            if bps[k] < 0 < bps[k + 1] and any(x != 0 for x in vec):
                raise SpecError("the origin slab's offset must be 0 (D_0 = 0)", field=f)
            out.append(tuple(float(x) for x in vec))
        return tuple(out)


def _uniform_slabs(L, theta, smin: float, smax: float, tol: float, lo, hi):
    """``partition.slabs = L``: L equal slabs over [smin, smax] (exactly antisymmetric on a
    symmetric box) and their operating points."""
    if not isinstance(L, int) or isinstance(L, bool) or not 1 <= L <= 1000:
        raise SpecError(f"must be a whole number from 1 to 1000, got {L!r}",
                        field="partition.slabs")
    ks = np.arange(L + 1, dtype=float)
    if abs(smin + smax) <= tol:     # symmetric box: exactly antisymmetric breakpoints
        bps = smax * ((2.0 * ks - L) / L)
    else:
        bps = smin + (smax - smin) * (ks / L)
    bps[0], bps[-1] = smin, smax
    if np.any(np.abs(bps[1:-1]) <= tol):
        raise SpecError(f"with {L} uniform slabs the origin lies on a slab boundary",
                        field="partition.slabs", hint="Consider an odd number of slabs")
    # operating point: the point of the slab's centre plane closest to the origin in the
    # norm scaled by the box half-widths (on the theta axis when theta is one coordinate)
    w = theta * (0.5 * (hi - lo)) ** 2
    tt = float(theta @ w)
    ops = []
    for k in range(L):
        a, b = bps[k], bps[k + 1]
        if a < 0 < b:
            ops.append(np.zeros(len(theta)))
        else:
            op = w * (0.5 * (a + b)) / tt
            if np.any(op < lo - tol) or np.any(op > hi + tol):
                raise SpecError(f"the centre of slab {k} lies outside the box",
                                field="partition.slabs",
                                hint="Give breakpoints and operating_points explicitly")
            ops.append(op)
    return bps, ops


def _check_operating_point(pt, k: int, field: str, variables, theta, bps, lo, hi,
                           tol: float) -> None:
    """Slab k's operating point lies in the box and in its slab; the origin slab's is 0."""
    for j, v in enumerate(variables):
        if not lo[j] - tol <= pt[j] <= hi[j] + tol:
            raise SpecError(f"{v} = {pt[j]:.6g} lies outside the box "
                            f"[{lo[j]:.6g}, {hi[j]:.6g}]", field=field)
    sig = float(theta @ pt)
    a, b = bps[k], bps[k + 1]
    if not a - tol <= sig <= b + tol:
        if np.count_nonzero(theta) == 1:
            j = int(np.flatnonzero(theta)[0])
            what = f"{variables[j]} = {pt[j]:.4g}"
            lo_s, hi_s = sorted((a / theta[j], b / theta[j]))
            raise SpecError(f"{what} lies outside its slab [{lo_s:.4g}, {hi_s:.4g}]",
                            field=field)
        raise SpecError(f"theta^T xbar = {sig:.4g} lies outside its slab "
                        f"[{a:.4g}, {b:.4g}]", field=field)
    if a < 0 < b and np.any(pt != 0):
        raise SpecError("the slab that holds the origin must have the origin as its "
                        "operating point (C_0 = 0)", field=field)


# ============================================================================ model checks

def _conditions(e: sp.Expr):
    """(what, expression that must stay away from 0 / stay positive, kind) for every singular
    point of ``e``: denominators, log/sqrt/fractional-power arguments, tan poles, asin/acos."""
    out = []
    for node in sp.preorder_traversal(e):
        if node.is_Pow:
            base, p = node.args
            if not base.free_symbols:
                continue
            if p.is_Number and p < 0 and p.is_Integer:
                out.append(("denominator", base, "nonzero"))
            elif p.is_Number and not p.is_Integer:
                out.append((f"base of the power {sp.sstr(node)}", base, "positive"))
            elif not p.is_Number:
                out.append((f"base of the power {sp.sstr(node)}", base, "positive"))
        elif node.func == sp.log and node.args[0].free_symbols:
            out.append(("argument of log", node.args[0], "positive"))
        elif node.func == sp.tan and node.args[0].free_symbols:
            out.append(("cos of the argument of tan", sp.cos(node.args[0]), "nonzero"))
        elif node.func in (sp.asin, sp.acos) and node.args[0].free_symbols:
            out.append((f"1 - ({node.args[0]})^2 in {node.func.__name__}",
                        1 - node.args[0] ** 2, "positive"))
    return out


def _prove(cond: sp.Expr, kind: str, symbols, lo, hi, max_boxes: int = 4000) -> tuple[bool, str]:
    """Prove ``cond`` nonzero (or positive) on the box by interval bisection."""
    import flint

    used = [k for k, s in enumerate(symbols) if s in cond.free_symbols]
    boxes = [(lo.copy(), hi.copy())]
    count = 0
    while boxes:
        a, b = boxes.pop()
        count += 1
        if count > max_boxes:
            return False, "could not be proved"
        env = {symbols[k]: flint.arb(0.5 * (float(a[k]) + float(b[k])),
                                     0.5 * (float(b[k]) - float(a[k])))
               for k in range(len(symbols))}
        try:
            enc = iv_eval(cond, env)
            ok = bool(enc > 0) if kind == "positive" else bool(enc > 0 or enc < 0)
        except (ValueError, ZeroDivisionError, TypeError):
            ok = False
        if ok:
            continue
        mid = 0.5 * (a + b)
        bad = _witness(cond, kind, symbols, used, a, b)
        if bad is not None:
            where = ", ".join(f"{symbols[k]}={bad[0][k]:.4g}" for k in used)
            return False, (f"vanishes at {where}" if kind == "nonzero"
                           else f"is {bad[1]:.3g} <= 0 at {where}")
        widths = [(b[k] - a[k], k) for k in used]
        if not widths or max(widths)[0] < 1e-9:
            return False, "could not be proved"
        _, k = max(widths)
        a2, b1 = a.copy(), b.copy()
        b1[k] = a2[k] = mid[k]
        boxes.append((a, b1))
        boxes.append((a2, b))
    return True, ""


def _witness(cond, kind, symbols, used, a, b):
    """A point of the box [a, b] where ``cond`` is zero (sign change, then bisection) or not
    positive; None when the corners and the centre show none."""
    fn = sp.lambdify(symbols, cond, modules="math")
    pts = [0.5 * (a + b)]
    for mask in range(2 ** min(len(used), 6)):
        p = 0.5 * (a + b)
        for j, k in enumerate(used[:6]):
            p[k] = b[k] if mask >> j & 1 else a[k]
        pts.append(p)
    vals = []
    for p in pts:
        try:
            vals.append(float(fn(*p)))
        except (ValueError, ZeroDivisionError, OverflowError):
            vals.append(float("nan"))
    for p, v in zip(pts, vals):
        if v == 0 or (kind == "positive" and v <= 0):
            return p, v
    if kind == "nonzero":
        pos = [p for p, v in zip(pts, vals) if v > 0]
        neg = [p for p, v in zip(pts, vals) if v < 0]
        if pos and neg:
            lo_p, hi_p = neg[0], pos[0]
            for _ in range(60):
                mid = 0.5 * (lo_p + hi_p)
                v = float(fn(*mid))
                if v == 0:
                    break
                lo_p, hi_p = (mid, hi_p) if v < 0 else (lo_p, mid)
            return 0.5 * (lo_p + hi_p), 0.0
    return None


def _check_dynamics(dynamics, symbols, lo, hi, states, hint=None) -> None:
    """f is C1 on the box (no non-smooth node, no singular point: proved by interval
    bisection) and f(0, 0) = 0; ``hint()`` (when given) names an equilibrium for the error
    of f(0, 0) != 0. With [equilibrium] (``hint`` None) f(0, 0) = 0 was proved exactly."""
    for s, e in zip(states, dynamics):
        field = f"dynamics.{s}"
        for atom in e.atoms(sp.Number):
            if abs(complex(atom)) > _expr.MAX_MAGNITUDE:
                raise SpecError(f"the coefficient {sp.sstr(atom)[:40]} is too large for double "
                                "precision", field=field)
        for node in sp.preorder_traversal(e):
            if isinstance(node, (sp.Abs, sp.sign, sp.Max, sp.Min, sp.Piecewise, sp.Heaviside)):
                raise SpecError(f"{node.func.__name__} is not smooth (f must be C1 on the box)",
                                field=field)
        for what, cond, kind in _conditions(e):
            ok, why = _prove(cond, kind, symbols, lo, hi)
            if not ok:
                raise SpecError(f"the {what} {sp.sstr(cond)} {why} on the box"
                                if why != "could not be proved" else
                                f"the {what} {sp.sstr(cond)} cannot be proved "
                                f"{'positive' if kind == 'positive' else 'nonzero'} on the box",
                                field=field,
                                hint="f must be C1 on X x U; consider a smaller region")
    if hint is None:
        return
    origin = {sym: 0 for sym in symbols}
    for s, e in zip(states, dynamics):
        try:
            v = complex(e.subs(origin).evalf())
        except (TypeError, ZeroDivisionError):
            raise SpecError("cannot be evaluated at the origin", field=f"dynamics.{s}") from None
        if abs(v) > 1e-12:
            raise SpecError(f"f(0,0) = {v.real:.6g}, not 0: the origin must be an equilibrium",
                            field=f"dynamics.{s}", hint=hint() or None)


# ============================================================================ helpers for stages

def parse_dynamics(states, inputs, parameters, dynamics):
    """Rebuild the model from text (as stored in design.json).

    Parameters
    ----------
    states, inputs : sequence of str
    parameters : sequence of (name, expression text)
    dynamics : sequence of expression text, one per state

    Returns
    -------
    (symbols, exprs) : the xbar symbols and one SymPy expression per state.
    """
    symbols = tuple(sp.Symbol(s, real=True) for s in tuple(states) + tuple(inputs))
    pvals: dict[str, sp.Expr] = {}
    for name, text in parameters:
        pvals[name] = _expr.parse(text, pvals, field=f"parameters.{name}")
    names = {**pvals, **dict(zip(tuple(states) + tuple(inputs), symbols))}
    exprs = tuple(_expr.parse(t, names, field=f"dynamics.{s}") for s, t in zip(states, dynamics))
    return symbols, exprs


def _plain_option(v):
    """A Python option value as TOML would give it: tuples and arrays as lists, numpy scalars
    as Python numbers."""
    if isinstance(v, (tuple, list, np.ndarray)):
        return [_plain_option(x) for x in v]
    if isinstance(v, dict):
        return {str(k): _plain_option(x) for k, x in v.items()}
    if isinstance(v, np.generic):
        return v.item()
    return v


def with_options(spec: Spec, options) -> Spec:
    """A copy of ``spec`` with ``[design]`` keys overridden, validated like the spec's own.

    Parameters
    ----------
    spec
        A validated spec (its ``source`` is re-read).
    options
        Mapping ``name -> value`` of :data:`ismpc_gen.options.OPTIONS` spec keys.

    Raises
    ------
    SpecError
        An unknown option (with the closest names) or an invalid value, naming
        ``design.<name>``.

    Notes
    -----
    ``source_sha256`` stays the hash of the spec text: the overrides are recorded in the
    design's ``provenance.options`` (as for ``design --refine``).
    """
    if not options:
        return spec
    for key in options:
        if key not in DESIGN_KEYS:
            raise SpecError(f"unknown option {key!r}", field=f"design.{key}",
                            hint=did_you_mean(key, DESIGN_KEYS, known="Options"))
    data = tomllib.loads(spec.source)
    table = data.get("design")
    data["design"] = {**(table if isinstance(table, dict) else {}),
                      **{k: _plain_option(v) for k, v in options.items()}}
    return Validator(data, spec.source, spec.origin).run()


def with_partition(spec: Spec, breakpoints, operating_points) -> Spec:
    """A copy of ``spec`` with another partition along the same theta (Algorithm 2, step 4).

    Offsets fixed in the spec no longer match the slabs and are dropped.
    """
    bps = tuple(float(b) for b in breakpoints)
    ops = tuple(tuple(float(v) for v in op) for op in operating_points)
    if len(ops) != len(bps) - 1 or any(b <= a for a, b in zip(bps, bps[1:])):
        raise SpecError("breakpoints must increase and match the operating points",
                        field="partition")
    return replace(spec, breakpoints=bps, operating_points=ops,
                   design=replace(spec.design, offsets=None))


