"""Optional ``[units]``: parsed by the spec, stored in design.json, shown in plots and reports."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from ismpc_gen import design as design_mod
from ismpc_gen import plots, report
from ismpc_gen.errors import SpecError
from ismpc_gen.spec import load_spec, parse_spec

ROOT = Path(__file__).resolve().parent.parent

SPEC = """
name = "spring"
states = ["p", "v"]
inputs = ["f"]
[parameters]
k = 2.0
[dynamics]
p = "v"
v = "-k*p - 0.1*v + f"
[region]
p = [-1, 1]
v = [-2, 2]
f = [-3, 3]
[partition]
theta = { p = 1 }
slabs = 3
"""


def test_units_are_parsed_in_xbar_order():
    s = parse_spec(SPEC + '[units]\nf = "N"\np = "m"\n')
    assert s.units == (("p", "m"), ("f", "N"))
    assert parse_spec(SPEC).units == ()


@pytest.mark.parametrize("table, field, words", [
    ('[units]\nff = "N"\n', "units.ff", "Did you mean 'f'"),
    ('[units]\np = "m */ x"\n', "units.p", "not a unit string"),
    ('[units]\np = 3\n', "units.p", "not a unit string"),
])
def test_bad_units_name_the_field(table, field, words):
    with pytest.raises(SpecError) as err:
        parse_spec(SPEC + table)
    assert err.value.field == field
    assert words in str(err.value) + str(getattr(err.value, "hint", ""))


def test_the_pendulum_record_carries_its_units_and_the_report_shows_degrees_for_rad_only():
    spec = load_spec("pendulum")
    assert dict(spec.units) == {"x1": "rad", "x2": "rad/s", "u": "N"}
    data = json.loads((ROOT / "generated" / "pendulum" / "design.json").read_text())
    d = design_mod.from_dict(data)
    assert d.unit("x1") == "rad" and d.unit("u") == "N"
    lines = "\n".join(report.certificate_section(d))
    row_x1 = next(ln for ln in lines.splitlines() if ln.startswith("| x1 [rad]"))
    row_x2 = next(ln for ln in lines.splitlines() if ln.startswith("| x2 [rad/s]"))
    assert "deg" in row_x1 and "deg" not in row_x2
    assert plots.axis_label(d, "x1") == "x1 [rad]"
    # a design without units: no degrees anywhere, even for an angle-sized range
    bare = json.loads(json.dumps(data))
    bare["system"].pop("units", None)
    d2 = design_mod.from_dict(bare)
    assert "deg" not in "\n".join(report.certificate_section(d2))
    assert plots.axis_label(d2, "x1") == "x1"
