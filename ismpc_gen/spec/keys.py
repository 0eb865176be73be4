"""The names and keys of a spec: the built-in examples (and where they are shipped), the words
no name may take, and the keys of every section (with the hint of a missing one)."""

from __future__ import annotations

import importlib.resources
import re
from pathlib import Path

from .. import options as _opt
from ..backends import registry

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
PARTITION_KEYS = {"theta", "breakpoints", "operating_points", "slabs", "directions"}
#: The keys of one ``[[partition.directions]]`` table (an added direction of the cells).
DIRECTION_KEYS = {"along", "slabs", "breakpoints"}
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
