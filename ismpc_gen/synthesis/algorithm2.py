"""Algorithm 2 (steps 2-4) and the stage's entry, :func:`synthesize`.

With ``design.search`` (the default) :func:`synthesize` runs the design search
(:mod:`.search`); without it, Algorithm 2 as printed: one attempt (Algorithm 1 + Lemma 1, then
Theorem 2 with the optional K/P alternation), the explicit Lemma 1 -> Theorem 2 coupling
(:func:`_coupled`), and a refinement of the failing slabs when it fails."""

from __future__ import annotations

import time
from dataclasses import replace

import numpy as np

from .. import certify
from .. import options as _opt
from ..bounds import Bounds
from ..errors import InfeasibleError
from ..progress import SILENT, Progress
from . import lemma1, search, theorem2
from .certificate import assemble
from .diagnostics import hint
from .records import Options, Synthesis, read_options
from .scaling import (
    check_table,
    context,
    eps_per_slab,
    euler_dt,
    phys_D,
    phys_K,
    phys_P,
    slab_dicts,
    surface,
)
from .sdp import Solver
from .theorem2 import young_weight


def _attempt(bounds: Bounds, o: Options, solver: Solver, progress: Progress,
             log: list[str], diagnose: bool = True) -> Synthesis:
    palm = bounds.palm
    ctx = context(palm, o.rows_mode)
    h, n, L = ctx.h, ctx.n, len(palm.slabs)
    eps = eps_per_slab(bounds, o)
    label = f"{L} slabs, eps mode {bounds.mode}, form {o.form}"
    if o.speed_limit is not None:
        label += f", speed_limit {o.speed_limit:.4g}"
    # ---- Algorithm 1 + Lemma 1
    with progress.task("Lemma 1 (gains, offsets)", total=None) as task:
        ok, status, Wz, Hz, lam, Dz = lemma1.stage(ctx, palm, o, solver, task.advance)
    if not ok:
        table = lemma1.phase1_table(ctx, palm, Dz, o, solver)
        log.append(f"{label}: Lemma 1 infeasible ({status})")
        raise InfeasibleError(
            f"Lemma 1 (eq. lemmaf) has no certified solution on {L} slabs", table=table,
            hint=hint(table, o), attempts=log)
    Kz = lemma1.gains(Wz, Hz)
    # ---- Theorem 2, with the K/P alternation if needed
    cz = [np.concatenate([ctx.Cz[i], Dz[i]]) for i in range(L)]
    lam1 = lam
    W1 = Wz
    res = None
    with progress.task("Theorem 2 (sliding surface)", total=None) as task:
        for rnd in range(o.alternations + 1):
            status, Pz, eta0, eta, _ = theorem2.solve(ctx, Kz, cz, eps, o, solver, mode="final")
            task.advance()
            if Pz is not None:
                cand = assemble(bounds, ctx, o, eps, Kz, Dz, W1, lam1, Pz, eta0, eta)
                if all(c.ok for c in cand[1]):
                    res = cand[0]
                    break
            if rnd == o.alternations:
                break
            _, Pp, _, _, tp = theorem2.solve(ctx, Kz, cz, eps, o, solver, mode="phase1")
            if Pp is None:
                break
            progress.log(f"alternation {rnd + 1}: Theorem 2 largest eigenvalue {tp:.3g}")
            newK = theorem2.gain_step(ctx, Pp, eps, Dz, o, solver)
            if newK is None:
                break
            W1n, lam1n = lemma1.fixed_gain(ctx, newK, Dz, o, solver)
            if W1n is None:
                progress.log(f"alternation {rnd + 1}: Lemma 1 fails for the new gains; stop")
                break
            Kz, W1, lam1 = newK, W1n, lam1n
    if res is None:
        Pp = None
        if diagnose:
            _, Pp, e0, et, tp = theorem2.solve(ctx, Kz, cz, eps, o, solver, mode="phase1")
        if Pp is not None:
            blocks = certify.theorem2_blocks(
                h, n, slab_dicts(palm, phys_K(ctx, Kz), phys_D(ctx, Dz)),
                phys_P(ctx, Pp), surface(ctx, Pp, o), e0, et, eps, form=o.form,
                rows=ctx.rows, young=young_weight(o))
            table = check_table([c for c in certify.check_blocks(blocks, o.margin)
                                 if c.label in ("theorem2.origin", "theorem2.slab")])
        else:
            table = [("theorem2.slab", None, float("inf"))]
        worst = max(r[2] for r in table)
        log.append(f"{label}: Theorem 2 infeasible" + (
            f" (largest eigenvalue {worst:.3g})" if diagnose else ""))
        exc = InfeasibleError(
            f"Theorem 2 (eq. lmi2, form {o.form}) has no certified solution on {L} slabs "
            f"with eps_f0={bounds.eps_f0.value:.4g}, eps_f={bounds.eps_f.value:.4g}, "
            f"eps_g={bounds.eps_g.value:.4g} ({bounds.mode})",
            table=table, hint=hint(table, o, bounds.mode), attempts=log,
            fastest=euler_dt(phys_K(ctx, Kz), palm)[0])
        raise exc
    log.append(f"{label}: designed")
    return res


_SLOWDOWN = (0.5, 0.25, 0.125)


def _coupled(bounds: Bounds, o: Options, solver: Solver, progress: Progress,
             log: list[str]) -> Synthesis:
    """Lemma 1 -> Theorem 2 with the explicit coupling of ``design.coupling``.

    ``"none"``: one Lemma 1 solve, then Theorem 2. ``"auto"`` (when neither ``input_speed``
    nor ``speed_limit`` is given): if Theorem 2 fails, Lemma 1 is solved again with a
    ``speed_limit`` of 1/2, 1/4, 1/8 of the fastest closed-loop eigenvalue of the failed gains
    (slower input loops were measured to help Theorem 2 for Chua, and they relax the sample
    time); every try is one line of ``attempts``.
    """
    auto = o.coupling == _opt.COUPLING_AUTO and o.speed_limit is None and o.input_speed is None
    try:
        return _attempt(bounds, o, solver, progress, log)
    except InfeasibleError as exc:
        fastest = exc.fastest
        if not auto or not fastest:   # no coupling asked for, or Lemma 1 itself failed
            raise
        first = exc
    for factor in _SLOWDOWN:
        limit = round(float(fastest) * factor, 1)
        progress.log(f"coupling: Lemma 1 again with speed_limit {limit:g}")
        try:
            return _attempt(bounds, replace(o, speed_limit=limit), solver, progress, log,
                            diagnose=False)
        except InfeasibleError:
            continue
    # the uncoupled attempt's diagnosis is the informative one; the log lists every try
    raise InfeasibleError(first.message, table=first.table, hint=first.hint, attempts=log)


def synthesize(bounds: Bounds, *, progress: Progress = SILENT,
               refine: int | None = None, repartition=None) -> Synthesis:
    """Run Algorithm 2 on a PALM with its bounds; raise InfeasibleError with a per-LMI table.

    Parameters
    ----------
    bounds : the bounds stage's record (its ``palm.spec.design`` holds the options).
    progress : progress reporter.
    refine : maximum number of refinements (Algorithm 2, step 4); defaults to
        ``design.refine_limit``. Each refinement splits the failing slabs and recomputes the
        PALM (eq. ``pls``) and the bounds (eq. ``erro1``).
    repartition : ``repartition(bounds, breakpoints, operating_points, progress) -> Bounds``,
        the earlier stages on a new partition (the pipeline driver's
        :func:`ismpc_gen.pipeline.repartition`; synthesis calls no earlier stage itself).
        Without it there is no refinement (``refine`` is taken as 0).

    Returns
    -------
    Synthesis
        Gains, offsets, surface, switching terms and the re-checked certificates (physical
        coordinates), with ``sdp_count`` and one line per attempt.

    Raises
    ------
    InfeasibleError
        With ``table`` = [(label, slab, max_eig), ...] (phase-1 eigenvalues: positive = the
        LMI that fails) and ``attempts``.
    """
    t0 = time.perf_counter()
    o = read_options(bounds.palm.spec.design)
    limit = int(getattr(bounds.palm.spec.design, "refine_limit", 0) if refine is None
                else refine) if repartition is not None else 0
    solver = Solver()
    if o.search:
        syn = search.search(bounds, o, solver, progress, limit, t0, repartition)
        return replace(syn, sdp_count=solver.count,
                       solver="+".join(sorted(solver.used)) or "CLARABEL",
                       seconds=round(time.perf_counter() - t0, 3))
    log: list[str] = []
    current = bounds
    for attempt in range(limit + 1):
        try:
            syn = _coupled(current, o, solver, progress, log)
        except InfeasibleError as exc:
            if attempt == limit:
                raise InfeasibleError(exc.message, table=exc.table, hint=exc.hint,
                                      attempts=log) from None
            bps, ops = search.refined_partition(current.palm, exc.table)
            progress.log(f"refine: {len(current.palm.slabs)} -> {len(ops)} slabs")
            current = repartition(current, bps, ops, progress)
            if o.offsets is not None:
                o = read_options(current.palm.spec.design)
            continue
        solver_name = "+".join(sorted(solver.used)) or "CLARABEL"
        return Synthesis(**{**syn.__dict__, "sdp_count": solver.count, "solver": solver_name,
                            "attempts": tuple(log),
                            "seconds": round(time.perf_counter() - t0, 3)})
    raise AssertionError("unreachable")  # pragma: no cover
