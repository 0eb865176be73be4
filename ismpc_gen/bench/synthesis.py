"""Benchmarks of the synthesis stage (Lemma 1, Algorithm 1, Theorem 2): figures, no assertions.

- per shipped example: synthesis time (bounds excluded), SDPs solved, outcome, the fastest
  closed-loop eigenvalue and the largest stable forward-Euler sample time;
- Chua with ``slabs = l`` uniform on x1, l = 3, 5, 9, 17, 33 (3, 5, 9 when quick), explicit small
  eps so that every l designs: synthesis time against l and the fitted exponent p of
  ``time ~ l^p`` (least squares in log-log; the goal is p <= 1.5).
"""

from __future__ import annotations

import time

import numpy as np

from .. import pipeline
from ..bounds import compute_bounds
from ..errors import InfeasibleError
from ..model import build_palm
from ..spec import example_path, load_spec, parse_spec


def _chua(slabs: int) -> str:
    text = example_path("chua").read_text(encoding="utf-8")
    text = text.replace("slabs = 13", f"slabs = {slabs}")
    return text.replace('bounds = "certified"',
                        "bounds = { eps_f0 = 0.01, eps_f = 0.01, eps_g = 0.01 }")


def _timed(b) -> tuple[float, object]:
    t0 = time.perf_counter()
    try:
        out = pipeline.synthesize(b)
    except InfeasibleError as exc:
        out = exc
    return time.perf_counter() - t0, out


def run(quick: bool = False) -> list[dict]:
    """Rows ``{"benchmark", "value", "unit", "note"}``."""
    rows: list[dict] = []
    examples = ("chua",) if quick else ("chua", "pendulum")
    for name in examples:
        b = compute_bounds(build_palm(load_spec(name)))
        sec, out = _timed(b)
        if isinstance(out, InfeasibleError):
            worst = max((r[2] for r in out.table), default=float("nan"))
            note = f"infeasible ({b.mode} eps); worst phase-1 eigenvalue {worst:.3g}"
            rows.append({"benchmark": f"synthesis {name}", "value": round(sec, 3),
                         "unit": "s", "note": note})
            continue
        rows.append({"benchmark": f"synthesis {name}", "value": round(sec, 3), "unit": "s",
                     "note": f"designed, {len(b.palm.slabs)} slabs, {b.mode} eps, "
                             f"{out.sdp_count} SDPs, solver {out.solver}"})
        rows.append({"benchmark": f"fastest closed-loop eigenvalue {name}",
                     "value": round(out.max_speed, 1), "unit": "1/s",
                     "note": f"stable Euler step < {out.euler_dt:.3g} s "
                             f"(sample_time {b.palm.spec.design.sample_time:g})"})
        if out.invariant_set is not None:
            rows.append({"benchmark": f"certified |x1(0)| {name}",
                         "value": round(out.invariant_set.max_abs[0], 4),
                         "unit": b.palm.spec.states[0],
                         "note": "the certified set's x1-axis intercept sqrt(level / P_11): "
                                 "the largest x1(0) certified with the other variables 0 (not "
                                 "a bound on x1 over the set)"})
    ls = (3, 5, 9) if quick else (3, 5, 9, 17, 33)
    times = []
    for slabs in ls:
        b = compute_bounds(build_palm(parse_spec(_chua(slabs), origin="bench")))
        best = float("inf")
        sdp = 0
        for _ in range(1 if quick else 2):
            sec, out = _timed(b)
            best = min(best, sec)
            sdp = getattr(out, "sdp_count", 0)
        times.append(best)
        ok = "designed" if not isinstance(out, InfeasibleError) else "infeasible"
        rows.append({"benchmark": f"synthesis chua l={slabs}", "value": round(best, 3),
                     "unit": "s", "note": f"{ok}, {sdp} SDPs, explicit eps 0.01"})
    p = float(np.polyfit(np.log(ls), np.log(times), 1)[0])
    rows.append({"benchmark": "synthesis growth exponent (chua)", "value": round(p, 2),
                 "unit": "", "note": f"time ~ l^p over l = {', '.join(map(str, ls))}; "
                                     "goal p <= 1.5"})
    return rows


if __name__ == "__main__":  # pragma: no cover
    for row in run(quick=True):
        print(row)
