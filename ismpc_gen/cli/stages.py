"""The pipeline a command drives: a design from a spec (:func:`ismpc_gen.pipeline.run`), or
the design a command was given; the rendered files and the report's, as ``{path: bytes}``."""

from __future__ import annotations

from pathlib import Path

from .. import options as opt_table
from ..errors import InputError
from ..progress import Progress
from .console import _err
from .inputs import _load_design, _spec


def _design_from_spec(spec_src: str, progress: Progress, refine: int | None = None,
                      budget: float | None = None, workers: int | None = None,
                      region_search: bool = False, bounds_file: str | None = None):
    """``(design, synthesis, notes)`` by the pipeline driver (:func:`ismpc_gen.pipeline.run`):
    the notes say where the bounds came from; eps too large to use are warned of at once."""
    from ..pipeline import run

    spec = _spec(spec_src, refine, budget)
    if bounds_file is not None and (region_search or
                                    spec.design.region == opt_table.REGION_SEARCH):
        raise InputError("cannot be combined with the region search (it bounds every "
                         "scaled box anew)", field="--bounds",
                         hint="Drop --bounds or --region-search")
    got = run(spec, workers=workers, bounds_file=bounds_file,
              region_search=region_search, progress=progress, warn=_err)
    return got.design, got.synthesis, list(got.notes)


def _design_or_spec(src: str, progress: Progress):
    p = Path(src)
    if p.suffix == ".json" or (p.is_dir() and (p / "design.json").exists()):
        return _load_design(src)
    _err(f"{src} is a spec, not a design: designing it first (the whole design search, "
         "5-120 s; nothing is written). To simulate it again without that, run "
         f"`ismpc-gen design {src} -o DIR` once and `ismpc-gen simulate DIR`")
    return _design_from_spec(src, progress)[0]


def _render_files(design, precision: str) -> dict[str, bytes]:
    from ..render import render

    return render(design, precision=precision)


def _report_files(design, progress: Progress, code=None, mc_samples=None,
                  timings=None) -> dict[str, bytes]:
    """report.md, plots and summary.json, rendered in a scratch directory.

    ``code`` are the rendered files (for the report's code-size table); by default they are
    rendered here. ``mc_samples``: the Monte Carlo's starts, exactly (0: none); by default
    the report's budgeted count (:func:`ismpc_gen.montecarlo.plan_count`). ``timings``: label
    -> seconds for ``timings.md`` (the run's own figures, kept out of every compared file).
    """
    import tempfile

    try:
        from .. import report as report_mod
    except ImportError:  # pragma: no cover - report stage missing
        return {}
    with tempfile.TemporaryDirectory() as tmp:
        if code is None:
            code = _render_files(design, "double")
        count = {} if mc_samples is None else {"mc_samples": mc_samples, "mc_budget": None}
        report_mod.write_report(design, Path(tmp), progress=progress, code=code,
                                timings=timings, **count)
        out = {}
        for p in sorted(Path(tmp).rglob("*")):
            if p.is_file():
                out[str(p.relative_to(tmp))] = p.read_bytes()
        return out
