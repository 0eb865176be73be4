"""The bounds stage: :func:`compute_bounds`."""

from __future__ import annotations

import math
import time
from dataclasses import dataclass
from itertools import product

import numpy as np
from flint import arb

from ..errors import InputError
from ..executor import Executor, listening, make_executor
from ..model import Palm
from ..progress import SILENT, Progress
from .cache import BoundsCache, cached_map, default_cache, floats_of, palm_content, sup_identity
from .enclosure import Enclosure
from .geometry import Region, slab_region
from .local import Maximiser
from .records import (
    CHEAP_TOLERANCE,
    CLASSIC,
    DEFAULT_ENCLOSURES,
    ENCLOSURES,
    ENCLOSURES_ENV,
    MAX_SPLITS,
    MODES,
    SAMPLED_POINTS,
    SPLITS,
    TINY_BOX,
    Bounds,
    Bracket,
    EpsValue,
    SlabBounds,
)
from .tasks import PairTask, Problem, SupTask, run_pair, run_sup
from .tradeoff import PairPoints, certify_pair, trace_curve, tradeoff_weight


def _sampled(palm: Palm, region: Region) -> tuple[float, float]:
    """The paper's eq. ``norm11``/``re``: max ratio and max ||e|| over a grid of vertex points
    (and, for a slab cut by several coordinates, the vertices of box ∩ slab)."""
    axes = [np.linspace(a, b, SAMPLED_POINTS) if b > a else np.array([a])
            for a, b in zip(region.lo, region.hi)]
    grid = np.array(list(product(*axes)), dtype=float)
    # a slab cut by several coordinates: its own vertices too (the grid may barely meet it)
    grid = np.vstack([grid, region.slab_points()])
    s = grid @ region.slab.theta
    grid = grid[(s >= region.slab.lower) & (s <= region.slab.upper)]
    e = np.linalg.norm(palm.error(region.slab, grid), axis=1)
    nx = np.linalg.norm(grid, axis=1)
    keep = nx > 0
    ratio = float(np.max(e[keep] / nx[keep])) if np.any(keep) else 0.0
    return ratio, float(np.max(e))



# =============================================================================== the stage

def compute_bounds(palm: Palm, *, mode: str | None = None, tolerance: float = 0.01,
                   progress: Progress = SILENT, workers: int | None = None,
                   executor: Executor | None = None, cache: BoundsCache | None = None,
                   enclosures: str | None = None) -> Bounds:
    """Bracket every sup of eq. ``erro1`` and choose (eps_f0, eps_f, eps_g) per the spec's mode.

    Parameters
    ----------
    palm
        The PALM (eq. ``pls``) whose approximation errors are bounded.
    mode
        "certified" (design with certified upper bounds, outward rounded), "sampled" (the paper's
        vertex sampling, eq. ``norm11``/``re``, half/half split; not a bound) or "explicit"
        (``spec.design.eps``). Defaults to ``palm.spec.design.bounds``.
    tolerance
        Target relative gap (upper - lower) / upper of every bracket. In "sampled" and
        "explicit" modes the brackets only inform the report and use
        ``max(tolerance, CHEAP_TOLERANCE)``; ``Bounds.tolerance`` records the one used.
    progress
        Progress reporter.
    workers
        Processes for the per-sup brackets (each (slab, sup) is independent); default all
        cores (``os.cpu_count()``), 1 runs in this process. The results do not depend on it:
        the same floats, in the same order.
    executor
        An :class:`~ismpc_gen.executor.Executor` to run the brackets on instead (e.g. another
        engine); it is not closed here. Overrides ``workers``.
    cache
        A :class:`BoundsCache` of the per-slab sup results (keyed by content, see there): a
        refined partition computes its new slabs only, an interrupted run resumes where it
        stopped (and says so: "resuming ..."); default :func:`default_cache` (in memory and on
        disk: ``$ISMPC_GEN_CACHE_DIR``, else ``$XDG_CACHE_HOME/ismpc-gen/bounds`` or
        ``~/.cache/ismpc-gen/bounds``, a JSON file per finished sup; ``""`` keeps it in
        memory). Seeded from the same content, the results (``Bracket.seconds`` included) are
        those of an empty cache. ``BoundsCache(max_entries=0)`` caches nothing.
    enclosures
        "slopes" or "classic" (:data:`~ismpc_gen.bounds.records.ENCLOSURES`); default
        ``$ISMPC_GEN_ENCLOSURES``, else "slopes" (tighter, fast on bilinear plants).

    While the sups run, ``progress`` shows the slowest one's state: its slab and sup, its
    bracket's gap and the boxes per second (from the workers too, see
    :func:`ismpc_gen.executor.report`).

    Returns
    -------
    Bounds
        Per-slab brackets of the two sups, per-slab pairs, global eps, trade-off points.

    Raises
    ------
    InputError
        Unknown mode or split, missing explicit values, f(0) != 0, an unsupported function, or
        (certified) a sup that is unbounded or could not be bounded.
    """
    t0 = time.perf_counter()
    opts = palm.spec.design
    mode, split, searching = _check_arguments(opts, mode, tolerance, workers)
    forms = _enclosures(enclosures)
    if mode != "certified":     # brackets only inform the report: keep them cheap
        tolerance = max(tolerance, CHEAP_TOLERANCE)
    enc = Enclosure(palm)
    _check_origin(palm, enc)
    # every enclosure but "classic" (whose keys predate the choice) is in the keys
    content = palm_content(palm) + ([forms] if forms != CLASSIC else [])
    run = _Run(palm, opts, mode, tolerance, progress, enc, Maximiser(palm),
               {s.index: slab_region(palm, s) for s in palm.slabs},
               [s.index for s in palm.slabs if not s.contains_origin], Problem.of(palm),
               content, default_cache() if cache is None else cache, executor,
               workers, forms)
    others = run.others
    njobs = len(palm.slabs) + len(others) + (
        1 if mode == "certified" and split == "tradeoff" and others else 0)
    pair_evals = 0
    with progress.task(f"bounds: slab 1/{len(palm.slabs)}", total=njobs) as task, \
            listening(_Watch(run, task, njobs)):
        results, reused = _sup_results(run)
        _resuming(run, reused, len(results.cached), "sup")
        ratio, absb, singular, pts = _collect(run, results, task)
        if mode == "certified":
            _check_finite(palm, ratio, absb, singular)
        bounds_evals = sum(b_.evaluations for b_ in (*ratio.values(), *absb.values()))
        maxima = _maxima(ratio, absb, others)
        weight = tradeoff_weight(opts, maxima[1], maxima[3])
        if mode == "certified":
            (eps_f0, eps_f, eps_g, per_slab, tradeoff, split, more, pair_evals) = _certified(
                run, ratio, absb, pts, weight, maxima, split, searching, task)
            reused += more
        else:
            tradeoff = ()
            eps_f0, eps_f, eps_g, per_slab = _estimated(run, ratio, maxima)
    slabs = _slab_bounds(palm, ratio, absb, eps_f0, per_slab)
    if searching and split == "tradeoff":
        split = "search"     # per-slab cutting-plane pairs, the paper's split as global pair
    return Bounds(palm, mode, tuple(slabs), eps_f0, eps_f, eps_g, tradeoff,
                  time.perf_counter() - t0, split, float(weight), float(tolerance),
                  bounds_evals + run.mx.evaluations + pair_evals,
                  getattr(executor, "workers", None) if executor is not None else workers,
                  reused, run.tasks, run.computed, forms)


def _maxima(ratio: dict, absb: dict, others) -> tuple[float, float, float, float]:
    """``(rmax_lo, rmax_up, amax_lo, amax_up)``: the brackets' extremes over the slabs off the
    origin."""
    return (max((ratio[j].lower for j in others), default=0.0),
            max((ratio[j].upper for j in others), default=0.0),
            max((absb[j].lower for j in others), default=0.0),
            max((absb[j].upper for j in others), default=0.0))


def _enclosures(value: str | None) -> str:
    """The enclosures to run with: ``value``, else ``$ISMPC_GEN_ENCLOSURES``, else the default."""
    import os

    v = value if value is not None else (os.environ.get(ENCLOSURES_ENV) or DEFAULT_ENCLOSURES)
    if v not in ENCLOSURES:
        where = "enclosures" if value is not None else ENCLOSURES_ENV
        raise InputError(f"unknown enclosures {v!r}", field=where,
                         hint="Use one of " + ", ".join(ENCLOSURES))
    return v


def _resuming(run: _Run, found: int, total: int, what: str) -> None:
    """Say that a run resumes from a disk cache (the sups an earlier run finished)."""
    if found and total and run.cache.directory is not None:
        run.progress.log(f"bounds: resuming from the cache {run.cache.directory}: {found} of "
                         f"{total} {what} tasks already done, {total - found} to compute")


_WHAT = {"ratio": "sup ||e||/||xbar||", "abs": "sup ||e||", "pair": "pair"}


class _Watch:
    """The progress display of the running sups: the reports of the branch and bounds
    (:func:`ismpc_gen.executor.report`, from this process or the pool's workers), shown as
    the task's description: the slab and sup that has run longest, its bracket's gap (or the
    excess of a pair being certified) and its boxes per second."""

    def __init__(self, run: _Run, task, total: int):
        self.run, self.task, self.total = run, task, total
        self.running: dict = {}
        self.done = 0

    def __call__(self, ev: dict) -> None:
        if ev.get("event") != "bnb":
            return
        key = (ev["slab"], ev["sup"], ev["certifying"])
        if ev.get("done"):
            self.running.pop(key, None)
            return
        self.running[key] = ev
        slow = max(self.running.values(), key=lambda e: e["seconds"])
        L = len(self.run.palm.slabs)
        rate = slow["boxes"] / max(slow["seconds"], 1e-9)
        lo, up = slow["lower"], slow["upper"]
        if slow["certifying"]:
            state = f"certifying, excess <= {up:.3g} (needs <= 0)"
        elif up > 0 and math.isfinite(up):
            state = f"gap {100 * max(up - lo, 0.0) / up:.2f}% [{lo:.6g}, {up:.6g}]"
        else:
            state = f"upper {up:.3g}"
        self.task.update(f"bounds: slab {slow['slab'] + 1}/{L} {_WHAT.get(slow['sup'], '')}: "
                         f"{state}, {rate:,.0f} boxes/s, {slow['seconds']:.0f} s"
                         + (f" (+{len(self.running) - 1} running)"
                            if len(self.running) > 1 else ""))


def _check_arguments(opts, mode: str | None, tolerance: float, workers) -> tuple[str, str, bool]:
    """The mode and split :func:`compute_bounds` runs with, and whether synthesis searches the
    per-slab pairs (``eps_split = "search"``); raises on invalid arguments."""
    mode = opts.bounds if mode is None else mode
    if mode not in MODES:
        raise InputError(f"unknown bounds mode {mode!r}", field="design.bounds",
                         hint="Use one of " + ", ".join(MODES))
    split = getattr(opts, "eps_split", "tradeoff")
    searching = split == "search"
    if searching:   # synthesis searches the per-slab pairs; the per-slab cutting-plane pairs
        split = "tradeoff"  # are one of its candidates (no global pair: the paper's split)
    if split not in SPLITS:
        raise InputError(f"unknown eps split {split!r}", field="design.eps_split",
                         hint="Use 'tradeoff' or 'paper'")
    if mode == "explicit":
        if opts.eps is None or len(opts.eps) != 3:
            raise InputError("explicit bounds need eps = [eps_f0, eps_f, eps_g]",
                             field="design.eps", hint="Or use bounds = \"certified\"")
        if any(not (math.isfinite(v) and v >= 0) for v in opts.eps):
            raise InputError(f"eps values must be finite and >= 0, got {list(opts.eps)}",
                             field="design.eps")
    if not 0 < tolerance < 1:
        raise InputError(f"tolerance must be in (0, 1), got {tolerance}", field="tolerance")
    if workers is not None and (not isinstance(workers, int) or workers < 1):
        raise InputError(f"workers must be an integer >= 1, got {workers!r}", field="workers")
    return mode, split, searching


@dataclass
class _Run:
    """What the steps of one :func:`compute_bounds` call share."""

    palm: Palm
    opts: object
    mode: str
    tolerance: float
    progress: Progress
    enc: Enclosure
    mx: Maximiser
    regions: dict
    others: list                # the slabs without the origin
    problem: Problem
    content: list               # palm_content(palm): the cache keys' common part
    cache: BoundsCache
    executor: Executor | None
    workers: int | None
    forms: str = DEFAULT_ENCLOSURES     # the upper bounds' forms (records.ENCLOSURES)
    tasks: int = 0              # sup and pair tasks of the run (cacheable or not)
    computed: int = 0           # of which computed here (not served by the cache)

    def executor_for(self, count: int) -> Executor:
        # a pool is shared by every call (see executor.make_executor) and stays up
        return self.executor if self.executor is not None else make_executor(
            self.workers, items=count, preload=("ismpc_gen.bounds", "casadi"))


def _sup_results(run: _Run) -> tuple:
    """The brackets of every (slab, sup), in slab order (ratio, then abs): ``(lazy results,
    number served from the cache)``."""
    tasks, keys, kinds = [], [], []
    for s in run.palm.slabs:
        for kind in ("ratio",) if s.contains_origin else ("ratio", "abs"):
            key, seed = sup_identity(run.content, s, kind, run.tolerance, run.mode)
            tasks.append(SupTask(run.problem, run.regions[s.index], kind, run.tolerance, seed,
                                 run.forms))
            keys.append(key)
            kinds.append(kind)
    results, _, reused = cached_map(run.executor_for, run_sup, tasks, keys, kinds, run.cache)
    run.tasks += len(tasks)
    run.computed += len(tasks) - reused
    return results, reused


def _collect(run: _Run, results, task) -> tuple[dict, dict, dict, PairPoints]:
    """Read the brackets slab by slab (logging them): ``(ratio, abs, singular points, the
    known points of the non-origin slabs)``."""
    palm, progress = run.palm, run.progress
    ratio: dict[int, Bracket] = {}
    absb: dict[int, Bracket] = {}
    singular: dict[tuple[int, str], tuple[float, ...]] = {}
    pts = PairPoints({j: [] for j in run.others})
    k0 = 0                      # the slab's first task
    for s in palm.slabs:
        j = s.index
        task.update(f"bounds: slab {j + 1}/{len(palm.slabs)}")
        reg = run.regions[j]
        br, cand, sg = next(results)
        ratio[j] = br
        if sg is not None:
            singular[(j, "ratio")] = sg
        task.advance()
        if not s.contains_origin:
            ba, cand2, sg = next(results)
            absb[j] = ba
            if sg is not None:
                singular[(j, "abs")] = sg
            for x in cand + cand2:
                if reg.inside(x):
                    pts.add(j, palm, s, x)
            task.advance()
        for what, b_ in (("||e||/||xbar||", br), ("||e||", absb.get(j))):
            if b_ is not None and not b_.converged:
                progress.log(f"bounds: slab {j}: the bracket of sup {what} stopped at "
                             f"a {100 * b_.gap:.2f}% gap (asked {100 * run.tolerance:g}%) "
                             f"after {MAX_SPLITS} bisections; its upper bound is still "
                             "valid. Consider more slabs, or a smaller region")
        progress.log(f"bounds: slab {j}: ratio [{br.lower:.6g}, {br.upper:.6g}]"
                     + _cost(br, results.cached[k0])
                     + (f", abs [{absb[j].lower:.6g}, {absb[j].upper:.6g}]"
                        + _cost(absb[j], results.cached[k0 + 1]) if j in absb else ""))
        k0 += 1 if s.contains_origin else 2
    return ratio, absb, singular, pts


def _cost(br: Bracket, cached: bool) -> str:
    """What a bracket cost: `` (2.1 s, 15,000 boxes, 7,100 boxes/s)``, or `` (cached)``."""
    if cached:
        return " (cached)"
    return (f" ({br.seconds:.1f} s, {br.boxes:,} boxes, "
            f"{br.boxes / max(br.seconds, 1e-9):,.0f} boxes/s)")


def _check_origin(palm: Palm, enc: Enclosure) -> None:
    """Assumption 2.1: f(0) = 0 (else eps_f0 is unbounded)."""
    f0 = enc.f([arb(0)] * palm.N)
    if not all(v.contains(0) for v in f0):
        raise InputError("f(0) != 0: the origin is not an equilibrium, so eps_f0 "
                         "(sup ||e_0||/||xbar||) is unbounded", field="dynamics",
                         hint="Shift the coordinates so that f(0, 0) = 0 (Assumption 2.1)")


def _slab_bounds(palm: Palm, ratio: dict, absb: dict, eps_f0: EpsValue,
                 per_slab: dict) -> list[SlabBounds]:
    """The per-slab records, in slab order."""
    slabs = []
    for s in palm.slabs:
        j = s.index
        if s.contains_origin:
            slabs.append(SlabBounds(j, ratio[j], None, eps_f0.value, 0.0))
        else:
            pf, pg = per_slab[j]
            slabs.append(SlabBounds(j, ratio[j], absb[j], pf, pg))
    return slabs


def _certified(run: _Run, ratio: dict, absb: dict, pts: PairPoints, weight: float,
               maxima: tuple, split: str, searching: bool, task) -> tuple:
    """Certified mode: eps_f0 from the origin slab's bracket; (eps_f, eps_g) the paper's split
    of the certified sups, or the certified trade-off pair (``split = "tradeoff"``).

    Returns ``(eps_f0, eps_f, eps_g, per_slab, tradeoff, split, reused, pair evaluations)``.
    """
    o, others = run.palm.origin_slab, run.others
    rmax_lo, rmax_up, amax_lo, amax_up = maxima
    eps_f0 = EpsValue(ratio[o].upper, ratio[o].lower, ratio[o].upper, "certified")
    paper = (EpsValue(_half_up(rmax_up), rmax_lo / 2, _half_up(rmax_up), "certified"),
             EpsValue(_half_up(amax_up), amax_lo / 2, _half_up(amax_up), "certified"),
             {j: (_half_up(ratio[j].upper), _half_up(absb[j].upper)) for j in others})
    if not others:
        return (eps_f0, EpsValue(0.0, 0.0, 0.0, "certified"),
                EpsValue(0.0, 0.0, 0.0, "certified"), paper[2], (), split, 0, 0)
    if split != "tradeoff":
        return (eps_f0,) + paper + ((), split, 0, 0)
    task.update("bounds: trade-off curve")
    out = _tradeoff(run, ratio, absb, pts, weight, (rmax_up, amax_up), paper, searching)
    task.advance()
    return (eps_f0,) + out


def _tradeoff(run: _Run, ratio: dict, absb: dict, pts: PairPoints, weight: float,
              maxima: tuple[float, float], paper: tuple, searching: bool) -> tuple:
    """Certified mode, ``eps_split = "tradeoff"``: the certified trade-off pair (or the paper's
    split when it cannot be certified or is no better), the curve and the per-slab pairs.

    Returns ``(eps_f, eps_g, per_slab, tradeoff, split, reused, pair evaluations)``.
    """
    progress, others = run.progress, run.others
    rmax_up, amax_up = maxima
    paper_f, paper_g, per_slab = paper
    if not searching:           # the global pair's certification is not cached
        run.tasks += 1
        run.computed += 1
    pair = (paper_f.value, paper_f.value, paper_g.value, 0) if searching else \
        certify_pair(run.palm, run.enc, run.regions, run.mx, pts, others, weight, rmax_up,
                     amax_up, run.tolerance, enclosures=run.forms)
    if pair is None:
        progress.log("bounds: the trade-off pair could not be certified within the "
                     "budget; using the paper's split of the certified sups")
        return paper_f, paper_g, per_slab, (), "paper", 0, 0
    if not searching and weight * pair[0] + pair[2] > weight * paper_f.value + paper_g.value:
        progress.log("bounds: the paper's split beats the certified trade-off "
                     "pair (its margin); using the split")
        return paper_f, paper_g, per_slab, (), "paper", 0, 0
    a, b_lo, bc, _ = pair
    if searching:     # the global pair is the paper's split of the sups
        eps_f, eps_g = paper_f, paper_g
    else:
        eps_f = EpsValue(a, a, a, "certified")
        eps_g = EpsValue(bc, b_lo, bc, "certified")
    tradeoff = trace_curve(pts, others, weight, rmax_up, amax_up)
    per_slab = {j: (a, bc) for j in others}
    reused = pair_evals = 0
    if getattr(run.opts, "per_slab_eps", False):
        reused, pair_evals = _per_slab_pairs(run, ratio, absb, pts, per_slab)
    return eps_f, eps_g, per_slab, tradeoff, "tradeoff", reused, pair_evals


def _per_slab_pairs(run: _Run, ratio: dict, absb: dict, pts: PairPoints,
                    per_slab: dict) -> tuple[int, int]:
    """Each slab's own certified pair, into ``per_slab`` where it certifies: ``(number served
    from the cache, CasADi evaluations)``.

    Each slab's own pair reads and extends that slab's cuts only: the slabs are independent
    work items, run like the brackets.
    """
    others, opts = run.others, run.opts
    ptasks = [PairTask(run.problem, run.regions[j], tuple(pts.xs[j]),
                       tradeoff_weight(opts, ratio[j].upper, absb[j].upper),
                       ratio[j].upper, absb[j].upper, run.tolerance, run.forms)
              for j in others]
    # keyed by the slab, its known points and the LP's weight and maxima
    pkeys = [sup_identity(run.content, run.palm.slabs[j], "pair", run.tolerance, run.mode,
                          [float(t.weight), float(t.amax), float(t.bmax),
                           [floats_of(x) for _, _, x in t.points]])[0]
             for j, t in zip(others, ptasks)]
    pres, _, preused = cached_map(run.executor_for, run_pair, ptasks, pkeys,
                                  ["pair"] * len(ptasks), run.cache)
    _resuming(run, preused, len(ptasks), "per-slab pair")
    run.tasks += len(ptasks)
    run.computed += len(ptasks) - preused
    pair_evals = 0
    for j, res in zip(others, pres):
        pj = res[0]
        if pj is not None:
            per_slab[j] = (pj[0], pj[2])
            pair_evals += pj[3]
    return preused, pair_evals


def _estimated(run: _Run, ratio: dict, maxima: tuple) -> tuple:
    """"sampled" and "explicit" modes: ``(eps_f0, eps_f, eps_g, per_slab)`` with the brackets
    (``maxima``: the lower and upper ends of max ratio and max ||e|| over the other slabs)."""
    palm, opts, mode, others, regions = run.palm, run.opts, run.mode, run.others, run.regions
    rmax_lo, rmax_up, amax_lo, amax_up = maxima
    o = palm.origin_slab
    if mode == "sampled":
        samp = {j: _sampled(palm, regions[j]) for j in sorted(regions)}
        f0v = samp[o][0]
        fv = max((samp[j][0] for j in others), default=0.0) / 2
        gv = max((samp[j][1] for j in others), default=0.0) / 2
        per_slab = {j: (samp[j][0] / 2, samp[j][1] / 2) for j in others}
    else:
        f0v, fv, gv = (float(v) for v in opts.eps)
        per_slab = {j: (fv, gv) for j in others}
    eps_f0 = EpsValue(f0v, ratio[o].lower, ratio[o].upper, mode)
    eps_f = EpsValue(fv, rmax_lo / 2, _half_up(rmax_up), mode)
    eps_g = EpsValue(gv, amax_lo / 2, _half_up(amax_up), mode)
    return eps_f0, eps_f, eps_g, per_slab


def _check_finite(palm: Palm, ratio: dict, absb: dict, singular: dict) -> None:
    """Certified mode: an infinite upper bound is an error, naming where it stays infinite."""
    for j in sorted(ratio):
        for kind, what, br in (("ratio", "||e||/||xbar||", ratio[j]),
                               ("abs", "||e||", absb.get(j))):
            if br is None or math.isfinite(br.upper):
                continue
            x = singular.get((j, kind))
            if x is not None:
                at = ", ".join(f"{n}={v:.8g}" for n, v in zip(palm.names, x))
                raise InputError(
                    f"the sup of {what} on slab {j} is unbounded (lower bound {br.lower:.3g}): "
                    f"the interval enclosure is still infinite on a box {TINY_BOX:g} of the "
                    f"slab's size around xbar = ({at}), which meets the slab: f is not C1 on "
                    "the closed box there",
                    field="region", hint="Consider a smaller region, away from the "
                    "singularity")
            raise InputError(
                f"the sup of {what} on slab {j} could not be bounded: the interval enclosure "
                f"is still infinite after {MAX_SPLITS} bisections (lower bound "
                f"{br.lower:.3g})", field="region",
                hint="Consider more slabs or a smaller region")


def _half_up(v: float) -> float:
    """v / 2 (exact in binary floating point, so no rounding is needed)."""
    return v / 2
