"""The design search (docs/design-search.md, "Design search"): the eps points of the certified line
(:data:`EPS_POINTS`, :func:`eps_candidates`), the Lemma 1 variants and input speeds per
partition (:func:`search_partition`), the Young-weight scan (:data:`YOUNG_GRID`,
:func:`young_search`), the adaptive refinement where the binding Theorem 2 LMI is
(:func:`refine`, :func:`refined_partition`), and the settling of gamma, delta and the speed
for the implemented loop; deterministic for a given spec (:func:`search`)."""

from __future__ import annotations

import time
from dataclasses import replace

import numpy as np

from .. import options as _opt
from ..bounds import Bounds
from ..cells import cell_count
from ..progress import Progress
from . import lemma1, theorem2
from .certificate import assemble
from .diagnostics import (
    RECHECK_FAILED,
    REFINEMENT_STOPPED,
    closest,
    escalation,
    infeasible,
    off_theta,
    refinement_futile,
)
from .records import Attempt, ClosestMiss, Options, Synthesis
from .scaling import Context, context, eps_per_slab, euler_dt, phys_K
from .sdp import Solver

#: Points t of the certified (eps_f, eps_g) line per slab: (t R_j, (1 - t) A_j) with R_j, A_j
#: the certified sups of ||e||/||xbar|| and ||e||; t = 1/2 is the paper's split (eq. norm11).
EPS_POINTS: tuple[float, ...] = (0.5, 0.25, 0.75, 0.1, 0.9, 0.03, 0.97)
#: Young weights mu of Theorem 2's cross-term bounds (:func:`ismpc_gen.certify.theorem2_blocks`)
#: the search tries when the printed mu = 1 fails on every eps point: these first (in order,
#: stopping at the first feasible), then half and twice the two best (:func:`young_search`).
#: Measured: with a fixed mu per search, Van der Pol's eps margin went 1.23 (mu = 1) -> 2.17
#: (mu = 8), infeasible at 16. With the scan dc_motor and pendulum_actuator design on their own
#: boxes (neither did at mu = 1) at mu = 2048 and 16. Phase 1's eigenvalue ranks the weights
#: only roughly: it shrinks towards 0 as mu grows, so the best alone sent the paper's pendulum
#: box to 1024 -> 512, 2048 and missed its design; the scan there succeeds only after moving
#: to the eps point t = 0.03 and scanning the weights again (mu = 64). A grid up to 256 left
#: dc_motor needing a refinement (13 slabs, 63 s) that 1024 (then 2048) did not (9 slabs).
YOUNG_GRID: tuple[float, ...] = (4.0, 16.0, 64.0, 256.0, 1024.0, 0.25)


#: Relative room above the certified sups in the points of the eps line: ``t R ||xbar|| + (1 -
#: t) A`` equals ``||e||`` wherever both sups are attained at one point (a box vertex, as on a
#: conical tank's bottom slab), and certify's independent interval proof cannot decide a bound
#: that is tight to rounding there (measured: 2.6e-15 relative over, "a box too small to
#: split"). One part per million is far below any eps margin the search resolves.
EPS_ROOM = 1e-6


def _slab_sups(bounds: Bounds, j: int) -> tuple[float, float]:
    """(R_j, A_j): the sups of ||e||/||xbar|| and ||e|| the eps of slab j must cover."""
    sb = bounds.slabs[j]
    if bounds.mode == _opt.CERTIFIED:
        return float(sb.error_ratio.upper), float(sb.error_abs.upper)
    return 2.0 * float(sb.eps_f), 2.0 * float(sb.eps_g)   # sampled: the paper's halves, doubled


def eps_candidates(bounds: Bounds, o: Options) -> list[tuple[str, tuple]]:
    """Per-slab eps pairs to try: points of the certified line, or the bounds stage's pair.

    Every point is valid: ||e_j|| <= min(R_j ||xbar||, A_j) <= t R_j ||xbar|| + (1 - t) A_j,
    and is taken :data:`EPS_ROOM` above that, so that ``certify`` can re-prove it.
    """
    name = "the spec's explicit eps" if bounds.mode == _opt.EXPLICIT else \
        f"{bounds.split} split ({bounds.mode})"
    fixed = [(name, eps_per_slab(bounds, o))]
    if bounds.mode == _opt.EXPLICIT or not o.per_slab_eps or o.eps_split == _opt.SPLIT_TRADEOFF:
        return fixed
    ts = (0.5,) if o.eps_split == _opt.SPLIT_PAPER or not o.search else EPS_POINTS
    out = []
    if o.search and o.eps_split == _opt.SPLIT_SEARCH and bounds.split == _opt.SPLIT_SEARCH \
            and bounds.mode == _opt.CERTIFIED:
        out.append(("cutting-plane pairs", eps_per_slab(bounds, o)))
    for t in ts:
        eps = []
        for s in bounds.palm.slabs:
            if s.contains_origin:
                eps.append((float(bounds.slabs[s.index].eps_f), 0.0))
            else:
                R, A = _slab_sups(bounds, s.index)
                eps.append((t * R * (1.0 + EPS_ROOM), (1.0 - t) * A * (1.0 + EPS_ROOM)))
        out.append(("t = 0.5 (paper split)" if t == 0.5 else f"t = {t:g}", tuple(eps)))
    return out


def _scan(cands, scored):
    """The eps points in the order the search scores them: all of them when they are not the
    line of EPS_POINTS; otherwise t = 0.5, 0.1, 0.9, then the two points beside the best so
    far (``scored`` holds (max_eig, name, eps) of the points already scored)."""
    line = [c for c in cands if c[0].startswith("t = ")]
    by_t = {t: c for t, c in zip(EPS_POINTS, line)} if len(line) == len(EPS_POINTS) else None
    if by_t is None:
        yield from cands
        return
    yield from (c for c in cands if not c[0].startswith("t = "))
    for t in (0.5, 0.1, 0.9):
        yield by_t[t]
    names = {c[0]: t for t, c in by_t.items()}
    name = min((r for r in scored if r[1] in names), key=lambda r: r[0])[1]
    best_t = names[name]
    nxt = {0.5: (0.25, 0.75), 0.1: (0.03, 0.25), 0.9: (0.97, 0.75)}[best_t]
    for t in nxt:
        yield by_t[t]


def _set_size(syn: Synthesis) -> float:
    """Sum over the states of log(certified half-width / box half-width): larger is better."""
    if syn.invariant_set is None:
        return -float("inf")
    n = len(syn.bounds.palm.spec.states)
    return float(sum(np.log(max(a, 1e-300) / h) for a, h in
                     zip(syn.invariant_set.max_abs[:n], syn.scaling[:n])))


def _try_variant(bounds: Bounds, ctx: Context, v: Options, cands, solver: Solver,
                 progress: Progress, rows: list[Attempt], best: ClosestMiss,
                 l1=None) -> Synthesis | None:
    """One Lemma 1 variant: solve it (or take ``l1``, its solution), score every eps point by
    Theorem 2's phase 1, and make the final (strict, certified-set) solve at the best point
    when it is feasible."""
    palm = bounds.palm
    L = len(palm.slabs)
    label = lemma1.label(v)

    def row(*args, t0: float, **kw) -> None:
        rows.append(Attempt(L, label, *args, seconds=round(time.perf_counter() - t0, 3), **kw))
        progress.log("attempt: " + rows[-1].line())

    t0 = time.perf_counter()
    ok, status, Wz, Hz, lam, Dz = l1 if l1 is not None else lemma1.stage(ctx, palm, v, solver)
    if not ok:
        row("-", f"Lemma 1 infeasible ({status})", t0=t0)
        if best.lemma1_failed and best.table is None:
            best.table, best.o = lemma1.phase1_table(ctx, palm, Dz, v, solver), v
        return None
    Kz = lemma1.gains(Wz, Hz)
    scored = []
    for name, eps in _scan(cands, scored):
        tp, table = theorem2.phase1(ctx, palm, Kz, Dz, eps, v, solver)
        scored.append((tp, name, eps))
        row(name, "Theorem 2 feasible" if tp < 0 else "Theorem 2 infeasible", tp, t0=t0)
        t0 = time.perf_counter()
        best.offer(tp, table, v, eps, Kz, Dz)
    tp, name, eps = min(scored, key=lambda r: r[0])
    if not tp < 0 and v.young is None and v.search and v.form == _opt.PAPER_FORM:
        if best.weighted is None:
            best.weighted = ClosestMiss()
        v, tp, name, eps = young_search(ctx, palm, Kz, Dz, v, cands, scored, solver, row,
                                        best.weighted)
    if not tp < 0:
        return None
    if v.young is not None and "young_weight" not in v.given:
        name = weighted(name, v.young)
    cz = [np.concatenate([ctx.Cz[i], Dz[i]]) for i in range(L)]
    status, Pz, eta0, eta, _ = theorem2.solve(ctx, Kz, cz, eps, v, solver, mode="final")
    if Pz is not None:
        syn, checks = assemble(bounds, ctx, v, eps, Kz, Dz, Wz, lam, Pz, eta0, eta)
        if all(c.ok for c in checks):
            # spend part of the slack on a sliding-motion decay; keep it only if it re-checks
            dPz, de0, deta = theorem2.with_decay(ctx, Kz, cz, eps, v, solver, (Pz, eta0, eta))
            if dPz is not Pz:
                dsyn, dchecks = assemble(bounds, ctx, v, eps, Kz, Dz, Wz, lam, dPz, de0, deta)
                if all(c.ok for c in dchecks):
                    syn, checks = dsyn, dchecks
            kmax = theorem2.eps_scale(ctx, palm, Kz, Dz, eps, v, solver, 1.0, 16.0)
            hw = None if syn.invariant_set is None else tuple(syn.invariant_set.max_abs)
            row(name, "designed", tp, eps_scale=kmax, half_widths=hw, t0=t0)
            return replace(syn, eps_scale=kmax, lemma1_label=label, eps_label=name,
                           variant=(v.condition_bound, v.decay_rate))
    row(name, f"{RECHECK_FAILED} ({status})", tp, t0=t0)
    return None


def weighted(eps_name: str, mu: float) -> str:
    """An attempt row's eps column at Young weight ``mu`` (``_eps_insensitive`` and the
    README read the ``"; mu = "`` marker)."""
    return f"{eps_name}; mu = {mu:g}"


def young_search(ctx: Context, palm, Kz, Dz, v: Options, cands, scored, solver: Solver, row,
                  best: ClosestMiss):
    """Theorem 2 failed at the printed Young weight mu = 1 on every eps point: a coordinate
    search over (weight, eps point). The weights of ``YOUNG_GRID`` are scored at the best eps
    point, then half and twice the two best; at the best weight every eps point is scored
    again; when that moves the best point, the weights are scanned once more there. Each scan
    stops at the first feasible row. Returns ``(options with young set, max eig, eps name,
    eps)`` of the best (point, weight), or the mu = 1 best when no weight beats it.

    Every weighted row is offered to ``best`` (the weighted closest miss, ``ClosestMiss.weighted``).
    Phase 1's eigenvalue shrinks towards 0 as mu grows (the R2 row's corner is
    ``-R2^T P R2 / (2 mu)``), so it ranks weights only roughly: hence the neighbours of the
    two best, and the closest misses compared by eps margin (:func:`closest`)."""
    tp1, name1, eps1 = min(scored, key=lambda r: r[0])

    def score(mu, name, eps):
        vv = replace(v, young=mu)
        t0 = time.perf_counter()
        tp, table = theorem2.phase1(ctx, palm, Kz, Dz, eps, vv, solver)
        best.offer(tp, table, vv, eps, Kz, Dz)
        row(weighted(name, mu), "Theorem 2 feasible" if tp < 0 else "Theorem 2 infeasible",
            tp, t0=t0)
        return tp

    def weights(name, eps, tried):
        """Scan the weights at one eps point; returns the best (mu, eig)."""
        for mu in YOUNG_GRID:
            if mu not in tried:
                tried[mu] = score(mu, name, eps)
                if tried[mu] < 0:
                    return mu, tried[mu]
        top = sorted((k for k in tried if k != 1.0), key=lambda k: tried[k])[:2]
        for nb in (f * w for w in top for f in (2.0, 0.5)):
            if nb not in tried:
                tried[nb] = score(nb, name, eps)
                if tried[nb] < 0:
                    return nb, tried[nb]
        mu = min(tried, key=lambda k: tried[k])
        return mu, tried[mu]

    mu, tp = weights(name1, eps1, {1.0: tp1})
    if mu == 1.0:
        return v, tp1, name1, eps1
    name, eps = name1, eps1
    if tp >= 0:
        out = [(tp, name1, eps1)]
        out += [(score(mu, nm, ep), nm, ep) for nm, ep in cands if nm != name1]
        tp, name, eps = min(out, key=lambda r: r[0])
        if tp >= 0 and name != name1:
            mu2, tp2 = weights(name, eps, {mu: tp})
            if tp2 < tp:
                mu, tp = mu2, tp2
    return replace(v, young=mu), tp, name, eps


def search_partition(bounds: Bounds, o: Options, solver: Solver, progress: Progress,
                      rows: list[Attempt], best: ClosestMiss, deadline: float | None,
                      own_time: bool = True):
    """The Lemma 1 variants x the eps points on one partition.

    Per normalisation variant, Lemma 1 is solved once with free gains; its fastest closed-loop
    eigenvalue F sets the searched input speed: the variant is tried with ``speed_limit`` F/4
    first (slower nominal loops were measured to enlarge the certified set 2-4x and the eps
    margin 3-5x on Chua), then with the free gains, then with F/16. A ``speed_limit`` or
    ``input_speed`` the spec sets is used as given. Without a budget (``deadline`` None) it
    returns at the first certified design. ``own_time``: a slow plant's variants with decays
    in units of its rate are tried too (:func:`~ismpc_gen.synthesis.lemma1.variants`; the
    driver asks for them on the spec's own partition only: on quadtank's refinements they
    cost a quarter more time and designed nothing).
    """
    palm = bounds.palm
    ctx = context(palm, o.rows_mode)
    cands = eps_candidates(bounds, o)
    found: list[Synthesis] = []
    fixed_speed = (o.speed_limit is not None or o.input_speed is not None
                   or "speed_limit" in o.given or o.coupling == "none")
    for v in lemma1.variants(o, lemma1.plant_rate(ctx) if own_time else None):
        if found and (deadline is None or time.perf_counter() > deadline):
            break
        if fixed_speed:
            tries = [(v, None)]
        else:
            l1 = lemma1.stage(ctx, palm, v, solver)
            if not l1[0]:
                _try_variant(bounds, ctx, v, cands, solver, progress, rows, best, l1)
                continue
            Kz = lemma1.gains(l1[2], l1[3])
            F = float(euler_dt(phys_K(ctx, Kz), palm)[0])
            tries = [(replace(v, speed_limit=_round_speed(F / 4)), None), (v, l1),
                     (replace(v, speed_limit=_round_speed(F / 16)), None)]
        first = len(rows)
        slow_failed = False
        for vv, l1 in tries:
            if found and (deadline is None or time.perf_counter() > deadline):
                break
            if slow_failed and vv.speed_limit is not None:
                continue    # a smaller disc than one Lemma 1 already failed in
            syn = _try_variant(bounds, ctx, vv, cands, solver, progress, rows, best, l1)
            if syn is not None:
                found.append(syn)
            elif vv.speed_limit is not None and rows[-1].result.startswith("Lemma 1"):
                slow_failed = True
        if found or fixed_speed or not _eps_insensitive(rows[first:]):
            continue
        for speed in (F / 4, F):            # a fast input loop (FACTS: Theorem 2's R2 term)
            syn = _try_variant(bounds, ctx, replace(v, input_speed=_round_speed(speed)), cands,
                               solver, progress, rows, best, None)
            if syn is not None:
                found.append(syn)
                break
    return found


def _eps_insensitive(rows: list[Attempt]) -> bool:
    """Theorem 2 failed on every eps point by nearly the same eigenvalue: the eps are not what
    stops it (it fails as eps -> 0), so the nominal loop must change, not the eps.

    Theorem 2's ``2 P R2 (R2^T P R2)^-1 R2^T P`` term needs a fast input loop (the
    ``u -> udot`` gain must dominate ``P_uu^-1``); the search then tries ``input_speed`` F/4
    and F (F the free Lemma 1 design's fastest closed-loop eigenvalue).
    """
    groups: dict[str, list[float]] = {}
    for r in rows:
        if r.result.startswith("Theorem 2") and r.max_eig is not None and "; mu = " not in r.eps:
            groups.setdefault(r.lemma1, []).append(float(r.max_eig))
    if not groups:
        return False
    return all(len(e) >= 2 and min(e) > 0.0 and max(e) - min(e) <= 0.25 * min(e)
               for e in groups.values())


def _round_speed(r: float) -> float:
    """A speed limit rounded to 3 significant digits (readable, and deterministic)."""
    return float(f"{r:.3g}")


def search(bounds: Bounds, o: Options, solver: Solver, progress: Progress, limit: int,
           t_start: float, repartition=None) -> Synthesis:
    """The design search (docs/design-search.md, "Design search"): Lemma 1 variants x eps
    points, then adaptive refinement where the binding Theorem 2 LMI is (``repartition``, the
    earlier stages on the refined partition, :func:`refine`); deterministic for a given spec."""
    rows: list[Attempt] = []
    deadline = t_start + o.budget if o.budget > 0 else None
    current = bounds
    designs: list[Synthesis] = []
    prev_k: float | None = None
    escalated = False

    def note(result: str) -> None:
        """A row of the refinement's decision on the current partition (its closest miss)."""
        rows.append(Attempt(len(current.palm.slabs), "-", "-", result, miss.max_eig, miss.k))
        progress.log("attempt: " + rows[-1].line())

    for attempt in range(limit + 1):
        best = ClosestMiss()
        with progress.task(f"design search: {len(current.palm.slabs)} slabs", total=None):
            designs += search_partition(current, o, solver, progress, rows, best, deadline,
                                        own_time=attempt == 0)
        if designs and (deadline is None or time.perf_counter() > deadline):
            break
        if attempt == limit:
            break
        if best.lemma1_failed and not designs:
            break           # refinement does not help a Lemma 1 that fails everywhere
        split_all = False
        miss = best
        if not designs:
            miss = closest(current, best, solver)
            why = refinement_futile(current, miss.k, prev_k, miss.k_hi)
            escalate, why = escalation(why, off_theta(current.palm), escalated)
            if escalate:
                # the targeted split did not help: split every slab once before giving up
                escalated = split_all = True
                note(f"refinement escalated to every slab: {why}")
                why = ""
            prev_k = miss.k if prev_k is None else max(prev_k, miss.k)
            if why:
                note(f"{REFINEMENT_STOPPED}: {why}")
                break
        nxt = refine(current, miss, progress, repartition, split_all=split_all)
        why = "" if designs or split_all else _refinement_predicted_futile(
            current, nxt, miss, solver, progress)
        if why:
            note(f"{REFINEMENT_STOPPED}: {why}")
            break
        current = nxt
    if not designs:
        raise infeasible(current, o, best, rows, solver, limit)
    syn = _settle(designs, o, solver, progress, rows)
    return replace(syn, attempts=tuple(r.line() for r in rows),
                   attempt_rows=tuple(rows))


def trial_margin(bounds: Bounds, o: Options, solver: Solver) -> float | None:
    """The eps margin k on ``bounds``' partition of one Lemma 1 variant (``o``: its
    normalisation, decay, speed and Young weight), at the best by Theorem 2's phase 1 of the
    eps points the search scores (:func:`_scan`), bisected (:func:`theorem2.eps_bracket`);
    None when that Lemma 1 is infeasible there. About a tenth of the solves of the full
    :func:`search_partition`."""
    palm = bounds.palm
    ctx = context(palm, o.rows_mode)
    ok, _, Wz, Hz, _, Dz = lemma1.stage(ctx, palm, o, solver)
    if not ok:
        return None
    Kz = lemma1.gains(Wz, Hz)
    scored: list[tuple] = []
    for name, eps in _scan(eps_candidates(bounds, o), scored):   # the points the search scores
        scored.append((theorem2.phase1(ctx, palm, Kz, Dz, eps, o, solver)[0], name, eps))
    tp, _, eps = min(scored, key=lambda r: r[0])
    if tp < 0:
        return 1.0
    return theorem2.eps_bracket(ctx, palm, Kz, Dz, eps, o, solver, 0.0, 1.0)[0]


def _refinement_predicted_futile(old: Bounds, new: Bounds, miss: ClosestMiss, solver: Solver,
                                 progress: Progress) -> str:
    """Before the full search on a refinement of a partition whose direction leaves some of
    f's nonlinear variables unsplit (:func:`off_theta`): the closest miss's own Lemma 1 variant
    and Young weight on the refined partition (:func:`trial_margin`). When its eps margin does
    not rise above the miss's, the refinement is reported futile and its search skipped ("" to
    go on: also when that variant's Lemma 1 fails on the refined partition, and when the miss
    held at the full eps, k = 1, and a numerical re-check ended it). Measured on quadtank,
    whose own box and two fallback probes each spent ~250 attempts on a refinement that raised
    nothing (0.344 -> 0.32, 0.484 -> 0.484, 0.812 -> 0.766). A partition whose direction
    splits every nonlinear variable is always searched."""
    off = off_theta(old.palm)
    if not off or miss.o is None or miss.k is None or miss.k >= 1.0:
        return ""       # (k = 1: Theorem 2 held and a re-check failed; the eps are not it)
    with progress.task(f"trial of the refinement: {len(new.palm.slabs)} slabs", total=None):
        k = trial_margin(new, miss.o, solver)
    if k is None or k > miss.k:
        return ""       # (that variant's Lemma 1 fails there: the others are for the search)
    return (f"on {len(new.palm.slabs)} slabs the closest miss's Lemma 1 variant gives eps "
            f"margin {k:.3g} (was {miss.k:.3g} on {len(old.palm.slabs)}), and f is nonlinear "
            f"in {', '.join(off)}, which theta does not split")


def _settle(designs: list[Synthesis], o: Options, solver: Solver, progress: Progress,
            rows: list[Attempt]) -> Synthesis:
    """gamma, delta and (when the loop is too fast for the sample time) a Lemma 1 speed limit
    chosen for the implemented loop at the spec's sample time (:mod:`ismpc_gen.switching`);
    one attempt row per design tuned, just before that design's "designed" row (so a table
    still ends with the chosen design's). A speed the spec sets is never retried."""
    from .. import switching

    def note(syn: Synthesis, ch, seconds: float) -> None:
        L = len(syn.bounds.palm.slabs)
        row = Attempt(L, syn.lemma1_label or "-", syn.eps_label or "-",
                      "implemented loop: not derived" if ch is None else ch.text(),
                      seconds=round(seconds, 3))
        at = next((j for j in range(len(rows) - 1, -1, -1) if rows[j].result == "designed"
                   and (rows[j].slabs, rows[j].lemma1, rows[j].eps) == (row.slabs, row.lemma1,
                                                                         row.eps)), len(rows))
        rows.insert(at, row)
        progress.log("attempt: " + row.line())

    def retry(syn: Synthesis, speed: float) -> list[Synthesis]:
        """The design's own Lemma 1 variant and Young weight, with the speed limit."""
        progress.log(f"implemented loop too fast for the sample time: speed_limit {speed:g}")
        v = replace(o, speed_limit=speed)
        if syn.variant is not None:
            v = replace(v, condition_bound=syn.variant[0], decay_rate=syn.variant[1],
                        given=tuple(v.given) + ("condition_bound", "decay_rate"))
        if syn.theorem2.young not in (None, 1.0):
            v = replace(v, young=syn.theorem2.young)
        return search_partition(syn.bounds, v, solver, progress, rows, ClosestMiss(), None)

    fixed = (o.speed_limit is not None or o.input_speed is not None
             or "speed_limit" in o.given or o.coupling == _opt.COUPLING_NONE)
    from . import sampled

    chosen = switching.settle(designs, size=_set_size, given=o.given, note=note,
                              retry=None if fixed else retry,
                              lyapunov=lambda tree: sampled.solve(tree, solver))
    _chosen_last(rows, chosen)
    return chosen


def _chosen_last(rows: list[Attempt], syn: Synthesis) -> None:
    """Move the chosen design's "designed" row (and its tuning row just before it) to the end
    of the table, after the speed retries' rows: the table ends with what was chosen."""
    key = (len(syn.bounds.palm.slabs), syn.lemma1_label or "-", syn.eps_label or "-")
    at = next((j for j in range(len(rows) - 1, -1, -1) if rows[j].result == "designed"
               and (rows[j].slabs, rows[j].lemma1, rows[j].eps) == key), None)
    if at is None or at == len(rows) - 1:
        return
    first = at - 1 if at > 0 and (rows[at - 1].slabs, rows[at - 1].lemma1,
                                  rows[at - 1].eps) == key and \
        str(rows[at - 1].result).startswith("implemented loop") else at
    moved = rows[first:at + 1]
    del rows[first:at + 1]
    rows.extend(moved)


def refine(bounds: Bounds, best: ClosestMiss, progress: Progress, repartition, *,
           split_all: bool = False) -> Bounds:
    """Split the slabs whose Theorem 2 LMI binds in the closest miss (and their mirrors), or
    every slab (``split_all``); new PALM and bounds (eq. ``pls``, ``erro1``) by
    ``repartition(bounds, breakpoints, operating_points, progress)``, the pipeline driver's."""
    table = best.table or []
    worst = max((r[2] for r in table if r[1] is not None), default=0.0)
    tol = 0.05 * max(abs(worst), 1e-9)
    binding = [r for r in table if r[1] is not None and r[2] >= worst - tol]
    if len(binding) > max(1, len(table) // 3):
        # phase 1 equalises many blocks: among them, split where the error bound is largest
        size = {r[1]: _error_size(bounds, r[1], best.eps) for r in binding}
        top = max(size.values())
        binding = [r for r in binding if size[r[1]] >= 0.5 * top]
    if split_all:
        binding = [("theorem2.slab", i, 0.0) for i in range(len(bounds.palm.slabs))]
    bps, ops = refined_partition(bounds.palm, [(r[0], r[1], 0.0) for r in binding])
    progress.log(f"refine: {len(bounds.palm.slabs)} -> {len(ops)} slabs (split "
                 f"{sorted({r[1] for r in binding})}, where Theorem 2 binds)")
    return repartition(bounds, bps, ops, progress)


def _error_size(bounds: Bounds, j: int, eps) -> float:
    """eps_f,j r_max + eps_g,j: the largest error bound on slab j (r_max over the box)."""
    palm = bounds.palm
    rmax = float(np.linalg.norm(np.maximum(-np.asarray(palm.lower, float),
                                           np.asarray(palm.upper, float))))
    a, b = eps[j] if eps is not None else (0.0, 0.0)
    return a * rmax + b


def refined_partition(palm, table) -> tuple[list[float], list[tuple[float, ...]]]:
    """Split the slabs named in the failing rows (and their mirrors) at their midpoints.

    The origin slab [a, b] is split into [a, a/2], [a/2, b/2], [b/2, b] so one slab keeps the
    origin. Operating points: slab centres along theta (0 for the origin slab). A partition
    into cells splits the theta slabs of the cells named (each keeps its added directions).
    """
    per = cell_count(palm.directions)
    L = len(palm.breakpoints) - 1
    bad = {r[1] // per for r in table if r[1] is not None and r[2] > -1e-12}
    if not bad:
        bad = set(range(L))
    bad |= {L - 1 - i for i in bad}
    theta = np.asarray(palm.theta, float)
    tt = float(theta @ theta)
    bps: list[float] = []
    ops: list[tuple[float, ...]] = []

    def op_at(base, sigma):
        base = np.asarray(base, float)
        return tuple(float(v) for v in base + (sigma - float(theta @ base)) * theta / tt)

    for k in range(L):
        a, b = float(palm.breakpoints[k]), float(palm.breakpoints[k + 1])
        point = np.asarray(palm.spec.operating_points[k], float)
        if k not in bad:
            pieces = [(a, b, point)]
        elif a < 0.0 < b:
            pieces = [(a, a / 2, None), (a / 2, b / 2, np.zeros(palm.N)), (b / 2, b, None)]
        else:
            mid = 0.5 * (a + b)
            pieces = [(a, mid, None), (mid, b, None)]
        for lo, hi, op in pieces:
            if not bps:
                bps.append(lo)
            bps.append(hi)
            if op is None:
                op = op_at(point, 0.5 * (lo + hi))
            ops.append(tuple(float(v) for v in op))
    return bps, ops
