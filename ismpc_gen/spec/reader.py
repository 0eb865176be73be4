"""The TOML reader: a spec from a file or a built-in example name, or from its text; the
copies of a spec with other ``[design]`` options or another partition, and the model rebuilt
from the text a design.json stores."""

from __future__ import annotations

from dataclasses import replace
from pathlib import Path

import numpy as np
import sympy as sp

try:
    import tomllib
except ModuleNotFoundError:  # pragma: no cover - Python 3.10
    import tomli as tomllib  # type: ignore[no-redef]

from .. import expr as _expr
from ..errors import SpecError, did_you_mean
from .keys import DESIGN_KEYS, EXAMPLES, example_path
from .records import Spec
from .validator import Validator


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
