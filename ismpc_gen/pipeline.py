"""The pipeline driver: spec -> PALM -> bounds -> design search (with its refinement) -> the
region fallback or the region search -> the design record, proved.

The CLI (``ismpc-gen design``), the API (:func:`ismpc_gen.api.design`) and the corpus bench
call :func:`run` or its parts; no stage chains the stages itself. The design search refines
the partition through :func:`repartition` (the spec's new partition, its PALM, its bounds), and
the region fallback and search design each scaled box through :func:`design_box`: both are
handed to the stage that needs them, so synthesis and region import no earlier stage to re-run
it.

Provenance: the record keeps what each stage says about itself (the bounds' mode, cache and
timing, the search's attempt rows, the region's probes); :class:`Run` adds the notes a caller
prints (where the bounds came from, eps too large to use).
"""

from __future__ import annotations

from dataclasses import dataclass

from .bounds import Bounds
from .design import Design
from .progress import SILENT, Progress
from .spec import Spec

__all__ = ["Run", "bounds_for", "design_box", "record", "repartition", "run", "search_region",
           "synthesize", "synthesize_with_fallback"]


@dataclass(frozen=True)
class Run:
    """One run of the pipeline.

    Attributes
    ----------
    design : Design
        The design record, with ``design``'s own interval proof of the eps
        (:func:`ismpc_gen.assemble.proved`).
    synthesis : Synthesis
        The design search's result the record was assembled from.
    notes : tuple of str
        Where the bounds came from and warnings (eps too large to use), for the caller to print.
    """

    design: Design
    synthesis: object
    notes: tuple[str, ...] = ()


def repartition(bounds: Bounds, breakpoints, operating_points, progress: Progress = SILENT
                ) -> Bounds:
    """The earlier stages on a new partition of ``bounds``' spec: the spec with those
    breakpoints and operating points, its PALM (eq. ``pls``), its bounds (eq. ``erro1``) in the
    same mode and with the same workers. The unchanged slabs' sups come from the per-slab
    cache (keyed by content)."""
    from .bounds import compute_bounds
    from .model import build_palm
    from .spec import with_partition

    spec = with_partition(bounds.palm.spec, breakpoints, operating_points)
    return compute_bounds(build_palm(spec), mode=bounds.mode, progress=progress,
                          workers=getattr(bounds, "workers", None))


def synthesize(bounds: Bounds, *, progress: Progress = SILENT, refine: int | None = None):
    """The design search on ``bounds`` (:func:`ismpc_gen.synthesis.synthesize`), refining the
    partition through :func:`repartition`; raises InfeasibleError."""
    from .synthesis import synthesize as search

    return search(bounds, progress=progress, refine=refine, repartition=repartition)


def design_box(spec: Spec, progress: Progress = SILENT):
    """``(bounds, synthesis)`` of one box: bounds in the spec's mode, then :func:`synthesize`
    (what each probe of the region fallback and search runs)."""
    from .bounds import compute_bounds
    from .model import build_palm

    b = compute_bounds(build_palm(spec), progress=progress)
    return b, synthesize(b, progress=progress)


def synthesize_with_fallback(bounds: Bounds, *, progress: Progress = SILENT):
    """:func:`synthesize`, then, when it finds no design on the spec's box and
    ``design.region`` is "fallback" with certified bounds, the region fallback
    (:func:`ismpc_gen.region.fallback`) on scaled boxes."""
    import time

    from .errors import InfeasibleError
    from .options import CERTIFIED, REGION_FALLBACK
    from .region import fallback

    t0 = time.perf_counter()
    try:
        return synthesize(bounds, progress=progress)
    except InfeasibleError as exc:
        spec = bounds.palm.spec
        if spec.design.region != REGION_FALLBACK or bounds.mode != CERTIFIED:
            raise
        return fallback(spec, exc, design_box=design_box, seconds=time.perf_counter() - t0,
                        progress=progress)


def search_region(spec: Spec, *, progress: Progress = SILENT, probes: int = 7):
    """The region search (:func:`ismpc_gen.region.search_region`) with :func:`design_box`."""
    from .region import search_region as search

    return search(spec, design_box=design_box, progress=progress, probes=probes)


def bounds_for(spec: Spec, *, workers: int | None = None, bounds_file=None,
               progress: Progress = SILENT, warn=None) -> tuple[Bounds, list[str]]:
    """The bounds stage of :func:`run`: computed (on ``workers`` processes, from the per-slab
    cache where it has them) or read from ``bounds_file`` (checked against the spec); with the
    notes that say which, and the warnings of eps too large to use (passed to ``warn`` as
    they are found when it is given, else among the notes)."""
    from .bounds import bounds_from_file, cache_location, compute_bounds, scale_warnings
    from .model import build_palm

    palm = build_palm(spec)
    if bounds_file is not None:
        bounds = bounds_from_file(str(bounds_file), palm)
        notes = [f"bounds: read from {bounds_file} (spec sha256 "
                 f"{spec.source_sha256[:12]}..., mode {bounds.mode}): no branch and bound"]
    else:
        bounds = compute_bounds(palm, progress=progress, workers=workers)
        where = f" ({cache_location()})" if bounds.reused else ""
        notes = [f"bounds: {bounds.reused} of {bounds.tasks} sup/pair tasks from the cache"
                 f"{where}, {bounds.computed} computed"
                 + (": no branch and bound" if bounds.computed == 0 else "")]
    warnings = [f"warning: eps too large: {w}" for w in scale_warnings(bounds)]
    for w in warnings if warn is not None else ():
        warn(w)
    return bounds, notes + (warnings if warn is None else [])


def record(syn, progress: Progress = SILENT) -> Design:
    """The design record of a synthesis, with its own interval proof of the eps."""
    from .assemble import from_synthesis, proved

    return proved(from_synthesis(syn), progress)


def run(spec: Spec, *, workers: int | None = None, bounds_file=None,
        region_search: bool = False, progress: Progress = SILENT, warn=None) -> Run:
    """The whole pipeline on ``spec`` (its ``[design]`` options as given).

    Parameters
    ----------
    spec
        The spec (:func:`ismpc_gen.spec.load_spec`, :func:`ismpc_gen.spec.with_options`).
    workers
        Processes for the bounds stage (None: all cores).
    bounds_file
        Reuse the bounds of ``ismpc-gen bounds SPEC --json > FILE`` (checked: the spec's
        sha256, the mode and the bounds options must match).
    region_search
        Run the region search (as ``design.region = "search"`` does).
    progress
        Progress reporter.
    warn
        Called with each warning (eps too large to use) as soon as the bounds are known;
        without it the warnings are among the notes.

    Raises
    ------
    InputError
        ``bounds_file`` with the region search, which bounds every scaled box anew.
    InfeasibleError
        No certified design (on the spec's box, nor on a fallback box).
    """
    from .errors import InputError
    from .options import REGION_SEARCH

    if region_search or spec.design.region == REGION_SEARCH:
        if bounds_file is not None:
            raise InputError("cannot be combined with the region search (it bounds every "
                             "scaled box anew)", field="bounds_file",
                             hint="Drop the bounds file or the region search")
        syn, _ = search_region(spec, progress=progress)
        return Run(record(syn, progress), syn)
    bounds, notes = bounds_for(spec, workers=workers, bounds_file=bounds_file,
                               progress=progress, warn=warn)
    syn = synthesize_with_fallback(bounds, progress=progress)
    return Run(record(syn, progress), syn, tuple(notes))
