"""``report.md`` for one design: model, bounds, gains, certificate, simulations, Monte Carlo.

Everything in ``report.md`` is a function of design.json and of deterministic simulations, so
re-running gives the same bytes; wall-clock figures go to ``timings.md`` only. Figures are PNG
files under ``plots/``, embedded by relative links.

Sections follow the pipeline: spec summary; the PALM per slab (eq. ``pls``, slabs as in eq.
``par2``/``par3``); approximation-error brackets (eq. ``erro1``); gains ``Kbar_i``, ``D_i``
(Lemma 1, eq. ``lemmaf``, and Algorithm 1); the sliding surface ``Sbar`` (Theorem 2, eq.
``lmi2``) and switching terms (eq. ``errd``); the certificate table (every LMI's largest
eigenvalue); the certified set of initial states (extension of Remark 3.1); closed-loop runs
(eqs. ``nonl`` + ``cont`` + ``resurf``) and the Monte Carlo study; the generated code's size.
"""

from __future__ import annotations

import json
import math
from collections.abc import Mapping, Sequence
from pathlib import Path

import numpy as np

from . import montecarlo as mc_mod
from . import simulate as sim_mod
from .backends import registry
from .design import Bracket, Certificate, Design, EpsBound, SearchInfo, lookup_or
from .options import EXACT_FORM, EXPLICIT
from .progress import SILENT, Progress

#: The starts the paper simulates, per built-in example: (label, x0, t_end).
PAPER_STARTS: dict[str, list[tuple[str, dict, float]]] = {
    "pendulum": [("paper-82deg", {"x1": math.radians(82.0)}, 5.0),
                 ("paper-88deg", {"x1": math.radians(88.0)}, 5.0)],
    "chua": [("paper-4-0-1", {"x1": 4.0, "x2": 0.0, "x3": 1.0}, 30.0)],
}
CODE_SUFFIXES = registry.LiveTuple(registry.code_suffixes)


def fnum(v, digits: int = 6) -> str:
    """A number for the report: ``digits`` significant digits, no negative zero."""
    if v is None:
        return "-"
    v = float(v)
    if not math.isfinite(v):
        return str(v)
    s = f"{v:.{digits}g}"
    return "0" if s in ("-0", "0") else s


#: The rounding floor of the certificate table: a stored or re-checked value of magnitude below
#: it (a record row's relative gap, an LMI row's eigenvalue of box-scaled matrices) is rounding
#: noise of the platform's BLAS, printed as 0 (the table says so once).
RESIDUAL_FLOOR = 1e-12


def fresidual(v, digits: int = 4) -> str:
    """A certificate-table value: :func:`fnum`, with ``|v| < RESIDUAL_FLOOR`` printed as 0."""
    if v is not None and math.isfinite(float(v)) and abs(float(v)) < RESIDUAL_FLOOR:
        return "0"
    return fnum(v, digits)


def fmat(a) -> str:
    """A matrix or vector as ``[a, b; c, d]``."""
    arr = np.atleast_1d(np.asarray(a, float))
    if arr.ndim == 1:
        return "[" + ", ".join(fnum(v) for v in arr) + "]"
    return "[" + "; ".join(", ".join(fnum(v) for v in row) for row in arr) + "]"


def _cell(text) -> str:
    return str(text).replace("|", "\\|").replace("\n", " ")


def _table(header: Sequence[str], rows: Sequence[Sequence[str]]) -> list[str]:
    """A GitHub markdown table; ``|`` inside cells is escaped."""
    out = ["| " + " | ".join(_cell(h) for h in header) + " |",
           "|" + "|".join("---" for _ in header) + "|"]
    out += ["| " + " | ".join(_cell(c) for c in row) + " |" for row in rows]
    return out + [""]


def largest_certified(design: Design) -> dict | None:
    """Largest certified ``|xbar_k(0)|`` per axis, alone (others 0) and over the whole set.

    ``alone``: ``sqrt(level / P_kk)`` (a start on axis k, all else 0, e.g. the largest
    certified angle of the pendulum with ``x2 = u = 0``). ``any``: ``sqrt(level (P^-1)_kk)``
    (the extent of the set along axis k, the other coordinates free: a bound on ``|xbar_k|``
    over the set, attained). design.json's ``invariant_set.axis_intercepts`` and ``extent``
    (derived from P and level for a record without them).
    """
    from .reference import set_widths

    inv = design.invariant_set
    if inv is None:
        return None
    ai, ex = set_widths(inv)
    return {"alone": np.asarray(ai), "any": np.asarray(ex)}


#: The report integrates the continuous loop while its boundary layer's rate times the horizon
#: stays below this (an explicit integrator needs about that over 3.3 steps per start, an
#: implicit one fewer but no fewer than the layer's crossings); above it, the loop the
#: firmware runs, sampled at the spec's dt (:func:`loop_mode`).
STIFF_WORK = 1e6
#: ... and while a start takes at most this many steps (that rate times the horizon over 3.3)
#: or no more than the sampled loop's samples: the Monte Carlo's batch integrator takes one
#: iteration per step of its slowest start, about a millisecond each whatever the batch's
#: width (measured: quadtank, 38,000 steps a start, 243 s for 60 starts on two shared cores;
#: its sampled loop, 2501 samples a start, 6 starts in 19 s on one), so beyond this many a
#: round of the batch outlasts the report's share, and the sampled loop is the cheaper one.
BATCH_STEPS = 1e4
#: An explicit integrator's steps per unit of (boundary-layer rate x time).
LAYER_STEPS = 1.0 / 3.3


def loop_mode(design: Design, t_end: float) -> tuple[str, float | None, str]:
    """``(mode, sample_time, why)`` of the report's runs and Monte Carlo over ``t_end``.

    The smoothed sign's boundary layer makes ``s`` decay at the rate ``(gamma + a_max) /
    delta`` (``a_max`` the implemented-loop certificate's sup of ``||S_x e||``, 0 without
    one); an explicit integrator takes about that rate times ``t_end`` over 3.3 steps per
    start (:data:`LAYER_STEPS`). Measured: a tank loop with gamma = 1, delta = 0.02 and a_max
    = 268 (a rate of 1.3e4/s) over its 2200 s horizon took 110 000 steps per start (84 s for 4
    starts). When the rate times the horizon exceeds :data:`STIFF_WORK`, or the steps per
    start exceed :data:`BATCH_STEPS` and the sampled loop's samples over the horizon (and its
    sampled input loop is stable at dt, :func:`ismpc_gen.simulate.sampled_loop_warnings`:
    else the runs would measure the sample time, not the certificate), the
    runs use ``mode = "sampled"`` at the spec's sample time, the loop the generated code
    closes (the plant between samples is as cheap to integrate as the plant), and ``why``
    says so; otherwise ``("continuous", None, "")``.
    """
    a_max = lookup_or(design.data, "certificate.implemented.constants.a_max")
    a = float(a_max) if isinstance(a_max, (int, float)) and math.isfinite(a_max) else 0.0
    rate = (float(design.gamma) + a) / float(design.delta)
    dt = float(design.sample_time)
    steps, samples = rate * t_end * LAYER_STEPS, t_end / dt
    stiff = rate * t_end > STIFF_WORK
    cheaper = steps > BATCH_STEPS and samples < steps
    if cheaper and not stiff and sim_mod.sampled_loop_warnings(design, dt):
        cheaper = False      # its sampled input loop is unstable at dt: it measures that, not
        #                      the certificate (dc_motor: every start left at 1 ms)
    if not (stiff or cheaper):
        return "continuous", None, ""
    return "sampled", dt, (
        f"sampled at the spec's dt = {dt:g} {design.time}: the continuous loop's boundary "
        f"layer decays at (gamma + a_max)/delta = {rate:.3g}/{design.time}, about "
        f"{steps:.2g} integrator steps per start over {fnum(t_end)} {design.time}"
        + ("" if stiff else f", more than the sampled loop's {samples:.3g} samples"))


#: The report's horizon is at least this many time units ...
MIN_HORIZON = 10.0
#: ... unless the default horizon times this is shorter (a plant far faster than its time unit:
#: boost's horizon is 0.087 s, and 10 s of it were 10^6 samples or 6.6e5 steps a start).
HORIZON_FACTOR = 4.0


def report_horizon(design: Design) -> float:
    """The horizon of the report's certified-set run and Monte Carlo: the default horizon
    (:func:`ismpc_gen.simulate.default_horizon`), lengthened to :data:`MIN_HORIZON` time
    units but to no more than :data:`HORIZON_FACTOR` times itself (pendulum: 7.6 -> 10;
    boost: 0.087 s -> 0.348 s)."""
    h = float(sim_mod.default_horizon(design)[0])
    return max(h, min(MIN_HORIZON, HORIZON_FACTOR * h))


def mc_method(design: Design, t_end: float, mode: str) -> str:
    """The Monte Carlo's integrator: the batch (:mod:`ismpc_gen.batchsim`), or per-start
    LSODA for a continuous loop whose starts would take more than :data:`BATCH_STEPS` steps
    of it (:func:`loop_mode` kept it continuous: the sampled loop has even more samples, or
    its sampled input loop is unstable at the spec's dt).
    The batch takes one iteration per step of its slowest start; LSODA, stiff-capable,
    takes a few thousand (boost: 3461 steps over 0.1 s against the batch's 6.5e3)."""
    if mode != "continuous":
        return mc_mod.BATCH
    a_max = lookup_or(design.data, "certificate.implemented.constants.a_max")
    a = float(a_max) if isinstance(a_max, (int, float)) and math.isfinite(a_max) else 0.0
    rate = (float(design.gamma) + a) / float(design.delta)
    return "LSODA" if rate * t_end * LAYER_STEPS > BATCH_STEPS else mc_mod.BATCH


def default_runs(design: Design) -> list[tuple[str, dict, float]]:
    """The report's simulations: a start inside the certified set, then the paper's starts.

    The certified start lies on the x1 axis at 90% of the largest certified ``|x1(0)|`` (other
    coordinates 0; deviations from the equilibrium of a design that has one), run for
    :func:`report_horizon`; it is omitted when the design has no certified set.
    """
    runs = []
    lc = largest_certified(design)
    if lc is not None:
        runs.append(("certified-x1", {design.states[0]: 0.9 * float(lc["alone"][0])},
                     report_horizon(design)))
    for label, x0, t_end in PAPER_STARTS.get(design.name, []):
        if set(x0) <= set(design.states):
            runs.append((label, x0, t_end))
    return runs


def code_files(outdir: Path) -> list[tuple[str, int, int]]:
    """Generated source files under ``outdir`` (``.c``, ``.h``, ``.py``): (path, bytes, lines)."""
    rows = []
    for p in sorted(Path(outdir).rglob("*")):
        if p.is_file() and p.suffix in CODE_SUFFIXES and "plots" not in p.parts:
            data = p.read_bytes()
            rows.append((str(p.relative_to(outdir)), len(data), data.count(b"\n")))
    return rows


def write_report(design: Design, outdir: str | Path, *,
                 sim: sim_mod.SimResult | Mapping[str, sim_mod.SimResult] | None = None,
                 mc: mc_mod.MonteCarloResult | None = None, extra: Mapping[str, str] | None = None,
                 progress: Progress = SILENT, run_defaults: bool = True,
                 mc_samples: int = mc_mod.REPORT_SAMPLES,
                 mc_budget: int | None = mc_mod.REPORT_BUDGET, workers: int | None = None,
                 timings: Mapping[str, float] | None = None,
                 code: Mapping[str, bytes] | None = None) -> Path:
    """Write ``report.md``, ``timings.md``, ``plots/*.png`` and the run summaries.

    Parameters
    ----------
    design : Design
    outdir : path
        Created if missing; generated code already there is listed with its size.
    sim : SimResult or mapping label -> SimResult, optional
        Runs to report. When None and ``run_defaults``, the runs of :func:`default_runs`.
    mc : MonteCarloResult, optional
        When None and ``run_defaults`` and ``mc_samples > 0``, a study of at most
        ``mc_samples`` starts (seed 0) is run, as many as ``mc_budget`` integrator steps allow
        (:func:`ismpc_gen.montecarlo.plan_count`; None: all ``mc_samples``).
    extra : mapping title -> markdown, optional
        Further sections (e.g. the generated code's cost from the render stage).
    timings : mapping label -> seconds, optional
        Written to ``timings.md`` with the simulation and Monte Carlo wall times.
    code : mapping relative path -> bytes, optional
        The rendered files, for the code-size table; by default the ``.c``/``.h``/``.py``
        files already in ``outdir``.

    Returns
    -------
    pathlib.Path
        The path of ``report.md``.
    """
    import time

    out = Path(outdir)
    (out / "plots").mkdir(parents=True, exist_ok=True)
    times: dict[str, float] = dict(timings or {})
    runs: dict[str, sim_mod.SimResult] = {}
    if isinstance(sim, sim_mod.SimResult):
        runs["run"] = sim
    elif sim is not None:
        runs.update(sim)
    elif run_defaults:
        plant = sim_mod.Plant(design)
        with progress.task(f"report {design.name}: simulations",
                           total=len(default_runs(design))) as task:
            for label, x0, t_end in default_runs(design):
                t0 = time.perf_counter()
                mode, dt, _ = loop_mode(design, t_end)
                runs[label] = sim_mod.simulate(design, x0, t_end=t_end, plant=plant,
                                               physical=False, mode=mode, sample_time=dt)
                times[f"simulate {label} ({mode})"] = time.perf_counter() - t0
                task.advance()
    if mc is None and run_defaults and mc_samples > 0:
        t_mc = report_horizon(design)
        mode, dt, _ = loop_mode(design, t_mc)
        mc = mc_mod.run(design, samples=mc_samples, seed=0, workers=workers, progress=progress,
                        t_end=t_mc, budget=mc_budget, mode=mode, sample_time=dt,
                        method=mc_method(design, t_mc, mode))
    if mc is not None:
        times[f"montecarlo {mc.samples} starts, {mc.workers} workers"] = mc.seconds

    lines = [f"# {design.name}: ISMPC design report", "",
             "Generated by ismpc-gen from `design.json` "
             f"(sha256 `{design.sha256[:16]}`). Do not edit; re-run `ismpc-gen report`.", ""]
    lines += _verdict_section(design)
    lines += spec_section(design)
    lines += _palm_section(design)
    lines += _bounds_section(design)
    lines += gains_section(design)
    lines += certificate_section(design)
    lines += search_section(design)
    lines += _sim_section(design, runs, out)
    lines += _mc_section(design, mc, out)
    lines += _code_section(out, code)
    for title in sorted(extra or {}):
        lines += [f"## {title}", "", str(extra[title]).rstrip(), ""]
    report = out / "report.md"
    report.write_text("\n".join(lines).rstrip() + "\n", encoding="utf-8")
    tl = ["# Timings (wall clock; not deterministic, kept out of report.md)", ""]
    tl += _table(["what", "seconds"], [[k, f"{v:.3f}"] for k, v in sorted(times.items())])
    (out / "timings.md").write_text("\n".join(tl).rstrip() + "\n", encoding="utf-8")
    return report


# ----------------------------------------------------------------------------- sections

def spec_section(d: Design) -> list[str]:
    """The report's "Plant" section: variables, parameters, dynamics, box, partition.

    Parameters
    ----------
    d : Design

    Returns
    -------
    list of str
        Markdown lines.
    """
    names = d.states + d.inputs
    lines = ["## Plant", "",
             f"States {', '.join(d.states)}; inputs {', '.join(d.inputs)}; "
             f"spec sha256 `{d.spec_sha256[:16]}`.", ""]
    if d.parameters:
        lines += _table(["parameter", "expression"], [[k, f"`{e}`"] for k, e in d.parameters])
    lines += _equilibrium_lines(d)
    lines += _table(["state", "derivative (eq. `nonl`)"],
                    [[s, f"`{e}`"] for s, e in zip(d.states, d.dynamics)])
    lines += ["Region X x U:", ""]
    lines += _table(["variable", "lower", "upper"],
                    [[v, fnum(lo), fnum(hi)] for v, lo, hi in zip(names, d.lower, d.upper)])
    lines += _region_probes(d)
    theta = " + ".join(f"{fnum(t)} {v}" for t, v in zip(d.theta, names) if t != 0) or "0"
    lines += [f"Partition: {len(d.slabs)} slabs on theta^T xbar = {theta}, breakpoints "
              f"{fmat(d.breakpoints)}.", ""] if not d.directions else [
        f"Partition: {len(d.slabs)} cells, {len(d.breakpoints) - 1} slabs on theta^T xbar = "
        f"{theta} (breakpoints {fmat(d.breakpoints)}) times "
        + " times ".join(f"{len(b) - 1} intervals of {names[j]} (breakpoints {fmat(b)})"
                         for j, b in d.directions)
        + "; cell i = (k_theta M_1 + k_1) M_2 + ..., row-major.", ""]
    opts = d.provenance.options
    if opts:
        lines += ["Design options: " + ", ".join(f"{k} = {json.dumps(opts[k], sort_keys=True)}"
                                                 for k in sorted(opts)) + ".", ""]
    return lines


def _equilibrium_lines(d: Design) -> list[str]:
    """A design written in physical coordinates: its operating point, and what is shifted."""
    if not d.equilibrium:
        return []
    lines = ["The spec is written in physical variables and names its operating point in "
             "[equilibrium]; everything below (the dynamics, the box, the partition, the "
             "gains, the simulations) is in deviations from it, x = x_eq + dx, u = u_eq + du. "
             "The generated code takes the measured state and returns the input to apply, "
             "both physical.", ""]
    lines += _table(["variable", "equilibrium", "unit"],
                    [[v, fnum(w, 12), d.unit(v) or "-"] for v, w in d.equilibrium])
    from .derived import spec_box

    got = spec_box(d.data)
    if got is not None and got[2].physical_dynamics_text:
        lines += ["As written in the spec (physical variables):", ""]
        lines += _table(["state", "derivative"],
                        [[s, f"`{e}`"] for s, e in zip(d.states,
                                                      got[2].physical_dynamics_text)])
    return lines


def _region_probes(d: Design) -> list[str]:
    """The region search's or fallback's probes, when the region is not the spec's box."""
    from .design import lookup_or
    from .spec_text import scaled_region

    scaled = scaled_region(d.data)
    if scaled is None:
        return []
    rs = lookup_or(d.data, "provenance.region_search")
    if not isinstance(rs, dict):       # history only: a record may lack it
        return [f"Region: {scaled[1]}, the spec's box scaled by {scaled[0]:g} (the record "
                "keeps no probes).", ""]
    how = scaled[1] + (": the spec's own box has no certified design"
                       if scaled[1] == "the region fallback" else "")
    lines = [f"**This region is the spec's box scaled by {fnum(scaled[0])} about the origin** "
             f"({how}; docs/design-search.md, \"Region search\"). Every certificate below "
             "covers this region, not the spec's box. Probes:", ""]
    lines += _table(["scale", "result", "slabs", "certified set's extent (others free)"],
                    [[fnum(p["scale"]), str(p["result"]), str(p.get("slabs") or "-"),
                      _probe_set(p)] for p in rs.get("probes", [])])
    return lines


def _probe_set(p: dict) -> str:
    """A probe's certified set: its extent; a record written before the extent was stored has
    the axis intercepts (``half_widths``), said as such."""
    if p.get("extent") is not None:
        return ", ".join(fnum(v, 3) for v in p["extent"])
    if p.get("half_widths") is not None:
        return "axis intercepts (others 0) " + ", ".join(fnum(v, 3) for v in p["half_widths"])
    return "-"


def _palm_section(d: Design) -> list[str]:
    lines = ["## PALM per slab (eq. `pls`, slabs eq. `par2`)", "",
             "A_i = df/dx, B_i = df/du at the operating point; C_i = f(xbar*) - A_i x* - B_i u*.",
             ""]
    rows = []
    names = d.states + d.inputs
    for s in d.slabs:
        where = f"[{fnum(s.lower)}, {fnum(s.upper)}]" + "".join(
            f"; {names[j]} in [{fnum(a)}, {fnum(b)}]" for j, a, b in s.cuts)
        rows.append([str(s.index) + (" (origin)" if s.contains_origin else ""),
                     where, fmat(s.operating_point), fmat(s.A), fmat(s.B), fmat(s.C)])
    lines += _table(["slab" if not d.directions else "cell",
                     "theta^T xbar in" if not d.directions else "theta^T xbar in; cuts",
                     "xbar*", "A_i", "B_i", "C_i"], rows)
    return lines


def _bracket(b: Bracket | None) -> str:
    if b is None:
        return "-"
    return f"[{fnum(b.lower)}, {fnum(b.upper)}]"


def _bounds_section(d: Design) -> list[str]:
    b = d.bounds
    mode = "-" if b.mode is None else b.mode
    lines = [f"## Approximation-error bounds (eq. `erro1`), mode `{mode}`", ""]
    rows = []
    for key in ("eps_f0", "eps_f", "eps_g"):
        e = b.eps(key) or EpsBound()
        rows.append([key, fnum(e.value), fnum(e.lower), fnum(e.upper),
                     "-" if e.method is None else e.method])
    lines += _table(["eps", "value used", "lower (attained)", "upper (certified)", "method"],
                    rows)
    rows = []
    for s in d.slabs:
        ef, eg = s.eps or (None, None)
        rows.append([str(s.index), _bracket(s.error_ratio), _bracket(s.error_abs), fnum(ef),
                     fnum(eg)])
    lines += ["Per slab: brackets [lower, upper] of sup ||e_i||/||xbar|| and sup ||e_i||, and the "
              "pair (eps_f, eps_g) Theorem 2 used.", ""]
    lines += _table(["slab", "sup ||e||/||xbar||", "sup ||e||", "eps_f", "eps_g"], rows)
    return lines


def gains_section(d: Design) -> list[str]:
    """The gains per slab (Lemma 1, Algorithm 1), the switching terms and the surface.

    Parameters
    ----------
    d : Design

    Returns
    -------
    list of str
        Markdown lines.
    """
    n = d.n
    lines = ["## Gains (Lemma 1 eq. `lemmaf`, Algorithm 1) and switching terms (eq. `errd`)", ""]
    rows = []
    for s in d.slabs:
        G = s.K[:, n:]
        lam = np.linalg.eigvals(G)
        fast = float(np.max(np.abs(lam)))
        rows.append([str(s.index), fmat(s.K), fmat(s.D), fnum(s.alpha), fnum(s.upsilon_coeff),
                     fmat(np.sort(lam.real)), fnum(2.0 / fast) if fast > 0 else "-"])
    lines += _table(["slab", "Kbar_i = [F_i, G_i]", "D_i", "alpha_i", "upsilon coeff",
                     "eig(G_i)", "max stable dt (2/|G_i|)"], rows)
    mu = 1.0 if d.certificate is None else d.certificate.young_weight
    weight = "" if mu == 1.0 else (
        f" with Young weight mu = {fnum(mu)} in the proof's cross-term bounds (eqs. `lemma11`, "
        f"`lemma12`; mu = 1 is the LMI as printed, any mu > 0 is sound; S = R2^T P either way)")
    lines += [f"Sliding surface (Theorem 2, eq. `lmi2`{weight}): Sbar = [S_x, S_u] = "
              f"{fmat(d.S)}; gamma = {fnum(d.gamma)}, delta = {fnum(d.delta)}, sample_time = "
              f"{fnum(d.sample_time)} {d.time}.", ""]
    return lines


#: The one sentence every output says of the "exact" sliding form.
EXACT_FORM_NOTE = ("sliding_form = 'exact': S = [0, S_u] has no switching action (S_x = 0 zeroes "
                   "every switching term): this is a robust PWA dynamic feedback, not ISMPC")


def _verdict_section(d: Design) -> list[str]:
    """The verdict design.json records, first (the same words as certify and the headers)."""
    v = None if d.certificate is None else d.certificate.verdict
    if v is None:
        return ["**Verdict: not certified** (design.json records no verdict).", ""]
    from .verdict import headline

    out = [f"**Verdict: {headline(d.data, v.value)}.** {v.reason.rstrip('.')}."]
    ratio = v.attained_ratio
    if ratio is not None and ratio > 1:
        out[0] += f" The attained error reaches {ratio:.3g}x what the eps allow."
    out[0] += (" `ismpc-gen certify` re-proves the eps from `system.dynamics`; the certificate "
               "covers the ideal sliding motion (s = 0) inside the certified set below.")
    from .render import implemented_text

    out[0] += " " + implemented_text(d).replace("SAMPLE_TIME = ", "the sample time ")
    return out + [""]


def search_section(d: Design) -> list[str]:
    """The design search's attempts (docs/design-search.md, "Design search"): one row each.

    Parameters
    ----------
    d : Design

    Returns
    -------
    list of str
        Markdown lines (the exact-form note alone for a record without attempts).
    """
    rows = d.provenance.attempts
    if d.certificate is not None and d.certificate.form == EXACT_FORM:
        lines = [f"**Note.** {EXACT_FORM_NOTE}.", ""]
    else:
        lines = []
    if not rows:
        return lines
    srch = d.provenance.search or SearchInfo()
    lines += ["## Design search", "",
              f"Chosen: Lemma 1 `{srch.lemma1}`, eps point `{srch.eps}`; Theorem 2 "
              f"holds up to k = {fnum(srch.eps_scale, 4)} times the eps used (the largest "
              "k tried is 16). `max eig` is Theorem 2's phase-1 largest eigenvalue (negative: "
              "feasible). Times are in timings.md.", ""]
    tab = []
    boxes = any(a.box_scale != 1.0 for a in rows)   # a region fallback or search: every probe
    for a in rows:
        hw = a.half_widths
        tab.append(([f"x{fnum(a.box_scale, 4)}"] if boxes else []) + [
            str(a.slabs), str(a.lemma1), str(a.eps), str(a.result),
            "-" if a.max_eig is None else fnum(a.max_eig, 3),
            "-" if a.eps_scale is None else fnum(a.eps_scale, 3),
            "-" if hw is None else ", ".join(fnum(v, 3) for v in hw)])
    lines += _table((["box"] if boxes else []) + [
        "slabs", "Lemma 1", "eps", "result", "max eig", "eps margin k",
        "set's axis intercepts (others 0)"], tab)
    return lines


def certificate_section(d: Design) -> list[str]:
    """The certificate table (every LMI, stored and re-checked), the certified set and the
    implemented loop.

    Parameters
    ----------
    d : Design

    Returns
    -------
    list of str
        Markdown lines.
    """
    from . import certify

    cert = d.certificate or Certificate()
    margin = 0.0 if cert.margin is None else cert.margin
    lines = ["## Certificate (largest eigenvalue of every LMI)", "",
             "`stored` is the value design.json records; `re-checked` is recomputed here with "
             "numpy eigenvalues (:func:`ismpc_gen.certify.check_tree`), which decides the "
             f"status (strict LMIs need <= -margin = {fnum(-margin)}, non-strict ones <= 0). "
             f"Values of magnitude below {RESIDUAL_FLOOR:g} (the rounding floor: the "
             "re-check's record rows are relative gaps) are printed as 0.", ""]
    try:
        rechecked = {(c.label, c.slab): c for c in certify.check_tree(d.data)}
    except Exception as exc:  # noqa: BLE001 - the report shows the failure instead
        rechecked = {}
        lines += [f"Re-check failed: {type(exc).__name__}: {exc}.", ""]
    rows, seen = [], set()
    for c in cert.checks:
        key = (c.label, c.slab)
        seen.add(key)
        rc = rechecked.get(key)
        ok = rc.ok if rc is not None else c.value <= -margin
        rows.append([c.part, str(key[0]), "-" if key[1] is None else str(key[1]),
                     fresidual(c.value), "-" if rc is None else fresidual(rc.max_eig),
                     "ok" if ok else "VIOLATED"])
    for key in sorted(set(rechecked) - seen, key=lambda k: (k[0], -1 if k[1] is None else k[1])):
        rc = rechecked[key]
        rows.append(["re-check", str(key[0]), "-" if key[1] is None else str(key[1]), "-",
                     fresidual(rc.max_eig), "ok" if rc.ok else "VIOLATED"])
    lines += _table(["block", "LMI", "slab", "stored max eig", "re-checked", ""], rows) \
        if rows else ["No certificate checks are stored in design.json.", ""]
    inv = cert.invariant_set
    lines += ["### Certified set of initial states", ""]
    if inv is None:
        lines += ["None: this design certifies no set of initial states (the sliding motion "
                  "holds only \"in potential\", Remark 3.1).", ""]
        return lines
    lc = largest_certified(d)
    names = d.states + d.inputs
    lines += [f"{{xbar : xbar^T P xbar <= {fnum(inv.level)}}} with P = {fmat(inv.P)}.", ""]
    lines += ["It is certified for the ideal sliding motion (s = 0, eq. `eqslm`) of the PALM with "
              "the eps above; the loop the generated code closes is the next section's.", ""]
    if d.bounds.mode == EXPLICIT:
        lines += ["**Conditional on explicit eps:** the eps used are the spec's explicit values. "
                  "Where they are below the certified sup of the true error (table above), the "
                  "set is certified for that uncertainty level only, not for this plant.", ""]
    # a variable in rad (its [units] entry) is also given in degrees; nothing else is
    rows = [[v + (f" [{d.unit(v)}]" if d.unit(v) else ""),
             fnum(a) + (f" ({fnum(math.degrees(a))} deg)" if d.unit(v) == "rad" else ""),
             fnum(b)]
            for v, a, b in zip(names, lc["alone"], lc["any"])]
    lines += _table(["axis", "axis intercept: largest |start| alone (others 0)",
                     "extent of the set (others free): |xbar_k| <= it on the set"], rows)
    return lines + _implemented_section(d)


def _implemented_section(d: Design) -> list[str]:
    """``certificate.implemented`` (:mod:`ismpc_gen.implemented`), as ``certify`` prints it."""
    from . import implemented

    lines = ["### The implemented loop", "",
             "The loop the generated step closes: the smoothed sign, u integrated with its own "
             "loop held exactly over a sample (gains.input_hold), the plant input held "
             "between samples. Proof (ismpc_gen/implemented/): "
             "a bound on ||s|| from Theorem 1's reaching condition, then a sampled-data "
             "Lyapunov argument on V = xbar^T P xbar in which each slab's one-sample linear "
             "map is exact (matrix exponential of its PALM, the step's update of u) and only "
             "the PALM error's change within a sample, the switching term and the motion "
             "between samples are bounded (interval enclosures on the certified set). "
             "`ismpc-gen certify` re-derives every number.", ""]
    lines += ["```", *implemented.summary(d.data), "```", ""]
    return lines


def _sim_section(d: Design, runs: Mapping[str, sim_mod.SimResult], out: Path) -> list[str]:
    lines = ["## Closed-loop simulations (plant eq. `nonl`, law eq. `cont`, surface eq. `resurf`)",
             ""]
    if not runs:
        return lines + ["No simulation was run.", ""]
    rows = []
    summaries = {}
    for label, r in runs.items():
        summaries[label] = r.summary()
        rows.append([label, r.mode, fmat(r.x0), fnum(r.t_end),
                     "-" if r.left_region is None else
                     f"{fnum(r.left_region['time'])} {d.time} ({r.left_region['bound']})",
                     fnum(r.sliding_time), fnum(r.converged_time), fnum(r.max_abs_u),
                     fnum(r.max_abs_s), str(len(r.switches)), fmat(r.final_state)])
    lines += ["Tolerances: sliding reached when ||s|| stays below s_tol, converged when every "
              "state stays within x_tol of its own half-width of X (each variable in its own "
              "unit, never a norm across units), from that time to the end of the run; a run "
              "that leaves X x U stops there (never clipped)."
              + (" Values are deviations from the equilibrium." if d.equilibrium else ""), ""]
    lines += _table(["run", "mode", "x0", "t_end", "left X x U", "sliding reached",
                     "converged", "max |u|", "max |s|", "switches", "final x"], rows)
    for label, r in runs.items():
        tol = r.tolerances
        lines += [f"### {label}", "",
                  f"{r.message or r.status}; s_tol = {fnum(tol.get('s'))}, "
                  f"x_tol = {fnum(100 * float(tol.get('x') or 0))}% of each half-width ("
                  + ", ".join(f"|{k}| <= {fnum(v, 3)}" for k, v in
                              zip(d.states, tol.get("x_abs") or ())) + ").", ""]
        for w in r.warnings:
            lines += [f"- warning: {w}"]
        if r.warnings:
            lines += [""]
        prefix = f"sim-{label}-"
        for key, fn in (("states", "plot_states"), ("input", "plot_input"),
                        ("surface", "plot_surface"), ("phase", "plot_phase")):
            from . import plots

            with np.errstate(divide="ignore", invalid="ignore"):   # a boundary off the plane
                getattr(plots, fn)(r, d, out / "plots" / f"{prefix}{key}.png")
            lines += [f"![{label}: {key}](plots/{prefix}{key}.png)"]
        lines += ["", "Phase portrait: the solid ellipse is the certified set sliced through "
                  "the start's other coordinates, the dashed one its projection onto (x1, x2).",
                  ""]
    (out / "simulations.json").write_text(
        json.dumps(summaries, sort_keys=True, indent=1, allow_nan=False) + "\n",
        encoding="ascii")
    return lines


def _mc_section(d: Design, mc: mc_mod.MonteCarloResult | None, out: Path) -> list[str]:
    lines = ["## Monte Carlo", ""]
    if mc is None:
        return lines + ["Not run (`ismpc-gen montecarlo DESIGN --samples 1000`).", ""]
    mc_mod.write_outputs(mc, d, out)
    # keep the scatter with the other figures
    (out / "montecarlo.png").replace(out / "plots" / "montecarlo.png")
    fr = mc.fractions()
    why = loop_mode(d, float(mc.t_end))[2] if mc.mode == "sampled" else ""
    if why:
        lines += [f"**The loop is {why}.**", ""]
    lines += [f"{mc.samples} starts (seed {mc.seed}), {mc.mode} mode, t_end = {fnum(mc.t_end)} "
              f"{d.time}: "
              "half drawn uniformly in the certified set (over xbar, so u(0) varies), half "
              "uniformly over X with u(0) = 0, integrated "
              + ("all at once (ismpc_gen/batchsim.py)" if mc.method == mc_mod.BATCH
                 and mc.mode == "continuous" else
                 "one at a time, the plant by CVODES between samples" if mc.mode == "sampled"
                 else f"one at a time ({mc.method})") + ".", "", mc.count_text(), ""]
    if mc.confidence_text():
        lines += [mc.confidence_text(), ""]
    def pct(x):
        return "-" if x is None else f"{100.0 * x:.1f}%"

    rows = [[k, str(v["count"]), f"{v['stayed']} ({pct(v['stayed_fraction'])})",
             f"{v['converged']} ({pct(v['converged_fraction'])})"]
            for k, v in fr.items()]
    lines += _table(["starts", "count", "stayed in X x U", "converged"], rows)
    fails = mc.failures_inside()
    if fails:
        lines += [f"**{len(fails)} start(s) inside the certified set left X x U or failed: the "
                  "certificate does not hold on the nonlinear plant (a soundness bug).**", ""]
        lines += _table(["index", "start [x0; u0]", "outcome", "left at", "message"],
                        [[str(f["index"]), fmat(f["start"]), f["outcome"],
                          fnum(f["left_time"]), f["message"]] for f in fails])
    slow = mc.slow_inside()
    if slow:
        lines += [f"{len(slow)} start(s) inside the certified set stayed in X x U but had not "
                  f"converged by t_end = {fnum(mc.t_end)} {d.time}:", ""]
        lines += _table(["index", "start [x0; u0]", "outcome"],
                        [[str(f["index"]), fmat(f["start"]), f["outcome"]] for f in slow])
    if mc.has_certified_set and not fails and not slow:
        lines += ["Every start inside the certified set stayed in X x U and converged.", ""]
    lines += ["![Monte Carlo starts by outcome](plots/montecarlo.png)", "",
              "Per-start outcomes: `montecarlo.csv`; summary: `montecarlo.json`.", ""]
    return lines


def _code_section(out: Path, code: Mapping[str, bytes] | None) -> list[str]:
    if code is not None:
        rows = [(k, len(v), v.count(b"\n")) for k, v in sorted(code.items())
                if Path(k).suffix in CODE_SUFFIXES]
    else:
        rows = code_files(out)
    lines = ["## Generated code", ""]
    if not rows:
        return lines + ["No generated code in this directory yet (`ismpc-gen render`).", ""]
    lines += _table(["file", "bytes", "lines"], [[p, str(b), str(n)] for p, b, n in rows])
    return lines
