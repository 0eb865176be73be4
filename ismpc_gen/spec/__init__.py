"""Load and validate a TOML spec (or a built-in example name) into a frozen :class:`Spec`.

Validation happens here, before any numeric work; every failure is a one-line
:class:`~ismpc_gen.errors.SpecError` that names its field.

The package: ``records`` (:class:`Spec`, :class:`DesignOptions`), ``keys`` (the built-in
examples, the reserved words, every section's keys), ``reader`` (the TOML reader and the
copies of a spec with other options or another partition), ``validator`` (:class:`Validator`,
section by section), its mixins ``partition`` (``[partition]``) and ``design_table``
(``[design]``), and ``dynamics_check`` (f is C1 on the box, by an interval proof, and f(0, 0)
= 0).
"""

from __future__ import annotations

from ..errors import SpecError
from .keys import (
    CORPUS,
    DESIGN_KEYS,
    EXAMPLES,
    GENERATED_NAMES,
    PAPER_EXAMPLES,
    PARTITION_KEYS,
    RESERVED_WORDS,
    TIME_KEY,
    TOP_KEYS,
    example_path,
)
from .reader import load_spec, parse_dynamics, parse_spec, with_options, with_partition
from .records import DesignOptions, Spec
from .validator import Validator

__all__ = [
    "CORPUS",
    "DESIGN_KEYS",
    "EXAMPLES",
    "GENERATED_NAMES",
    "PAPER_EXAMPLES",
    "PARTITION_KEYS",
    "RESERVED_WORDS",
    "TIME_KEY",
    "TOP_KEYS",
    "DesignOptions",
    "Spec",
    "SpecError",
    "Validator",
    "example_path",
    "load_spec",
    "parse_dynamics",
    "parse_spec",
    "with_options",
    "with_partition",
]
