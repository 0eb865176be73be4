"""Load and validate a TOML spec (or a built-in example name) into a frozen :class:`Spec`.

Validation happens here, before any numeric work; every failure is a one-line
:class:`~ismpc_gen.errors.SpecError` that names its field.
"""

from __future__ import annotations

from dataclasses import dataclass

import sympy as sp


@dataclass(frozen=True)
class DesignOptions:
    """The ``[design]`` table. Synthesis-specific knobs have documented defaults."""

    gamma: float = 1.0
    delta: float = 0.02
    sample_time: float = 0.001
    bounds: str = "certified"                       # "certified" | "sampled" | "explicit"
    eps: tuple[float, float, float] | None = None    # (eps_f0, eps_f, eps_g) when explicit
    offsets: tuple[tuple[float, ...], ...] | None = None   # per slab, length m each
    eps_split: str = "tradeoff"                     # "tradeoff" | "paper" (half/half, eq. norm11)
    per_slab_eps: bool = False                      # extension: Theorem 2 with per-slab eps
    gain_bound: float | None = None                 # bound on ||K_i|| in scaled coordinates
    decay_rate: float = 0.0                         # Lemma 1 decay rate (scaled time units)
    margin: float = 1e-6                            # strict LMIs as <= -margin * I
    input_speed: float | None = None                # minimum input-loop speed (Lemma 1 -> Thm 2)
    refine_limit: int = 0                           # Algorithm 2 step 4: max refinements
    invariant_set: bool = True                      # certified set of initial states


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

    @property
    def variables(self) -> tuple[str, ...]:
        return self.states + self.inputs


def load_spec(source: str) -> Spec:
    """Load a spec from a TOML path or a built-in example name (``pendulum``, ``chua``)."""
    raise NotImplementedError
