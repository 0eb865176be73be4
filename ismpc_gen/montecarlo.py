"""Monte Carlo over the certified set and the whole box: does the design hold on the real plant?

Starts are drawn with a fixed seed: half uniformly inside the certified set of initial states
``{xbar : xbar^T P xbar <= level}`` (design.json ``certificate.invariant_set``, the extension of
Remark 3.1; these starts carry their ``u(0)`` component), half uniformly over X with the paper's
``u(0) = 0``. Each start is simulated by :func:`ismpc_gen.simulate.simulate`, in parallel on an
:mod:`ismpc_gen.executor` (a local process pool, or a Dask cluster) whose work items carry the
design as its JSON bytes. The starts are all drawn here, before any item is sent, and a
simulation has no randomness: the outcomes do not depend on the executor or on the chunking.

Outcomes: ``converged`` (stayed in X x U and every state settled within 1% of its own
half-width of X by ``t_end``, never a norm across units),
``stayed`` (stayed but did not settle), ``left`` (left X x U; the time and face are kept),
``failed`` (the integrator gave up). Every start inside the certified set that leaves X x U or
fails is listed with its start, never dropped: the certificate covers the ideal sliding motion
(s = 0), so such a start means the smoothed sign's boundary layer (or explicit eps below the true
error) broke what the certificate promises for the real loop — a soundness failure of the tool's
claim, which the Monte Carlo exists to expose.
"""

from __future__ import annotations

import hashlib
import json
import math
import os
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from . import design as design_mod
from .batchsim import run_batch
from .design import Design
from .errors import InputError
from .executor import Executor, make_executor
from .progress import SILENT, Progress
from .simulate import METHODS, Plant, _c, _r, horizon_and_tolerances, simulate

OUTCOMES = ("converged", "stayed", "left", "failed")
#: The default integrator of :func:`run`: :func:`ismpc_gen.batchsim.run_batch`.
BATCH = "batch"
#: A budgeted study's first round (its steps set the count, :func:`plan_count`).
PILOT = 40
#: A budgeted study's count is a multiple of this.
COUNT_STEP = 20
#: The report's Monte Carlo: at most this many starts ...
REPORT_SAMPLES = 200
#: ... within this many integrator steps summed over its starts (about 25 s of the batch
#: integrator on two cores; ``ismpc-gen bench --only simulate`` measures the rate).
REPORT_BUDGET = 2_000_000
#: The work one sample of the sampled loop counts as, in the budget's integrator steps (the
#: budget's 25 s: 12.5 us of two cores a step). A sample (the reference step, the plant's
#: CVODES interval, the exit check) costs about the same on every plant, 295 us of two shared
#: cores measured on three_tank (200 starts of 2201 samples in 130 s), about 24 steps; a
#: sampled run's work is its samples times this (:func:`run_work`).
SAMPLE_WORK = 25
#: The confidence of the printed upper bound on the leave probability.
CONFIDENCE = 0.95


@dataclass(frozen=True, eq=False)
class MonteCarloResult:
    """All runs of one Monte Carlo study, in start order (independent of scheduling).

    Attributes
    ----------
    starts : numpy.ndarray, shape (K, N)
        ``xbar(0) = [x0; u0]`` per run.
    source : tuple of str
        ``"certified"`` (drawn inside the certified set) or ``"box"`` (drawn over X).
    inside : numpy.ndarray of bool, shape (K,)
        ``xbar(0)^T P xbar(0) <= level`` (a box start can fall inside the set too).
    outcomes : tuple of str
        One of :data:`OUTCOMES` per run.
    left_time, converged_time, sliding_time : numpy.ndarray, shape (K,)
        NaN where not applicable.
    left_bound, messages : tuple of str
    """

    design_name: str
    seed: int
    samples: int
    t_end: float
    mode: str
    starts: np.ndarray
    source: tuple[str, ...]
    inside: np.ndarray
    outcomes: tuple[str, ...]
    left_time: np.ndarray
    left_bound: tuple[str, ...]
    converged_time: np.ndarray
    sliding_time: np.ndarray
    messages: tuple[str, ...]
    has_certified_set: bool
    workers: int = 1
    seconds: float = 0.0
    time_unit: str = "s"                 # the design's (spec [units] time), for printing
    extra: dict = field(default_factory=dict)
    requested: int | None = None         # the starts drawn (``samples`` ran: a budget's cut)
    budget: int | None = None            # the step budget of the count rule, if any
    method: str = BATCH
    work: int = 0                        # integrator steps summed over the starts (run_work)
    pilot: int | None = None             # the budget's first round (pilot_count), if any

    def leave_bound(self, confidence: float = CONFIDENCE) -> dict | None:
        """How often a start drawn uniformly in the certified set may leave X x U (or fail).

        From the starts drawn in the set (source ``"certified"``): ``left`` of ``count`` left
        or failed; ``upper`` is the one-sided Clopper-Pearson bound at ``confidence`` on the
        probability (:func:`clopper_pearson_upper`). None without such starts.
        """
        sel = np.asarray(self.source) == "certified"
        n = int(sel.sum())
        if n == 0:
            return None
        k = int(np.isin(np.asarray(self.outcomes)[sel], ("left", "failed")).sum())
        return {"count": n, "left": k, "confidence": confidence,
                "upper": clopper_pearson_upper(k, n, confidence)}

    def fractions(self) -> dict:
        """Counts and fractions that stay in X x U and converge, inside vs outside the set."""
        out = {}
        inside = np.asarray(self.inside, bool)
        oc = np.asarray(self.outcomes)
        for key, sel in (("inside", inside), ("outside", ~inside), ("all", np.ones_like(inside))):
            k = int(sel.sum())
            stayed = int(np.isin(oc[sel], ("converged", "stayed")).sum())
            conv = int((oc[sel] == "converged").sum())
            out[key] = {
                "count": k, "stayed": stayed, "converged": conv,
                "stayed_fraction": None if k == 0 else stayed / k,
                "converged_fraction": None if k == 0 else conv / k,
            }
        return out

    def failures_inside(self) -> list[dict]:
        """Starts inside the certified set that left X x U or failed: soundness failures."""
        return [r for r in self._inside_rows() if r["outcome"] in ("left", "failed")]

    def slow_inside(self) -> list[dict]:
        """Starts inside the certified set that stayed but had not settled by ``t_end``.

        Not a soundness failure by itself (the certificate promises asymptotic convergence,
        not a settling time), but listed so that it is seen; consider a longer ``t_end``.
        """
        return [r for r in self._inside_rows() if r["outcome"] == "stayed"]

    def _inside_rows(self) -> list[dict]:
        rows = []
        for k in range(len(self.outcomes)):
            if self.inside[k] and self.outcomes[k] != "converged":
                rows.append({
                    "index": k, "start": [float(v) for v in self.starts[k]],
                    "outcome": self.outcomes[k], "source": self.source[k],
                    "left_time": None if math.isnan(self.left_time[k])
                    else float(self.left_time[k]),
                    "bound": self.left_bound[k] or None, "message": self.messages[k],
                })
        return rows

    @property
    def sound(self) -> bool:
        """No start inside the certified set left X x U or failed (True without a set)."""
        return not self.failures_inside()

    def lines(self) -> list[str]:
        """A human-readable summary: fractions inside/outside, then every start inside the
        certified set that did not converge (soundness failures first)."""
        fr = self.fractions()
        out = [f"{self.design_name}: {self.samples} starts (seed {self.seed}, {self.mode}, "
               f"t_end {self.t_end:g} {self.time_unit}, {self.workers} workers, "
               f"{self.seconds:.1f} s)"]
        for key in ("inside", "outside"):
            v = fr[key]
            if v["count"] == 0:
                out.append(f"  {key} the certified set: no starts")
                continue
            out.append(f"  {key} the certified set: {v['count']} starts, stayed in X x U "
                       f"{v['stayed']} ({100 * v['stayed_fraction']:.1f}%), converged "
                       f"{v['converged']} ({100 * v['converged_fraction']:.1f}%)")
        if not self.has_certified_set:
            out.append("  the design has no certified set of initial states")
        out += ["  " + t for t in (self.count_text(), self.confidence_text()) if t]
        fails = self.failures_inside()
        if fails:
            out.append(f"  SOUNDNESS FAILURE: {len(fails)} start(s) inside the certified set "
                       "left X x U or failed:")
            out += ["    " + _describe(f) for f in fails]
        slow = self.slow_inside()
        if slow:
            out.append(f"  {len(slow)} start(s) inside the certified set stayed but had not "
                       f"converged by t_end = {self.t_end:g} {self.time_unit} (consider a "
                       "longer --t-end):")
            out += ["    " + _describe(f) for f in slow]
        return out

    def count_text(self) -> str:
        """How many starts ran and why that many (a budget's cut, said with its rule)."""
        oc = self.summary()["outcomes"]
        text = (f"{self.samples} starts ran: converged {oc['converged']}, stayed (not settled) "
                f"{oc['stayed']}, left X x U {oc['left']}, failed {oc['failed']}.")
        if self.budget is not None and self.requested is not None:
            pilot = min(PILOT, self.requested) if self.pilot is None else self.pilot
            sampled = self.mode == "sampled"
            text += (f" Count rule: at most {self.requested} starts within {self.budget:,} "
                     "integrator steps"
                     + (f" (a sample of the sampled loop counts as {SAMPLE_WORK} steps)"
                        if sampled else "")
                     + f"; the first {pilot} "
                     + (f"(not {min(PILOT, self.requested)}: that many sampled starts of the "
                        "whole horizon would exceed the budget) " if pilot < min(
                            PILOT, self.requested) else "")
                     + "set the mean steps per start, and the count is what the budget "
                     f"allows at that mean, a multiple of {COUNT_STEP} (steps are counted, "
                     "not timed, so the count is the same on every machine).")
        return text

    def confidence_text(self) -> str:
        """The Clopper-Pearson statement on leaving from the certified set (empty without
        starts drawn in it)."""
        b = self.leave_bound()
        if b is None:
            return ""
        return (f"Of the {b['count']} starts drawn uniformly in the certified set, {b['left']} "
                f"left X x U or failed: with {100 * b['confidence']:g}% confidence, a start "
                f"drawn uniformly in the set leaves with probability at most "
                f"{100 * b['upper']:.3g}% (one-sided Clopper-Pearson bound"
                + (f"; the rule of three gives 3/{b['count']} = {300 / b['count']:.3g}%)"
                   if b["left"] == 0 else ")") + ".")

    def summary(self) -> dict:
        """The ``montecarlo.json`` tree (no timings): starts and fractions to 9 significant
        digits, integrated times to ``simulate.COMPUTED_DIGITS`` (above the integrator's
        noise, so that a last-ulp difference of the BLAS or libm changes no byte)."""
        fr = self.fractions()
        for part in fr.values():
            for key in ("stayed_fraction", "converged_fraction"):
                part[key] = _r(part[key])
        fails, slow = self.failures_inside(), self.slow_inside()
        for row in fails + slow:
            row["start"] = [_r(v) for v in row["start"]]
            row["left_time"] = _c(row["left_time"], self.t_end)
        conv = self.converged_time[np.isfinite(self.converged_time)]
        bound = self.leave_bound()
        return {
            "design": self.design_name, "seed": self.seed, "samples": self.samples,
            "t_end": _r(self.t_end), "mode": self.mode,
            "certified_set": self.has_certified_set,
            "fractions": fr,
            "outcomes": {k: int(sum(o == k for o in self.outcomes)) for k in OUTCOMES},
            "soundness_failures": fails,
            "not_converged_inside": slow,
            "converged_time": None if conv.size == 0 else {
                "median": _c(np.median(conv), self.t_end), "max": _c(np.max(conv), self.t_end)},
            "method": self.method, "requested": self.requested, "budget": self.budget,
            "leave_bound": None if bound is None else {**bound, "upper": _r(bound["upper"], 4)},
        }


def clopper_pearson_upper(k: int, n: int, confidence: float = CONFIDENCE) -> float:
    """One-sided Clopper-Pearson upper bound on a probability seen ``k`` times in ``n`` trials.

    The ``confidence`` quantile of Beta(k + 1, n - k); for ``k = 0`` it is
    ``1 - (1 - confidence)^(1/n)``, close to the rule of three's ``3 / n`` at 95%.

    Examples
    --------
    >>> round(clopper_pearson_upper(0, 100), 6)
    0.029513
    """
    if not 0 <= k <= n or n < 1:
        raise ValueError(f"need 0 <= k <= n and n >= 1, got k={k}, n={n}")
    if k == n:
        return 1.0
    from scipy.stats import beta

    return float(beta.ppf(confidence, k + 1, n - k))


def _describe(f: dict) -> str:
    start = ", ".join(f"{v:.6g}" for v in f["start"])
    text = f"#{f['index']} [{start}]: {f['outcome']}"
    if f["left_time"] is not None:
        text += f" at t={f['left_time']:.6g} s ({f['bound']})"
    if f["outcome"] == "failed":
        text += f" - {f['message']}"
    return text


def draw_starts(design: Design, samples: int, seed: int = 0
                ) -> tuple[np.ndarray, tuple[str, ...]]:
    """Deterministic starts: half uniform in the certified set (over xbar), half uniform over X.

    The sources alternate (box, certified, box, ...), each drawn from its own stream of the
    seed, so the first K starts of a larger study are the K starts of a smaller one (the
    report's count rule, :func:`plan_count`, relies on it). Without a certified set every
    start is drawn over X. Box starts have ``u(0) = 0``. Returns ``(starts (K, N), source per
    start)``.
    """
    if samples < 1:
        raise InputError(f"samples must be at least 1, got {samples}", field="--samples")
    directions, radii, boxes = (np.random.default_rng(q)
                                for q in np.random.SeedSequence(seed).spawn(3))
    n, N = design.n, design.N
    inv = design.invariant_set
    cert = (np.arange(samples) % 2 == 1) if inv is not None else np.zeros(samples, bool)
    k_cert = int(cert.sum())
    starts = np.zeros((samples, N))
    if k_cert:
        P = np.array(inv.P, float)
        L = np.linalg.cholesky((P + P.T) / 2)
        y = directions.standard_normal((k_cert, N))
        y /= np.linalg.norm(y, axis=1, keepdims=True)
        y *= (radii.random(k_cert) ** (1.0 / N) * (1.0 - 1e-9))[:, None]
        # one row at a time: a start does not depend on how many are drawn (LAPACK's blocking)
        starts[cert] = np.sqrt(inv.level) * np.array([np.linalg.solve(L.T, r) for r in y])
    k_box = samples - k_cert
    starts[~cert, :n] = design.lower[:n] + boxes.random((k_box, n)) * (
        design.upper[:n] - design.lower[:n])
    return starts, tuple("certified" if c else "box" for c in cert)


def inside_certified_set(design: Design, starts: np.ndarray) -> np.ndarray:
    """``xbar^T P xbar <= level`` per row (all False without a certified set)."""
    inv = design.invariant_set
    starts = np.atleast_2d(np.asarray(starts, float))
    if inv is None:
        return np.zeros(len(starts), bool)
    P = np.array(inv.P, float)
    return np.einsum("ki,ij,kj->k", starts, P, starts) <= inv.level


# ----------------------------------------------------------------------------- workers

_WORKER: dict = {}


@dataclass(frozen=True)
class _Chunk:
    """One work item: consecutive starts ``(index, xbar0)`` and everything to simulate them."""

    design_json: bytes
    digest: str          # sha256 of design_json: the per-process cache key
    options: dict
    starts: tuple[tuple[int, tuple[float, ...]], ...]


def _worker_state(chunk: _Chunk) -> tuple[Design, Plant]:
    """The design and plant of ``chunk``, built once per process and design."""
    if _WORKER.get("digest") != chunk.digest:
        design = design_mod.from_dict(json.loads(chunk.design_json))
        _WORKER.clear()
        _WORKER.update(digest=chunk.digest, design=design, plant=Plant(design))
    return _WORKER["design"], _WORKER["plant"]


def _run_chunk(chunk: _Chunk) -> list[tuple]:
    """``(index, outcome, left time, face, converged time, sliding time, message, steps)``
    per start of the chunk: all at once by :func:`ismpc_gen.batchsim.run_batch` (method
    ``"batch"``), a start it hands back and every start of another method by
    :func:`ismpc_gen.simulate.simulate`."""
    d, plant = _worker_state(chunk)
    opts = dict(chunk.options)
    method = opts.pop("method")
    out: dict[int, tuple] = {}
    todo = list(chunk.starts)
    if method == BATCH and opts["mode"] == "continuous":
        t_end, _, tol = horizon_and_tolerances(d, opts["t_end"], opts["x_tol"],
                                               opts["s_tol"], 1e-8, 1e-10)
        rows = run_batch(d, plant, np.array([xb for _, xb in todo], float), t_end, tol)
        for (k, _), r in zip(todo, rows):
            if r.outcome != "limit":
                out[k] = (k, r.outcome, r.left_time, r.left_bound, r.converged_time,
                          r.sliding_time, r.message, r.steps)
        todo = [(k, xb) for k, xb in todo if k not in out]
    for k, xb in todo:
        out[k] = (k, *_simulate_one(d, plant, np.asarray(xb, float), opts,
                                    "LSODA" if method == BATCH else method))
    return [out[k] for k, _ in chunk.starts]


def _simulate_one(d: Design, plant: Plant, xb: np.ndarray, opts: dict, method: str) -> tuple:
    """One start by :func:`ismpc_gen.simulate.simulate`, classified as a chunk row."""
    try:
        r = simulate(d, xb[:d.n], u0=xb[d.n:], plant=plant, method=method, **opts)
    except Exception as exc:  # an integrator crash is an outcome, not a reason to stop
        return ("failed", math.nan, "", math.nan, math.nan, f"{type(exc).__name__}: {exc}", 0)
    if r.status == "failed":
        oc = "failed"
    elif r.left_region is not None:
        oc = "left"
    elif r.converged_time is not None:
        oc = "converged"
    else:
        oc = "stayed"
    lt = r.left_region["time"] if r.left_region else math.nan
    lb = r.left_region["bound"] if r.left_region else ""
    ct = math.nan if r.converged_time is None else r.converged_time
    st = math.nan if r.sliding_time is None else r.sliding_time
    return (oc, lt, lb, ct, st, r.message, run_work(r.stats))


def run_work(stats: dict) -> int:
    """The work of one run, in the budget's integrator steps: a continuous run's steps, a
    sampled run's samples times :data:`SAMPLE_WORK` (counts, the same on every machine)."""
    return int(stats.get("steps", 0)) + SAMPLE_WORK * int(stats.get("samples", 0))


def predicted_work(design: Design, mode: str, t_end: float,
                   sample_time: float | None = None) -> int | None:
    """A run's work before it runs, where it is known: a sampled run of ``t_end`` takes at
    most ``round(t_end / dt) + 1`` samples (it stops earlier only when it leaves X x U), so at
    most that times :data:`SAMPLE_WORK`; None for the continuous mode (its steps depend on
    the trajectory)."""
    if mode != "sampled":
        return None
    dt = float(design.sample_time if sample_time is None else sample_time)
    if not (math.isfinite(dt) and dt > 0 and math.isfinite(t_end)):
        return None
    return (int(round(float(t_end) / dt)) + 1) * SAMPLE_WORK


def default_workers() -> int:
    """The cores available to this process."""
    try:
        return max(1, len(os.sched_getaffinity(0)))
    except AttributeError:  # pragma: no cover - not Linux
        return max(1, os.cpu_count() or 1)


def pilot_count(requested: int, budget: int, per_start: int | None = None) -> int:
    """The first round of a budgeted study: :data:`PILOT` starts (all ``requested`` when
    fewer), or, when a start's predicted work ``per_start`` (:func:`predicted_work`, an upper
    bound) says that many would take more than the ``budget``, as many as it allows, a
    multiple of :data:`COUNT_STEP` and at least one step of it.

    Examples
    --------
    >>> pilot_count(200, 2_000_000)
    40
    >>> pilot_count(200, 2_000_000, 1001 * 25)
    40
    >>> pilot_count(200, 2_000_000, 2201 * 25)
    20
    """
    first = min(PILOT, requested)
    if per_start is None or per_start <= 0:
        return first
    fits = int(budget // per_start) // COUNT_STEP * COUNT_STEP
    return min(first, max(COUNT_STEP, fits))


def plan_count(pilot_work: int, pilot_count: int, requested: int, budget: int) -> int:
    """The number of starts a budgeted study runs: a function of deterministic counts only.

    ``pilot_work`` is the integrator steps the first ``pilot_count`` starts took (a count,
    the same on every machine, unlike seconds); at that mean per start, as many starts as the
    ``budget`` of steps allows, rounded down to a multiple of :data:`COUNT_STEP`, at least the
    pilot's and at most ``requested``.

    Examples
    --------
    >>> plan_count(40 * 5000, 40, 200, 2_000_000)
    200
    >>> plan_count(40 * 25000, 40, 200, 2_000_000)
    80
    >>> plan_count(40 * 10**6, 40, 200, 2_000_000)
    40
    """
    if pilot_count >= requested or pilot_work <= 0:
        return requested
    fits = int(budget * pilot_count // pilot_work) // COUNT_STEP * COUNT_STEP
    return max(pilot_count, min(requested, fits))


def run(design: Design, *, samples: int = 1000, seed: int = 0, workers: int | None = None,
        t_end: float | None = None, mode: str = "continuous", sample_time: float | None = None,
        x_tol: float | None = None, s_tol: float | None = None, starts: np.ndarray | None = None,
        method: str = BATCH, budget: int | None = None, progress: Progress = SILENT,
        executor: Executor | None = None) -> MonteCarloResult:
    """Simulate many starts in parallel and classify each (stays in X x U? converges?).

    Parameters
    ----------
    design : Design
    samples : int
        Number of starts (ignored when ``starts`` is given); with ``budget``, the most.
    seed : int
        Seed of :func:`draw_starts`.
    workers : int, optional
        Processes; all available cores by default. ``1`` runs in this process.
    executor : Executor, optional
        An :class:`~ismpc_gen.executor.Executor` to run the simulations on instead (e.g. a
        :class:`~ismpc_gen.executor.DaskExecutor`); it is not closed here. Overrides
        ``workers``, as does an engine installed by :func:`ismpc_gen.executor.using`. The
        result is the same from every executor.
    t_end, mode, sample_time, x_tol, s_tol
        Passed to :func:`ismpc_gen.simulate.simulate`; ``t_end`` defaults to
        :func:`ismpc_gen.simulate.default_horizon` (the design's certified decay, in its time
        unit). Starts are deviations from the equilibrium of a design that has one.
    method : str
        ``"batch"`` (default): the continuous mode's starts of a work item integrated all at
        once (:mod:`ismpc_gen.batchsim`, a start it hands back by LSODA); or a
        :func:`ismpc_gen.simulate.simulate` method (LSODA, Radau, BDF) per start.
        ``tests/test_montecarlo.py`` checks that batch and per-start outcomes agree.
    budget : int, optional
        Integrator steps (summed over the starts; a sample of the sampled mode counts as
        :data:`SAMPLE_WORK`, :func:`run_work`) the study may take: the first
        :func:`pilot_count` starts run (:data:`PILOT`, fewer when a sampled start's predicted
        work would not fit), then :func:`plan_count` sets the count from their steps. A count
        of steps, not of seconds, so the count is the same on every machine.
    starts : array (K, N), optional
        Explicit starts ``[x0; u0]`` instead of drawn ones (source ``"given"``).
    progress : Progress
        One task advanced per finished run.

    Returns
    -------
    MonteCarloResult
    """
    starts, source = _starts(design, samples, seed, starts)
    K = len(starts)
    workers = default_workers() if workers is None else int(workers)
    if workers < 1:
        raise InputError(f"workers must be at least 1, got {workers}", field="--workers")
    if method not in (BATCH, *METHODS):
        raise InputError(f"unknown method {method!r}; expected one of "
                         f"{', '.join((BATCH, *METHODS))}", field="method")
    if t_end is None:
        from .simulate import default_horizon

        t_end = default_horizon(design, 0.01 if x_tol is None else float(x_tol))[0]
    options = {"t_end": float(t_end), "mode": mode, "sample_time": sample_time,
               "x_tol": x_tol, "s_tol": s_tol, "method": method, "physical": False}
    design_json = design.to_json()
    digest = hashlib.sha256(design_json).hexdigest()
    tasks = [(k, tuple(float(v) for v in starts[k])) for k in range(K)]
    t0 = time.perf_counter()
    ex = executor if executor is not None else make_executor(workers, items=K)
    slots = int(getattr(ex, "workers", None) or workers)
    rows: dict[int, tuple] = {}
    plan = K
    with progress.task(f"Monte Carlo {design.name}: {K} starts", total=K) as task:
        first = K if budget is None else pilot_count(
            K, int(budget), predicted_work(design, mode, float(t_end), sample_time))
        for part in (tasks[:first], tasks[first:]):
            if budget is not None and part and part[0][0] == first:
                plan = plan_count(sum(r[7] for r in rows.values()), first, K, int(budget))
                task.advance(K - plan)
                part = part[:plan - first]
            chunks = [_Chunk(design_json, digest, options, c)
                      for c in _chunked(part, slots, method)]
            for ch, result in zip(chunks, ex.map(_run_chunk, chunks)):   # in chunk order
                for row in result:
                    rows[row[0]] = row
                task.advance(len(ch.starts))
    seconds = time.perf_counter() - t0
    ordered = [rows[k] for k in range(plan)]
    return MonteCarloResult(
        time_unit=design.time, design_name=design.name, seed=int(seed), samples=plan,
        t_end=float(t_end), mode=mode,
        starts=starts[:plan], source=tuple(source[:plan]),
        inside=inside_certified_set(design, starts[:plan]),
        outcomes=tuple(r[1] for r in ordered),
        left_time=np.array([r[2] for r in ordered], float),
        left_bound=tuple(r[3] for r in ordered),
        converged_time=np.array([r[4] for r in ordered], float),
        sliding_time=np.array([r[5] for r in ordered], float),
        messages=tuple(r[6] for r in ordered),
        has_certified_set=design.invariant_set is not None,
        workers=slots, seconds=seconds, requested=K, budget=budget, method=method,
        work=int(sum(r[7] for r in ordered)), pilot=None if budget is None else first,
    )


def _starts(design: Design, samples: int, seed: int, starts) -> tuple[np.ndarray, tuple]:
    """The study's starts and their sources: ``starts`` as given, else drawn."""
    if starts is None:
        return draw_starts(design, samples, seed)
    starts = np.atleast_2d(np.asarray(starts, float))
    if starts.shape[1] != design.N:
        raise InputError(f"starts must have {design.N} columns (x and u), got "
                         f"{starts.shape[1]}", field="starts")
    return starts, ("given",) * len(starts)


def _chunked(tasks: list, slots: int, method: str) -> list[tuple]:
    """Work items: for the batch integrator one per slot (a batch's cost is nearly that of
    its slowest start, so fewer, larger batches), else up to 25 starts each."""
    K = len(tasks)
    if method == BATCH:
        size = max(1, -(-K // slots))
    else:
        size = max(1, min(25, K // (slots * 8) or 1))
    return [tuple(tasks[j:j + size]) for j in range(0, K, size)]


def summary_bytes(mc: MonteCarloResult) -> bytes:
    """Canonical ``montecarlo.json`` bytes (sorted keys, no timings)."""
    return (json.dumps(mc.summary(), sort_keys=True, indent=1, allow_nan=False)
            + "\n").encode("ascii")


def write_outputs(mc: MonteCarloResult, design: Design, outdir: str | Path) -> dict[str, Path]:
    """Write ``montecarlo.json``, ``montecarlo.csv`` (one row per start) and the scatter plot.

    Returns ``{"summary": path, "table": path, "scatter": path}``.
    """
    from . import plots

    out = Path(outdir)
    out.mkdir(parents=True, exist_ok=True)
    paths = {"summary": out / "montecarlo.json", "table": out / "montecarlo.csv",
             "scatter": out / "montecarlo.png"}
    paths["summary"].write_bytes(summary_bytes(mc))
    names = list(design.states) + list(design.inputs)
    lines = [",".join(["index", *names, "source", "inside", "outcome", "left_time", "bound",
                       "converged_time", "sliding_time"])]
    # starts (drawn through LAPACK: last-ulp noise only) to 9 significant digits, the
    # integrated times to simulate.COMPUTED_DIGITS, which stay above the integrator's noise
    def num(v):
        return "" if math.isnan(v) else repr(_c(v, mc.t_end))

    for k in range(mc.samples):
        lines.append(",".join([str(k), *[repr(_r(v)) for v in mc.starts[k]], mc.source[k],
                               str(bool(mc.inside[k])).lower(), mc.outcomes[k],
                               num(mc.left_time[k]), mc.left_bound[k],
                               num(mc.converged_time[k]), num(mc.sliding_time[k])]))
    paths["table"].write_text("\n".join(lines) + "\n", encoding="ascii")
    plots.plot_montecarlo(mc, design, paths["scatter"])
    return paths
