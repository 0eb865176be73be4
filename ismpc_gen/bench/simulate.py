"""Simulation benchmarks: wall time per example and mode, Monte Carlo throughput 1 vs 2 workers,
and the Monte Carlo's batch integrator against per-start LSODA.

Designs are the committed ``generated/<name>/design.json``; an example without one gives a row
saying so. Timings are printed, never asserted; the 1- and 2-worker Monte Carlo runs, and the
batch and per-start runs, use the same starts in the same invocation so their ratios are
meaningful on a noisy machine. :func:`batch_vs_per_start` also takes any design.json (a corpus
plant's): ``python -m ismpc_gen.bench.simulate DESIGN.json ...``.
"""

from __future__ import annotations

import time
from pathlib import Path

from .. import design as design_mod
from .. import montecarlo, report
from .. import simulate as sim

EXAMPLES = ("pendulum", "chua")


def _design(name: str):
    for root in (Path.cwd(), Path(__file__).resolve().parents[2]):
        p = root / "generated" / name / "design.json"
        if p.exists():
            return design_mod.load(p), str(p.relative_to(root))
    return None, None


def run(quick: bool = False) -> list[dict]:
    """Rows ``{"benchmark", "value", "unit", "note"}``; see the module docstring."""
    rows: list[dict] = []
    for name in EXAMPLES:
        d, where = _design(name)
        if d is None:
            rows.append({"benchmark": f"{name}: simulate", "value": "", "unit": "",
                         "note": f"no generated/{name}/design.json; run `ismpc-gen design {name}`"})
            continue
        plant = sim.Plant(d)
        starts = report.default_runs(d)
        # The run from inside the certified set lasts its whole t_end (a paper start may leave
        # X x U within milliseconds, which times nothing).
        label, x0, t_end = starts[0] if starts else ("origin", {}, 5.0)
        if quick:
            t_end = min(t_end, 2.0)
        for mode in ("continuous", "sampled"):
            # The sampled run is capped (the chua design samples at 1e-4 s: 10^4 steps/s).
            te = t_end if mode == "continuous" else min(t_end, 1.0 if quick else 5.0)
            t0 = time.perf_counter()
            r = sim.simulate(d, x0, t_end=te, mode=mode, plant=plant)
            dt = time.perf_counter() - t0
            extra = (f"{r.stats.get('steps', 0)} steps, {r.stats.get('nfev', 0)} RHS evals"
                     if mode == "continuous" else
                     f"{r.stats.get('samples', 0)} samples of {d.sample_time:g} s")
            rows.append({"benchmark": f"{name}: simulate {label}, {mode}", "value": dt,
                         "unit": "s", "note": f"t_end {te:g} s, {r.status}; {extra} "
                                              f"({where})"})
            if mode == "sampled" and r.stats.get("samples"):
                rows.append({"benchmark": f"{name}: sampled mode cost per sample",
                             "value": 1e6 * dt / r.stats["samples"], "unit": "us",
                             "note": "reference step + CVODES plant interval + exit check"})
        samples = 8 if quick else 100
        mc_t_end = 2.0 if quick else 5.0
        rates = {}
        for workers in (1, 2):
            res = montecarlo.run(d, samples=samples, seed=0, workers=workers, t_end=mc_t_end)
            rates[workers] = samples / res.seconds
            rows.append({"benchmark": f"{name}: Monte Carlo, {workers} worker(s)",
                         "value": rates[workers], "unit": "runs/s",
                         "note": f"{samples} starts, t_end {mc_t_end:g} s, "
                                 f"{sum(o == 'converged' for o in res.outcomes)} converged"})
        rows.append({"benchmark": f"{name}: Monte Carlo speed-up 2 vs 1 workers",
                     "value": rates[2] / rates[1], "unit": "x",
                     "note": "same starts, same run; the 2 cores are shared with other work"})
        rows += batch_vs_per_start(d, name, samples=8 if quick else 40)
    return rows


def batch_vs_per_start(d, name: str, *, samples: int = 40, workers: int = 1) -> list[dict]:
    """The report's Monte Carlo settings (its horizon, seed 0) on ``samples`` starts, by the
    batch integrator and by per-start LSODA: seconds per start, steps, the ratio, and whether
    the outcomes agree."""
    t_end = report.report_horizon(d)
    out, res = [], {}
    for method in ("LSODA", montecarlo.BATCH):
        res[method] = montecarlo.run(d, samples=samples, seed=0, workers=workers, t_end=t_end,
                                     method=method)
        r = res[method]
        out.append({"benchmark": f"{name}: Monte Carlo {method}, {workers} worker(s)",
                    "value": r.seconds / samples, "unit": "s/start",
                    "note": f"{samples} starts, t_end {t_end:g} {d.time}, {r.work} steps "
                            f"in all"})
    a, b = res["LSODA"], res[montecarlo.BATCH]
    same = sum(x == y for x, y in zip(a.outcomes, b.outcomes))
    out.append({"benchmark": f"{name}: Monte Carlo batch speed-up over per-start LSODA",
                "value": a.seconds / b.seconds, "unit": "x",
                "note": f"same starts, same run; outcomes agree on {same} of {samples}; the "
                        f"report's budget ({montecarlo.REPORT_BUDGET:,} steps) would run, at "
                        f"this mean, {_report_count(b)} starts"})
    return out


def _report_count(res) -> int:
    """The report's count rule (:func:`ismpc_gen.montecarlo.plan_count`) at this run's mean
    steps per start."""
    k = montecarlo.PILOT
    return montecarlo.plan_count(res.work * k // max(res.samples, 1), k,
                                 montecarlo.REPORT_SAMPLES, montecarlo.REPORT_BUDGET)


if __name__ == "__main__":  # pragma: no cover
    import sys

    if len(sys.argv) > 1:
        for path in sys.argv[1:]:
            design = design_mod.load(path)
            for row in batch_vs_per_start(design, design.name):
                print(f"{row['benchmark']}: {row['value']:.4g} {row['unit']} ({row['note']})")
    else:
        for row in run(quick=True):
            print(row)
