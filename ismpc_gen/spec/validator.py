"""The validator of a parsed spec, section by section, into a :class:`~ismpc_gen.spec.Spec`:
the names, ``[parameters]``, ``[units]``, ``[equilibrium]``, ``[dynamics]`` and ``[region]``
here; ``[partition]`` and ``[design]`` in its mixins (:mod:`ismpc_gen.spec.partition`,
:mod:`ismpc_gen.spec.design_table`)."""

from __future__ import annotations

import difflib
import hashlib
import math
import re
from dataclasses import replace

import numpy as np
import sympy as sp

from .. import equilibrium as _eq
from .. import expr as _expr
from ..backends import registry
from ..errors import SpecError, did_you_mean
from .design_table import _DesignSection
from .dynamics_check import _check_dynamics
from .keys import _SECTION_HINTS, _UNIT, GENERATED_NAMES, RESERVED_WORDS, TIME_KEY, TOP_KEYS
from .partition import _PartitionSection
from .records import Spec


class Validator(_PartitionSection, _DesignSection):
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
        theta, bps, ops, added = self.partition(variables, symmap, pvals, lo_a, hi_a)
        n_slabs = (len(bps) - 1) * math.prod(len(b) - 1 for _, b in added)
        if design.offsets is not None:
            design = replace(design, offsets=self.offsets(design.offsets, n_slabs, len(inputs),
                                                          bps, added))
        digest = hashlib.sha256(self.text.encode("utf-8")).hexdigest()
        return Spec(
            name=name, states=states, inputs=inputs, parameters=tuple(pfloats),
            parameter_exprs=tuple(pexprs), dynamics=tuple(dynamics),
            dynamics_text=tuple(dyn_text), symbols=symbols, lower=tuple(lower),
            upper=tuple(upper), theta=theta, breakpoints=bps, operating_points=ops,
            directions=added, design=design, source=self.text, source_sha256=digest,
            origin=self.origin,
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
