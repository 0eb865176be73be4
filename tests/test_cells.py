"""A partition into cells (ismpc_gen/cells.py): theta's slabs times added directions, each cell
with its own PALM, one degenerate ellipsoid that holds it, and one search per direction."""

from __future__ import annotations

import copy

import numpy as np
import pytest

from ismpc_gen import cells as cells_mod
from ismpc_gen.model import build_palm
from ismpc_gen.spec import load_spec, parse_spec

PENDULUM_CELLS = """
name = "pendulum_cells"
states = ["x1", "x2"]
inputs = ["u"]

[parameters]
g = 9.8
M = 4.0
m = 2.0
l = 0.5
a = "1/(M + m)"

[dynamics]
x1 = "x2"
x2 = "(g*sin(x1) - a*m*l*x2**2*sin(2*x1)/2 - a*cos(x1)*u)/(4*l/3 - a*m*l*cos(x1)**2)"

[region]
x1 = ["-pi/4", "pi/4"]
x2 = [-1.5, 1.5]
u = [-150, 150]

[partition]
theta = { x1 = 1 }
slabs = 5

[[partition.directions]]
along = "x2"
slabs = 3

[[partition.directions]]
along = "u"
breakpoints = [-150, -40, 40, 150]

[design]
sample_time = 0.001
"""


@pytest.fixture(scope="module")
def palm():
    return build_palm(parse_spec(PENDULUM_CELLS))


def test_cells_are_row_major_theta_first(palm):
    assert len(palm.slabs) == 5 * 3 * 3
    assert [j for j, _ in palm.directions] == [1, 2]
    for s in palm.slabs:
        kt, cuts = cells_mod.cell_cuts(palm.directions, s.index)
        assert (s.lower, s.upper) == (palm.breakpoints[kt], palm.breakpoints[kt + 1])
        assert s.cuts == cuts
    # row-major: the last direction (u) varies fastest
    assert [s.cuts[1][1] for s in palm.slabs[:3]] == [-150.0, -40.0, 40.0]
    assert [s.cuts[0][1] for s in palm.slabs[:9:3]] == [-1.5, -0.5, 0.5]


def test_one_origin_cell_with_zero_offset(palm):
    origin = [s for s in palm.slabs if s.contains_origin]
    assert len(origin) == 1 and origin[0].index == palm.origin_slab
    assert np.all(origin[0].C == 0) and np.all(origin[0].operating_point == 0)
    assert origin[0].cuts == ((1, -0.5, 0.5), (2, -40.0, 40.0))


def test_each_cell_is_linearised_at_its_centre(palm):
    """A_i, B_i the Jacobian at the cell's operating point (theta slab's point, each added
    coordinate at its interval's centre, 0 where the interval holds 0); C_i the rest."""
    rng = np.random.default_rng(0)
    for s in palm.slabs:
        op = s.operating_point
        for j, a, b in s.cuts:
            assert op[j] == (0.0 if a < 0 < b else 0.5 * (a + b))
        assert palm.breakpoints[0] <= float(palm.theta @ op) <= palm.breakpoints[-1]
        # the PALM is the tangent at op: the error vanishes there to second order
        e0 = palm.error(s, op)
        assert np.max(np.abs(e0)) <= 1e-9 * (1 + np.max(np.abs(palm.f_numeric(op))))
        d = 1e-5 * (palm.upper - palm.lower) * rng.standard_normal(palm.N)
        e = palm.error(s, op + d)
        assert np.max(np.abs(e)) <= 1e-6 * np.max(np.abs(palm.f_numeric(op + d)) + 1)


def test_the_ellipsoid_holds_the_cell_and_not_the_origin(palm):
    """|Q xbar + f| <= 1 on every corner of the cell's box (the cell is a box here, theta
    being one coordinate), and > 1 at the origin for every cell but the origin's."""
    for s in palm.slabs:
        lo, hi = s.box(palm.lower, palm.upper)
        lo[0], hi[0] = s.lower, s.upper
        corners = np.array(np.meshgrid(*zip(lo, hi))).reshape(palm.N, -1).T
        v = corners @ s.Q.reshape(-1) + s.f
        assert np.all(np.abs(v) <= 1 + 1e-12)
        if not s.contains_origin:
            assert abs(s.f) >= 1.0          # |Q 0 + f| = |f|: the origin outside (or on it)


def test_cell_of_agrees_with_the_cuts(palm):
    rng = np.random.default_rng(1)
    pts = palm.lower + (palm.upper - palm.lower) * rng.random((500, palm.N))
    for x in pts:
        s = palm.slabs[palm.cell_of(x)]
        assert s.lower <= x[0] <= s.upper
        assert all(a <= x[j] <= b for j, a, b in s.cuts)


def test_reference_locate_is_the_models_cell(palm):
    """The NumPy reference (which the generated C and Python agree with, `ismpc-gen verify`)
    locates a cell as the model does, on and off the breakpoints."""
    from ismpc_gen import reference

    class C:                     # the lookup's fields of reference.Constants
        theta = palm.theta
        breakpoints = palm.breakpoints
        directions = palm.directions
        lower, upper = palm.lower, palm.upper

    rng = np.random.default_rng(2)
    pts = list(palm.lower + (palm.upper - palm.lower) * rng.random((300, palm.N)))
    pts += [np.array([bx, b2, bu]) for bx in palm.breakpoints for b2 in palm.directions[0][1]
            for bu in palm.directions[1][1]]
    for x in pts:
        assert reference.locate(C, x)[0] == palm.cell_of(x)


def test_without_directions_the_partition_is_the_papers():
    spec = load_spec("pendulum")
    palm = build_palm(spec)
    assert spec.directions == () and palm.directions == ()
    assert all(s.cuts == () for s in palm.slabs)
    for s in palm.slabs:            # eq. par3 of theta's own slab
        w = s.upper - s.lower
        assert np.array_equal(s.Q, (2.0 * palm.theta / w).reshape(1, -1))
        assert s.f == -(s.upper + s.lower) / w + 0.0


def test_separating_slab_picks_the_farthest_direction():
    theta = np.array([1.0, 0.0, 0.0])
    Q, f = cells_mod.separating_slab(theta, -0.1, 0.1, ((1, 0.5, 1.5),))
    assert f == -2.0 and Q[0, 1] == 2.0 and Q[0, 0] == 0.0
    Q, f = cells_mod.separating_slab(theta, 0.2, 0.4, ((1, -0.5, 0.5),))
    assert f == pytest.approx(-3.0) and Q[0, 0] == pytest.approx(10.0)
    assert cells_mod.holds_origin(-0.1, 0.1, ((1, -0.5, 0.5),))
    assert not cells_mod.holds_origin(-0.1, 0.1, ((1, 0.5, 1.5),))


#: The pendulum on half the shipped example's box, 7 slabs of x1 each cut in 3 along x2 (21
#: cells): the x2**2 term's error shrinks with the x2 intervals, which x1's slabs cannot do.
#: (On the full box these 21 cells miss: the closest tolerates 19 % of its eps.)
SMALL_CELLS = PENDULUM_CELLS.replace("slabs = 5", "slabs = 7").replace(
    '[[partition.directions]]\nalong = "u"\nbreakpoints = [-150, -40, 40, 150]\n', "").replace(
    'x1 = ["-pi/4", "pi/4"]\nx2 = [-1.5, 1.5]\nu = [-150, 150]',
    'x1 = ["-pi/8", "pi/8"]\nx2 = [-0.75, 0.75]\nu = [-75, 75]')


@pytest.mark.slow
@pytest.mark.toolchain
def test_a_cell_design_is_certified_and_its_generated_code_closes_the_loop(tmp_path):
    """End to end on cells: design with default options; certify's LMI and record checks and
    its interval re-proof of every cell's eps; closed-loop runs of the real plant from the
    certified set's edge that cross cell boundaries; the generated C (gcc and clang) against
    the Python module and the NumPy reference on shared vectors, the cut breakpoints among
    them; the single-precision C step on the plant at the spec's sample time."""
    from test_c_closed_loop import check_single_precision_loop
    from test_verify import HOST, need, render_to

    from ismpc_gen import assemble, certify, derived, implemented, simulate, verdict, verify
    from ismpc_gen.bounds import compute_bounds
    from ismpc_gen.pipeline import synthesize

    spec = parse_spec(SMALL_CELLS)
    assert spec.upper == (np.pi / 8, 0.75, 75.0) and len(spec.directions) == 1
    syn = synthesize(compute_bounds(build_palm(spec)))
    d = assemble.proved(assemble.from_synthesis(syn))
    assert d.directions and len(d.slabs) == len(d.breakpoints[:-1]) * 3
    assert [c["index"] for c in d.data["slabs"][4]["cuts"]] == [1]
    v = verdict.decide(d.data, derived.check_record(d.data), certify.prove(d.data))
    assert v.value == verdict.PLANT, v.reason
    assert d.data["certificate"]["verdict"]["value"] == v.value
    # hand edits of the cells are refused by name (the controller would run another
    # partition than the one the LMIs and the eps cover)
    bad = copy.deepcopy(d.data)
    bad["slabs"][0]["cuts"][0]["upper"] *= 1.5
    assert ("partition.slab", 0) in {(c.label, c.slab) for c in derived.check_record(bad)
                                     if not c.ok}
    bad = copy.deepcopy(d.data)
    bad["partition"]["directions"][0]["along"] = "x1"
    assert ("partition.direction", 0) in {(c.label, c.slab) for c in derived.check_record(bad)
                                          if not c.ok}
    inv = syn.invariant_set
    switched = 0
    for k in range(2):                       # along each state axis, on the set's edge
        x0 = np.zeros(2)
        x0[k] = 0.95 * d.invariant_set.axis_intercepts[k]
        run = simulate.simulate(d, x0, t_end=5.0, physical=False)
        assert run.left_region is None, (k, run.left_region)
        xbar = np.concatenate([run.final_state, run.final_input])
        assert xbar @ inv.P @ xbar < inv.level
        switched += len(run.switches)
    assert switched > 0                      # the runs crossed cell boundaries
    need(*HOST)
    root = render_to(d, tmp_path / "cells")
    rep = verify.verify(root, target="host", checks=["vectors", "misra"])
    assert rep.ok, "\n".join(rep.lines())
    assert all(c.ok for c in implemented.checks(d.data))
    if d.data["certificate"]["implemented"]["holds"]:
        check_single_precision_loop(d, tmp_path)


def test_fixed_offsets_are_one_per_cell_and_the_origin_cells_is_zero():
    """``design.offsets`` of a cell spec: one entry per cell (row-major); a nonzero offset is
    accepted on a cell off the origin, even where theta's slab holds it, refused on the
    origin cell by name."""
    from ismpc_gen.errors import SpecError

    palm = build_palm(parse_spec(PENDULUM_CELLS))
    origin, L = palm.origin_slab, len(palm.slabs)
    beside = next(s.index for s in palm.slabs
                  if s.lower < 0 < s.upper and not s.contains_origin)

    def with_offsets(values):
        return PENDULUM_CELLS.replace("sample_time = 0.001", "sample_time = 0.001\noffsets = "
                                      + "[" + ", ".join(map(str, values)) + "]")

    vals = [0.0] * L
    vals[beside] = 0.5
    assert parse_spec(with_offsets(vals)).design.offsets[beside] == (0.5,)
    vals[origin] = 0.5
    with pytest.raises(SpecError, match=r"origin slab's offset must be 0") as info:
        parse_spec(with_offsets(vals))
    assert info.value.field == f"design.offsets[{origin}]"
    with pytest.raises(SpecError, match=rf"has {L - 1} entries for {L} slabs"):
        parse_spec(with_offsets([0.0] * (L - 1)))
