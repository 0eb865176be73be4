"""The ``[design]`` options in one table: default, allowed values, meaning, paper or extension.

Every stage reads options from here: :mod:`ismpc_gen.spec` (validation and the defaults of
:class:`~ismpc_gen.spec.DesignOptions`), :mod:`ismpc_gen.synthesis` (the option names it
checks), :mod:`ismpc_gen.cli` (choices and help text) and :mod:`ismpc_gen.certify` (the bounds
modes). This module imports nothing of the package, so any stage may use it.

``kind`` says how a spec value is validated:

- ``"number"``: a finite number, further restricted by ``check`` (``"positive"``,
  ``"nonnegative"`` or ``"unit"``, i.e. in (0, 1]);
- ``"choice"``: one of ``choices``;
- ``"bool"``: true or false;
- ``"count"``: a whole number from 0 to :data:`MAX_COUNT`;
- ``"bounds"``: one of :data:`BOUNDS_WORDS` or a table ``{ eps_f0, eps_f, eps_g }`` (mode
  ``"explicit"``, which also sets ``eps``);
- ``"offsets"``, ``"variable"``: checked against the plant (per-slab offsets; a state or
  input name);
- ``"derived"``: not a spec key (``eps`` comes from ``bounds``; ``given`` lists the keys the
  spec set).

The bounds-stage module (:mod:`ismpc_gen.bounds`) still spells its own mode and split names; they
are the ``choices`` of ``bounds`` and ``eps_split`` here.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

PAPER = "paper"                  # origin: a feature of the paper
EXTENSION = "extension"          # origin: this tool's extension
MAX_COUNT = 10

# Named values of the choice options (each is also in its option's ``choices`` below).
CERTIFIED, SAMPLED, EXPLICIT = "certified", "sampled", "explicit"      # bounds modes
PAPER_FORM, EXACT_FORM = "paper", "exact"                              # sliding_form
REGION_GIVEN, REGION_SEARCH, REGION_FALLBACK = "given", "search", "fallback"   # region
SPLIT_SEARCH, SPLIT_TRADEOFF, SPLIT_PAPER = "search", "tradeoff", "paper"   # eps_split
ROWS_AUTO, ROWS_ALL = "auto", "all"                                    # uncertain_rows
COUPLING_AUTO, COUPLING_NONE = "auto", "none"                          # coupling


@dataclass(frozen=True)
class Option:
    """One ``[design]`` option: its name, default, validation, meaning and origin."""

    name: str
    default: Any
    kind: str
    meaning: str
    origin: str = EXTENSION               # PAPER: a feature of the paper; EXTENSION: ours
    choices: tuple[str, ...] = ()         # allowed values ("choice", "bounds")
    check: str = ""                       # number restriction: positive | nonnegative | unit

    @property
    def spec_key(self) -> bool:
        """Whether a spec may set it in ``[design]``."""
        return self.kind != "derived"


#: Every option, in :class:`~ismpc_gen.spec.DesignOptions` field order.
OPTIONS: tuple[Option, ...] = (
    Option("gamma", 1.0, "number", "gain of the unit-vector term of the law (eq. cont)",
           PAPER, check="positive"),
    Option("delta", 0.02, "number", "smoothing of the sign: s/(||s|| + delta) (eq. cont)",
           PAPER, check="positive"),
    Option("sample_time", 0.001, "number", "sample time of the generated controller, s",
           PAPER, check="positive"),
    Option("bounds", CERTIFIED, "bounds",
           "eps source: interval-certified, the paper's vertex sampling, or explicit values",
           EXTENSION, choices=(CERTIFIED, SAMPLED, EXPLICIT)),
    Option("eps", None, "derived", "(eps_f0, eps_f, eps_g) when bounds is explicit"),
    Option("offsets", None, "offsets", "per-slab input offsets D_i (length m each)"),
    Option("eps_split", SPLIT_SEARCH, "choice",
           "how (eps_f, eps_g) is chosen: searched, trade-off, or the paper's half split "
           "(eq. norm11)", EXTENSION, choices=(SPLIT_SEARCH, SPLIT_TRADEOFF, SPLIT_PAPER)),
    Option("eps_weight", None, "number", "R in 'minimise eps_f R + eps_g' (tradeoff)",
           check="positive"),
    Option("per_slab_eps", True, "bool", "per-slab eps pairs in Theorem 2 (sound)"),
    Option("gain_bound", None, "number", "bound on ||K_i|| in scaled coordinates",
           check="positive"),
    Option("decay_rate", 0.0, "number", "Lemma 1 decay rate (searched unless given)",
           check="nonnegative"),
    Option("margin", 1e-6, "number", "strict LMIs are solved and checked as <= -margin I",
           check="positive"),
    Option("input_speed", None, "number", "minimum input-loop speed (Lemma 1 -> Theorem 2)",
           check="positive"),
    Option("refine_limit", 3, "count", "Algorithm 2 step 4: most (adaptive) slab refinements",
           PAPER),
    Option("invariant_set", True, "bool",
           "certify a set of initial states (Remark 3.1 made explicit)"),
    Option("sliding_form", PAPER_FORM, "choice",
           "Theorem 2 as printed (eq. lmi2) or the exact sliding-motion form",
           PAPER, choices=(PAPER_FORM, EXACT_FORM)),
    Option("uncertain_rows", ROWS_AUTO, "choice",
           "error channel: only rows of f with PALM error, or all rows (the paper)",
           choices=(ROWS_AUTO, ROWS_ALL)),
    Option("coupling", COUPLING_AUTO, "choice",
           "Lemma 1 -> Theorem 2 speed coupling on failure",
           choices=(COUPLING_AUTO, COUPLING_NONE)),
    Option("speed_limit", None, "number", "closed-loop eigenvalues within this radius",
           check="positive"),
    Option("alternations", 0, "count", "K-step/P-step alternations (opt-in)"),
    Option("search", True, "bool", "the design search (docs/design-search.md)"),
    Option("condition_bound", None, "number", "Lemma 1: c I <= W_z <= I (searched if unset)",
           check="unit"),
    Option("budget", 0.0, "number", "seconds the search may go on to enlarge the set",
           check="nonnegative"),
    Option("region", REGION_FALLBACK, "choice",
           "the spec's box; 'fallback': a scaled box when the spec's has no design "
           "(docs/design-search.md, 'Region fallback'); 'search': the largest scaling",
           choices=(REGION_FALLBACK, REGION_GIVEN, REGION_SEARCH)),
    Option("region_objective", "", "variable", "region search: maximise the set along it"),
    Option("sliding_decay", None, "number",
           "Theorem 2 with a sliding-motion decay a (Lambda_i + 2 a P): the margin the "
           "implemented-loop certificate needs; unset = half the largest feasible, 0 = none",
           check="nonnegative"),
    Option("young_weight", None, "number",
           "Theorem 2's Young weight mu in the proof's cross-term bounds (sound for any "
           "mu > 0; 1 = eq. lmi2 as printed; searched if unset)", check="positive"),
    Option("given", (), "derived", "the [design] keys the spec set explicitly"),
)

BY_NAME: dict[str, Option] = {o.name: o for o in OPTIONS}

#: The bounds modes, in the order certified, sampled, explicit.
BOUNDS_MODES: tuple[str, ...] = BY_NAME["bounds"].choices
#: The modes a spec may name as a word (explicit is given as a table of values).
BOUNDS_WORDS: tuple[str, ...] = BOUNDS_MODES[:2]


def default(name: str) -> Any:
    """The default of option ``name``."""
    return BY_NAME[name].default


def choices(name: str) -> tuple[str, ...]:
    """The allowed values of option ``name`` (empty for a non-choice option)."""
    return BY_NAME[name].choices


def names(kind: str) -> tuple[str, ...]:
    """The options of one ``kind``, in table order."""
    return tuple(o.name for o in OPTIONS if o.kind == kind)


def spec_keys() -> frozenset[str]:
    """Every key a spec's ``[design]`` table may hold."""
    return frozenset(o.name for o in OPTIONS if o.spec_key)


def table_rows() -> list[tuple[str, str, str, str, str]]:
    """``(name, default, allowed, origin, meaning)`` per spec key, for documentation."""
    rows = []
    for o in OPTIONS:
        if not o.spec_key:
            continue
        allowed = " | ".join(o.choices) if o.choices else {
            "positive": "> 0", "nonnegative": ">= 0", "unit": "(0, 1]"}.get(
            o.check, {"bool": "true | false", "count": f"0..{MAX_COUNT}",
                      "number": "number", "offsets": "per slab", "variable": "a variable"
                      }.get(o.kind, ""))
        rows.append((o.name, repr(o.default), allowed, o.origin, o.meaning))
    return rows
