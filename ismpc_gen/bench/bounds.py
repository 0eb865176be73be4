"""Benchmarks of the bounds stage (eq. ``erro1``): figures only, never assertions on timings.

- time to a certified 1% bracket of every sup, per example (the whole ``compute_bounds`` run);
- the CasADi/IPOPT multistart against a dense numpy grid of 10^6 points for the same sup: the
  value each finds, the evaluations it costs and the wall time;
- a partition direction with two non-zero entries (``theta = {x1 = 1, x2 = 1}``) against the
  axis direction (``theta = {x1 = 1}``) on the same plant and slab count, in the same run: the
  ratio of the times (serial), and a serial run against the process pool (``workers``);
- the plants that scale (``specs/``, written from their physics): Bergman's glucose-insulin
  model (3 states, bilinear, five orders of magnitude between its variables, 7 slabs) and a
  cascade of six heated tanks (6 states, 6 bilinear terms in the flow, 9 slabs), certified to
  a 1 % bracket with the slope forms (``enclosures = "slopes"``), on the pool and serially in
  the same run (the pool's speed-up; the classic forms take 10-15 minutes on them).
"""

from __future__ import annotations

import math
import time

import numpy as np

from .. import bounds as bnd
from ..executor import default_workers
from ..model import build_palm
from ..spec import load_spec, parse_spec

EXAMPLES = ("chua", "pendulum")
# (example, slab index, objective): the sups compared with the grid
GRID_CASES = (("pendulum", 2, "ratio"), ("pendulum", 4, "abs"), ("chua", 12, "abs"),
              ("chua", 6, "ratio"))


def _no_cache() -> bnd.BoundsCache:
    """A cache that keeps nothing: a timed run computes every sup (the process-wide default
    would serve a repeat, or an earlier stage's slabs, from memory)."""
    return bnd.BoundsCache(max_entries=0)


def _bracket_rows(name: str, tolerance: float) -> list[dict]:
    palm = build_palm(load_spec(name))
    t0 = time.perf_counter()
    b = bnd.compute_bounds(palm, mode="certified", tolerance=tolerance, cache=_no_cache())
    secs = time.perf_counter() - t0
    brs = [br for sb in b.slabs for br in (sb.error_ratio, sb.error_abs) if br is not None]
    gap = max(br.gap for br in brs)
    boxes = sum(br.boxes for br in brs)
    return [
        {"benchmark": f"{name}: certified bounds to a {100 * tolerance:g}% bracket",
         "value": secs, "unit": "s",
         "note": f"{len(palm.slabs)} slabs, {len(brs)} sups, worst gap {100 * gap:.2f}%, "
                 f"{boxes} interval boxes, {b.evaluations} CasADi evaluations, "
                 f"eps_f0={b.eps_f0.value:.4g} eps_f={b.eps_f.value:.4g} "
                 f"eps_g={b.eps_g.value:.4g}"},
    ]


def _grid(palm, region, kind: str, points: int) -> tuple[float, float]:
    """Max of the objective over a uniform grid of about ``points`` points of the slab box.

    An odd number of points per axis, so the grid holds the slab box's centre (x2 = u = 0 for
    both examples, where the ratio sups sit).
    """
    N = palm.N
    per = per_axis(points, N)
    axes = [np.linspace(a, c, per) for a, c in zip(region.lo, region.hi)]
    t0 = time.perf_counter()
    best = 0.0
    mesh = np.meshgrid(*axes, indexing="ij")
    pts = np.stack([m.ravel() for m in mesh], axis=1)
    for chunk in np.array_split(pts, max(1, len(pts) // 200_000)):
        e = np.linalg.norm(palm.error(region.slab, chunk), axis=1)
        if kind == "abs":
            best = max(best, float(np.max(e)))
        else:
            r = np.linalg.norm(chunk, axis=1)
            keep = r > 0
            best = max(best, float(np.max(e[keep] / r[keep])))
    return best, time.perf_counter() - t0


def screened(N: int) -> int:
    """Points whose value ranks the IPOPT starts: vertices, 3^N grid, random, screening."""
    return 2 ** N + 3 ** N + bnd.RANDOM_STARTS + bnd.SCREEN_POINTS


def per_axis(points: int, N: int) -> int:
    return max(3, round(points ** (1.0 / N)) | 1)


def _grid_rows(points: int) -> list[dict]:
    rows = []
    palms: dict = {}
    for name, j, kind in GRID_CASES:
        palm = palms.get(name) or palms.setdefault(name, build_palm(load_spec(name)))
        enc, mx = bnd.Enclosure(palm), bnd.Maximiser(palm)
        reg = bnd.slab_region(palm, palm.slabs[j])
        obj = bnd.make_objective(palm, enc, reg, kind)
        t0 = time.perf_counter()
        value, _, _ = bnd.casadi_lower(obj, mx, bnd.start_points(palm, reg, bnd.SEED, obj))
        t_ca = time.perf_counter() - t0
        gval, t_grid = _grid(palm, reg, kind, points)
        what = "||e||/||xbar||" if kind == "ratio" else "||e||"
        rows.append({"benchmark": f"{name} slab {j} sup {what}: CasADi multistart",
                     "value": value, "unit": "",
                     "note": f"{mx.evaluations} IPOPT evaluations (+{screened(palm.N)} "
                             f"screened numpy points), {t_ca:.3f} s"})
        rows.append({"benchmark": f"{name} slab {j} sup {what}: numpy grid",
                     "value": gval, "unit": "",
                     "note": f"{per_axis(points, palm.N) ** palm.N} points, {t_grid:.3f} s; "
                             f"CasADi - grid = {value - gval:+.3g} "
                             f"({100 * (value - gval) / gval:+.3g}%)"})
    return rows


#: The plant of the theta comparison: smooth, f(0) = 0, the nonlinearity along x1 + x2.
THETA_SPEC = """
name = "mixed"
states = ["x1", "x2"]
inputs = ["u"]
[dynamics]
x1 = "x2"
x2 = "-x1 - x2 + 0.5*sin(x1 + x2) + u"
[region]
x1 = [-1, 1]
x2 = [-1, 1]
u = [-2, 2]
[partition]
theta = THETA
slabs = 5
[design]
bounds = "certified"
"""
THETAS = (("mixed", "{ x1 = 1, x2 = 1 }"), ("axis", "{ x1 = 1 }"))


def _timed(palm, workers: int, repeat: int):
    """The fastest of ``repeat`` certified runs (the machines are shared and noisy)."""
    best, b = math.inf, None
    for _ in range(repeat):
        t0 = time.perf_counter()
        b = bnd.compute_bounds(palm, mode="certified", tolerance=0.01, workers=workers,
                               cache=_no_cache())
        best = min(best, time.perf_counter() - t0)
    return best, b


def _theta_rows(quick: bool) -> list[dict]:
    """Mixed theta against axis theta (same plant, 5 slabs), serial and on the pool."""
    repeat = 1 if quick else 3
    palms = {k: build_palm(parse_spec(THETA_SPEC.replace("THETA", t), origin="bench"))
             for k, t in THETAS}
    pool = default_workers()
    for palm in palms.values():                 # warm-up: imports, the pool's workers
        bnd.compute_bounds(palm, mode="certified", workers=pool, cache=_no_cache())
    times: dict = {}
    notes: dict = {}
    for w in sorted({1, pool}):
        for k, palm in palms.items():
            secs, b = _timed(palm, w, repeat)
            brs = [br for sb in b.slabs for br in (sb.error_ratio, sb.error_abs) if br]
            times[(k, w)] = secs
            notes[k] = (f"{sum(br.boxes for br in brs)} interval boxes, worst gap "
                        f"{100 * max(br.gap for br in brs):.2f}%, eps_f0={b.eps_f0.value:.4g}")
    rows = []
    for w in sorted({1, pool}):
        rows.append({"benchmark": f"bounds, theta x1+x2 / theta x1 (5 slabs, workers={w})",
                     "value": times[("mixed", w)] / times[("axis", w)], "unit": "x",
                     "note": f"mixed {times[('mixed', w)]:.3f} s ({notes['mixed']}); axis "
                             f"{times[('axis', w)]:.3f} s ({notes['axis']}); target <= 3x"})
    if pool > 1:
        for k in palms:
            rows.append({"benchmark": f"bounds, theta {k}: workers=1 / workers={pool}",
                         "value": times[(k, 1)] / times[(k, pool)], "unit": "x",
                         "note": f"serial {times[(k, 1)]:.3f} s, pool {times[(k, pool)]:.3f} s "
                                 "(a warm pool; results identical; on tiny problems the pool "
                                 "can cost more than it saves)"})
    return rows


#: the plants that scale (``ismpc_gen/bench/specs/NAME.toml``)
SCALING = ("bergman", "heat_cascade6")
#: their classic-forms figures (measured once, 2 cores with other load; too long to rerun)
CLASSIC = {"bergman": "209 s, 4 of 7 ratio sups at the budget with 2.7-10 % gaps",
           "heat_cascade6": "1634 s, all 9 ratio sups at the budget with 53-61 % gaps"}


def spec_path(name: str) -> str:
    """The path of a bench spec (``ismpc_gen/bench/specs/NAME.toml``)."""
    from pathlib import Path

    return str(Path(__file__).parent / "specs" / f"{name}.toml")


def _scaling_rows(quick: bool) -> list[dict]:
    """Each scaling plant certified to a 1 % bracket with the slope forms: on the pool (all
    cores) and serially, in the same run (their ratio is the pool's speed-up)."""
    pool = default_workers()
    rows = []
    for name in SCALING:
        palm = build_palm(load_spec(spec_path(name)))
        times = {}
        for w in sorted({pool, 1}, reverse=True):
            t0 = time.perf_counter()
            b = bnd.compute_bounds(palm, mode="certified", tolerance=0.01, workers=w,
                                   cache=_no_cache(), enclosures="slopes")
            times[w] = time.perf_counter() - t0
            if quick:
                break
        brs = [br for sb in b.slabs for br in (sb.error_ratio, sb.error_abs) if br is not None]
        rows.append({
            "benchmark": f"{name} ({palm.n} states, {len(palm.slabs)} slabs): certified bounds "
                         f"to a 1% bracket, slope forms, workers={pool}",
            "value": times[pool], "unit": "s",
            "note": f"worst gap {100 * max(br.gap for br in brs):.2f}%, "
                    f"{sum(br.boxes for br in brs)} boxes in the sups, {b.tasks} tasks, "
                    f"eps_f0={b.eps_f0.value:.4g}; target <= 60 s; the classic forms: "
                    f"{CLASSIC[name]}"})
        if len(times) > 1:
            rows.append({"benchmark": f"{name}: workers=1 / workers={pool} (slope forms)",
                         "value": times[1] / times[pool], "unit": "x",
                         "note": f"serial {times[1]:.1f} s, pool {times[pool]:.1f} s, "
                                 "measured in the same run"})
    return rows


def run(quick: bool = False) -> list[dict]:
    """Rows ``{"benchmark", "value", "unit", "note"}`` (quick: 5% brackets, 10^5-point grid)."""
    tol = 0.05 if quick else 0.01
    rows: list[dict] = []
    for name in EXAMPLES:
        rows.extend(_bracket_rows(name, tol))
    rows.extend(_scaling_rows(quick))
    rows.extend(_theta_rows(quick))
    rows.extend(_grid_rows(10 ** 5 if quick else 10 ** 6))
    return rows


if __name__ == "__main__":  # pragma: no cover - manual run
    for row in run(quick=False):
        print(row)
