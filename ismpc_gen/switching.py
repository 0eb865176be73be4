"""The switching terms gamma and delta, chosen for the implemented loop at the spec's sample time.

Theorem 2 and Lemma 1 do not contain ``gamma`` (the gain of the unit-vector term) nor ``delta``
(the smoothing of the sign, ``s/(||s|| + delta)``); they enter only Theorem 1 (any ``gamma > 0``
reaches the surface) and the certificate of the loop the generated code runs
(:mod:`ismpc_gen.implemented`). So once the ideal-loop design is found, the pair is free: this
module picks it to make :func:`ismpc_gen.implemented.at_sample_time` hold at the spec's sample
time with the largest certified level, else to make the largest certified sample time as large
as possible. A key the spec (or an override) sets is never changed: a given ``gamma`` or
``delta`` is the only candidate along its axis.

Candidates come from the record, not from fixed numbers: with ``c`` the ideal-loop level and
``e = ||P^1/2 R2 S_u^-1||``, ``s_cap = sqrt(c)/e`` is the size of ``s`` at which the boundary
layer alone fills the certified set (``rho = sqrt(c)``), and ``s_cap/dt`` the rate that moves
``s`` that far in one sample. ``delta`` is tried on a log grid around ``s_cap`` and ``gamma``
around ``s_cap/dt`` (both scale with S, as the argument does); the best grid point is then
refined by a pattern search in log coordinates. When no candidate holds at ``dt``, the
candidates are compared on a ladder of smaller sample times ``dt/4^j`` (only those certified in
the continuous-time limit, which :func:`~ismpc_gen.implemented.max_sample_time` requires), and
the best is refined on :func:`~ismpc_gen.implemented.max_sample_time`; when no rung holds (only
the limit dt -> 0 is certified), the record's pair is kept, as when not even that limit holds.

Cost: :func:`~ismpc_gen.implemented.loop_data` once per design (the caller's), then one
:func:`~ismpc_gen.implemented.at_sample_time` per candidate. Deterministic: the candidates and
their order depend only on the record. Pure numpy (no solver).
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass, replace

import numpy as np

from . import implemented

#: delta grid: s_cap * 10^(e/2) for e in this range (1e-8 .. 10 s_cap).
DELTA_EXPONENTS = tuple(range(-16, 3))
#: gamma grid: (s_cap/dt) * 10^(e/2) for e in this range (1e-7 .. 3 s_cap/dt).
GAMMA_EXPONENTS = tuple(range(-14, 2))
#: The ladder of smaller sample times dt / LADDER^j, j = 1 .. LADDER_STEPS (down to ~1e-12 dt).
LADDER, LADDER_STEPS = 4.0, 20
#: Rungs of that ladder for the sampled-data ``P_d``: its multipliers were solved at the spec's
#: sample time, and every rung compares every candidate (measured: 20 rungs of 320 pairs took
#: most of attitude_tanh's 25-slab design, none holding).
LADDER_STEPS_SAMPLED = 3
#: Pattern-search steps (log10 units) after the grid.
REFINE_STEPS = (0.25, 0.125, 0.0625)


@dataclass(frozen=True)
class Choice:
    """The (gamma, delta) chosen and what the implemented-loop certificate says with them."""

    gamma: float
    delta: float
    dt: float                  # the spec's sample time
    holds: bool                # certified at dt
    level: float               # the certified level at dt (0 when it does not hold)
    max_dt: float              # the largest certified sample time found (0: not even dt -> 0)
    continuous: bool           # certified in the continuous-time limit dt -> 0
    reason: str                # why it does not hold at dt ('' when it does)
    tried: int                 # (gamma, delta) pairs evaluated
    held: int                  # of which held at dt
    searched: tuple[str, ...]  # the keys searched ("gamma", "delta"); the others were given
    lyapunov: str = "theorem2"  # the argument's Lyapunov matrix (implemented.LYAPUNOV)

    @property
    def sampling_limited(self) -> bool:
        """Fails at dt but holds for some smaller sample time (or as dt -> 0): the loop is too
        fast for the sample time, not too perturbed for the boundary layer."""
        return not self.holds and self.continuous

    def text(self) -> str:
        """The attempt row's result column."""
        pair = f"gamma {self.gamma:.4g}, delta {self.delta:.4g}" + (
            ", sampled-data P_d" if self.lyapunov == "sampled" else "")
        how = (f"{'searched ' + ' and '.join(self.searched) if self.searched else 'given'}: "
               f"{self.tried} tries, {self.held} hold at dt")
        if self.holds:
            return (f"implemented loop holds at dt {self.dt:g} s: level {self.level:.4g}, "
                    f"max dt {self.max_dt:.4g} s ({pair}; {how})")
        top = f"max dt {self.max_dt:.4g} s" if self.max_dt > 0 else "not even as dt -> 0"
        return (f"implemented loop not certified at dt {self.dt:g} s: {top} ({pair}; {how}): "
                f"{self.reason}")


class _Eval:
    """at_sample_time on (gamma, delta), memoised (the pattern search revisits points)."""

    def __init__(self, k: implemented.LoopData):
        self.k = k
        self.memo: dict[tuple[float, float, float], implemented.LoopLevel] = {}
        self.pairs: set[tuple[float, float]] = set()

    def __call__(self, g: float, d: float, dt: float) -> implemented.LoopLevel:
        key = (g, d, dt)
        if key not in self.memo:
            self.pairs.add((g, d))
            self.memo[key] = implemented.at_sample_time(replace(self.k, gamma=g, delta=d), dt)
        return self.memo[key]

    def max_dt(self, g: float, d: float, start: float) -> float:
        self.pairs.add((g, d))
        return implemented.max_sample_time(replace(self.k, gamma=g, delta=d), start)

    def held(self, dt: float) -> int:
        """How many pairs hold at ``dt``."""
        return sum(lv.holds for (_, _, t), lv in self.memo.items() if t == dt)


def _round(v: float) -> float:
    """4 significant digits: readable in the spec and the report, and deterministic."""
    return float(f"{v:.4g}")


def _axis(given: float | None, unit: float, exps) -> list[float]:
    if given is not None:
        return [float(given)]
    return [_round(unit * 10.0 ** (e / 2.0)) for e in exps]


def scales(k: implemented.LoopData, dt: float) -> tuple[float, float]:
    """``(s_cap, s_cap / dt)``: the units of delta and gamma (module docstring)."""
    s_cap = math.sqrt(max(k.c, 0.0)) / max(k.e_norm, 1e-300)
    if not math.isfinite(s_cap) or s_cap <= 0.0:
        s_cap = 1.0
    return s_cap, s_cap / dt


def _refine(ev: _Eval, start: tuple[float, float], free: tuple[bool, bool], score):
    """Pattern search in log10(gamma), log10(delta) from ``start``: moves to the best of the
    axis neighbours while ``score`` improves, then halves the step."""
    best, bs = start, score(*start)
    for step in REFINE_STEPS:
        moved = True
        while moved:
            moved = False
            nbrs = []
            for ax in (0, 1):
                if not free[ax]:
                    continue
                for sgn in (1.0, -1.0):
                    p = list(best)
                    p[ax] = _round(p[ax] * 10.0 ** (sgn * step))
                    nbrs.append(tuple(p))
            for p in nbrs:
                s = score(*p)
                if s > bs:
                    best, bs, moved = p, s, True
    return best, bs


def choose(k: implemented.LoopData, dt: float, *, gamma: float | None = None,
           delta: float | None = None) -> Choice:
    """The (gamma, delta) for the implemented loop at ``dt`` (module docstring).

    ``gamma``/``delta``: a value the spec sets (kept as the only candidate), or None (searched).
    """
    dt = float(dt)
    s_cap, g_unit = scales(k, dt)
    gs = _axis(gamma, g_unit, GAMMA_EXPONENTS)
    ds = _axis(delta, s_cap, DELTA_EXPONENTS)
    free = (gamma is None, delta is None)
    searched = tuple(n for n, f in zip(("gamma", "delta"), free) if f)
    ev = _Eval(k)
    cands = [(g, d) for g in gs for d in ds]
    at_dt = {p: ev(*p, dt) for p in cands}
    held = sum(lv.holds for lv in at_dt.values())

    def level_at(t):
        def score(g, d):
            lv = ev(g, d, t)
            return lv.level if lv.holds else 0.0
        return score

    if held:
        top = max(cands, key=lambda p: (at_dt[p].level if at_dt[p].holds else -1.0))
        (g, d), _ = _refine(ev, top, free, level_at(dt))
        lv = ev(g, d, dt)
        return Choice(g, d, dt, True, lv.level, ev.max_dt(g, d, dt), True, "", len(ev.pairs),
                      ev.held(dt), searched)
    # nothing holds at dt: the largest certified sample time instead
    # Theorem 2's P: the ladder needs the limit dt -> 0; the sampled-data P_d says nothing of
    # that limit (implemented.at_sample_time), so every candidate is compared on the ladder
    cont = cands if k.solved_at is not None else [p for p in cands if ev(*p, 0.0).holds]
    if not cont:
        g, d = _fallback(k, gamma, delta, cands)
        lv = ev(g, d, dt)
        return Choice(g, d, dt, False, 0.0, 0.0, False, lv.reason, len(ev.pairs), 0, searched)
    top, t_top = cont[0], 0.0
    for j in range(1, (LADDER_STEPS if k.solved_at is None else LADDER_STEPS_SAMPLED) + 1):
        t = dt / LADDER ** j
        ok = [p for p in cont if ev(*p, t).holds]
        if ok:
            top = max(ok, key=lambda p: ev(*p, t).level)
            t_top = t
            break
    if t_top == 0.0:
        # certified only in the limit dt -> 0 (no rung down to dt / 4^20 holds; the step's
        # rounding dominates at every one): that limit's best pair is no better at any real
        # sample time and was measured at gamma = 1e4, delta = 3e-8 (dc_motor), a boundary
        # layer of rate 3e11/s that no simulation of the report integrates; keep the record's
        g, d = _fallback(k, gamma, delta, cands)
        lv = ev(g, d, dt)
        return Choice(g, d, dt, False, 0.0, 0.0, k.solved_at is None, lv.reason, len(ev.pairs),
                      0, searched)
    memo_dt: dict[tuple[float, float], float] = {}

    def reach(g, d):
        if (g, d) not in memo_dt:
            memo_dt[(g, d)] = ev.max_dt(g, d, t_top)
        return memo_dt[(g, d)]

    (g, d), best_dt = _refine(ev, top, free, reach)
    lv = ev(g, d, dt)
    return Choice(g, d, dt, False, 0.0, best_dt, True, lv.reason, len(ev.pairs), 0, searched)


def _fallback(k, gamma, delta, cands) -> tuple[float, float]:
    """Nothing is certified even as dt -> 0: keep the record's pair (the given or default
    values) so the search changes nothing it cannot justify."""
    return (float(k.gamma) if gamma is None else float(gamma),
            float(k.delta) if delta is None else float(delta))


def for_record(tree: dict, given: tuple[str, ...] = (), lyapunov: str = "theorem2") -> Choice:
    """:func:`choose` on a design.json tree; the keys in ``given`` keep the tree's value.
    ``lyapunov``: the argument's Lyapunov matrix (``"sampled"``: the tree's
    ``certificate.sampled_lyapunov``)."""
    k = implemented.loop_data(tree, lyapunov=lyapunov)
    gains = tree["gains"]
    got = choose(k, float(gains["sample_time"]),
                 gamma=float(gains["gamma"]) if "gamma" in given else None,
                 delta=float(gains["delta"]) if "delta" in given else None)
    return replace(got, lyapunov=lyapunov)


def tune(syn, given: tuple[str, ...] = (), lyapunov=None):
    """``(synthesis with the chosen gamma/delta, Choice)`` for a
    :class:`~ismpc_gen.synthesis.Synthesis`; its record is built as the design stage builds it
    (:func:`ismpc_gen.assemble.from_synthesis`), so the certificate chosen for is the one stored.
    A design without a certified set, or whose record cannot be derived, is returned unchanged
    with ``None``.

    ``lyapunov(tree)``: when Theorem 2's ``P`` does not certify the implemented loop at the
    spec's sample time, candidate sampled-data ``P_d`` for the record (the synthesis stage's
    solve, :mod:`ismpc_gen.synthesis.sampled`; empty when there is none). The design keeps the
    first whose argument holds at that sample time, else the one that certifies the largest
    sample time if that beats Theorem 2's."""
    from .assemble import from_synthesis  # lazily: it needs the checker's derivations

    if syn.invariant_set is None:
        return syn, None
    try:
        tree = from_synthesis(syn).data
        choice = for_record(tree, given)
    except (KeyError, ValueError, TypeError, IndexError, np.linalg.LinAlgError):
        return syn, None
    base = replace(syn, gamma=choice.gamma, delta=choice.delta)
    if choice.holds or lyapunov is None:
        return base, choice
    best, best_choice = base, choice
    for sl in lyapunov(tree):           # candidates, in the solver's order
        with_pd = replace(syn, sampled_lyapunov=sl)
        try:
            got = for_record(from_synthesis(with_pd).data, given, lyapunov="sampled")
        except (KeyError, ValueError, TypeError, IndexError, np.linalg.LinAlgError):
            continue
        if got.holds:
            return replace(with_pd, gamma=got.gamma, delta=got.delta), got
        if got.max_dt > best_choice.max_dt:
            best, best_choice = replace(with_pd, gamma=got.gamma, delta=got.delta), got
        if got.max_dt == 0.0:
            # nothing certified at any sample time tried: the smaller decays are for a loop
            # at the margin (measured: attitude_tanh's 25 slabs spent minutes on them)
            break
    return best, best_choice


# ----------------------------------------------------------------------------- in the search

#: Lemma 1 speed limits the search retries with when the implemented loop is too fast for the
#: sample time: these fractions of 1/dt (the Lemma 1 ``speed_limit`` bounds every closed-loop
#: eigenvalue's modulus, in 1/s), only those below the design's fastest eigenvalue, at most
#: ``SPEED_TRIES`` of them, fastest first.
SPEED_FRACTIONS = (0.5, 0.2, 0.1, 0.05, 0.02)
SPEED_TRIES = 3


def speed_limits(fastest: float, dt: float) -> list[float]:
    """The retry speed limits (3 significant digits) for a design whose fastest closed-loop
    eigenvalue is ``fastest``, at sample time ``dt``."""
    out = [float(f"{f / dt:.3g}") for f in SPEED_FRACTIONS]
    return [r for r in out if r < fastest][:SPEED_TRIES]


def settle(designs, *, size, given: tuple[str, ...], note, retry=None, lyapunov=None):
    """The design the search returns, chosen for the implemented loop.

    ``designs``: the ideal-loop designs found (each is tuned by :func:`tune`, one ``note(syn,
    choice, seconds)`` per design for the attempt table); ``size``: the search's ranking of
    the ideal loop (larger is better). A design whose implemented loop holds at the spec's
    sample time is preferred (the largest ``size`` among them); otherwise, when the best one
    is limited by the sample time (:attr:`Choice.sampling_limited`) and ``retry`` is given,
    ``retry(syn, speed)`` gives the designs of Lemma 1 with that speed limit on ``syn``'s
    partition, for each of
    :func:`speed_limits`, until one holds. When none holds, the best ideal-loop design (the
    largest ``size``, as without this stage) with its pair that maximises the largest certified
    sample time.
    """
    def tuned(batch):
        out = []
        for syn in batch:
            t0 = time.perf_counter()
            syn2, ch = tune(syn, given, lyapunov)
            note(syn2, ch, time.perf_counter() - t0)
            out.append((syn2, ch))
        return out

    def pick(pairs):
        ok = [p for p in pairs if p[1] is not None and p[1].holds]
        return max(ok, key=lambda p: size(p[0]))[0] if ok else None

    pairs = tuned(designs)
    got = pick(pairs)
    if got is not None:
        return got
    best, ch = max(pairs, key=lambda p: size(p[0]))
    # the nominal loop's Euler step unstable at dt is a loop too fast for it, however the
    # argument fails
    fast = ch is not None and 0.0 < float(best.euler_dt) < ch.dt
    if retry is None or ch is None or not (ch.sampling_limited or fast):
        return best
    for speed in speed_limits(float(best.max_speed), ch.dt):
        got = pick(tuned(retry(best, speed)))
        if got is not None:
            return got
    return best
