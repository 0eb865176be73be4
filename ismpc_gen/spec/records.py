"""The records of a validated spec: :class:`Spec` and its ``[design]`` table,
:class:`DesignOptions` (defaults from :data:`ismpc_gen.options.OPTIONS`)."""

from __future__ import annotations

from dataclasses import dataclass

import sympy as sp

from .. import options as _opt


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
    #: [[partition.directions]]: the added directions of a partition into cells, as
    #: ``(xbar index, breakpoints)`` in index order; () for the paper's slabs along theta
    directions: tuple[tuple[int, tuple[float, ...]], ...] = ()

    @property
    def variables(self) -> tuple[str, ...]:
        return self.states + self.inputs
