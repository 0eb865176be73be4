"""One verdict with three values, used everywhere: design's output, ``certify``, report.md, the
generated C header and Python docstring, and design.json (``certificate.verdict``).

- **certified for the plant**: every LMI and record check holds, and the eps the LMIs used
  were proved from the dynamics (interval arithmetic: the bounds stage's branch and bound at
  design time; ``certify`` proves them again from ``system.dynamics`` unless ``--fast``).
- **certified for the given eps only**: every LMI holds, but the eps are explicit (or sampled)
  values, not proved; the attained-error ratio says how far they are from the plant's error.
- **not certified**: anything else.

``certify`` exits 0, 4 and 2 respectively.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .design import lookup, lookup_or
from .options import CERTIFIED
from .spec_text import scaled_region

PLANT = "certified for the plant"
GIVEN_EPS = "certified for the given eps only"
NOT_CERTIFIED = "not certified"
VALUES = (PLANT, GIVEN_EPS, NOT_CERTIFIED)
EXIT_CODES = {PLANT: 0, GIVEN_EPS: 4, NOT_CERTIFIED: 2}


@dataclass(frozen=True)
class Verdict:
    """The verdict, why, and (explicit eps) how far the given eps are below the true error."""

    value: str
    reason: str
    attained_ratio: float | None = None     # largest attained ||e|| over the eps-allowed bound
    proved: bool | None = None              # eps re-proved from the dynamics (None: not run)
    loop: str = ""                          # which loop: :func:`loop_claim`'s words

    @property
    def headline(self) -> str:
        """The one verdict line: the value and which loop it covers (:func:`headline`)."""
        return compose(self.value, self.loop)

    @property
    def exit_code(self) -> int:
        return EXIT_CODES[self.value]

    def line(self) -> str:
        return f"{self.value}: {self.reason}"

    def record(self) -> dict:
        return {"value": self.value, "reason": self.reason,
                "attained_ratio": self.attained_ratio}


def attained_ratio(data: dict) -> float | None:
    """Largest ratio of an *attained* error to what the eps used allow at that slab.

    Origin slab: sup ||e_0||/||xbar|| (attained lower end) over eps_f0. Other slabs: the
    attained sups against eps_f + eps_g / r_min and eps_f r_max + eps_g. A ratio above 1 means
    the eps do not bound the plant's error.
    """
    from .certify import slab_radii

    try:
        theta = np.asarray(lookup(data, "partition.theta"), float)
        lower = np.asarray(lookup(data, "region.lower"), float)
        upper = np.asarray(lookup(data, "region.upper"), float)
        eps = lookup(data, "certificate.theorem2.eps")
        worst = None
        for i, s in enumerate(lookup(data, "slabs")):
            a, b = (float(v) for v in eps[i])
            rl = lookup_or(s, "error_ratio.lower")
            al = lookup_or(s, "error_abs.lower")
            cands = []
            if lookup(s, "contains_origin"):
                if rl is not None and a > 0:
                    cands.append(float(rl) / a)
            else:
                rmin, rmax = slab_radii(theta, float(lookup(s, "lower")),
                                        float(lookup(s, "upper")), lower, upper,
                                        s.get("cuts") or ())
                if rl is not None and rmin > 0 and a + b / rmin > 0:
                    cands.append(float(rl) / (a + b / rmin))
                if al is not None and a * rmax + b > 0:
                    cands.append(float(al) / (a * rmax + b))
            for c in cands:
                worst = c if worst is None else max(worst, c)
        return worst
    except (KeyError, TypeError, ValueError, IndexError):
        return None


def loop_claim(data: dict) -> tuple[bool, str]:
    """``(holds, words)``: whether the implemented loop is certified at the spec's sample time,
    and which loop the verdict covers, in the words every output uses ("implemented loop at
    dt = 0.001 s in single precision", "implemented loop certified only for dt <= 0.0002 s",
    ...). Read from ``certificate.implemented`` (which ``certify`` re-derives)."""
    imp = lookup_or(data, "certificate.implemented")
    unit = str(lookup_or(data, "system.time_unit", "") or "s")     # [units] time, else s
    try:
        dt = f"{float(lookup(data, 'gains.sample_time')):g} {unit}"
    except (KeyError, TypeError, ValueError):
        dt = "the spec's sample time"
    if not isinstance(imp, dict) or not imp:
        return False, "implemented loop not certified (the record has no implemented-loop " \
                      "certificate)"
    prec = imp.get("rounding")
    how = f" in {prec} precision" if prec in ("single", "double") else \
        " in exact arithmetic (rounding not covered)"
    if imp.get("holds"):
        return True, f"implemented loop at dt = {dt}{how}"
    try:
        top = float(imp.get("max_sample_time") or 0.0)
    except (TypeError, ValueError):
        top = 0.0
    if top > 0.0:
        return False, f"implemented loop certified only for dt <= {top:.3g} {unit}{how}, not at " \
                      f"the spec's dt = {dt}"
    cont = imp.get("continuous")
    if isinstance(cont, dict) and cont.get("holds"):
        return False, "implemented loop certified only in the continuous-time limit (dt -> 0), " \
                      f"not at the spec's dt = {dt}"
    return False, "implemented loop not certified, not even as dt -> 0"


def compose(value: str, loop: str) -> str:
    """The verdict line from its value and :func:`loop_claim`'s words."""
    if value == NOT_CERTIFIED or not loop:
        return value
    if loop.startswith("implemented loop at dt"):
        return f"{value}; {loop}"
    return f"{value} (ideal sliding motion); {loop}"


def headline(data: dict, value: str | None = None) -> str:
    """The one verdict line of a record (its stored verdict, or ``value``) that says which loop
    is certified: "certified for the plant; implemented loop at dt = 0.001 s in single
    precision", or "certified for the plant (ideal sliding motion); implemented loop certified
    only for dt <= 0.0002 s ...". The header, the Python docstring, report.md, ``design``,
    ``certify`` and the API's ``Design.verdict`` print it."""
    if value is None:
        value = str(lookup_or(data, "certificate.verdict.value", NOT_CERTIFIED))
    return compose(value, loop_claim(data)[1])


def region_note(scaled: tuple[float, str] | None) -> str:
    """What region a verdict covers when it is not the spec's own box ("" when it is);
    ``scaled`` is :func:`ismpc_gen.spec_text.scaled_region`'s ``(scale, how)``."""
    if scaled is None:
        return ""
    scale, how = scaled
    return (f"; on the region in design.json, the spec's box scaled by {scale:g} about the "
            f"origin ({how}), not on the spec's own box")


def decide(data: dict, checks, proof=None) -> Verdict:
    """The verdict of a design tree from ``certify.check_tree`` rows and, optionally, the
    ``certify.prove`` rows (None: the interval proof was skipped, and the reason says so)."""
    v = _decide(data, checks, proof)
    note = region_note(scaled_region(data))
    return Verdict(v.value, v.reason + note, v.attained_ratio, v.proved, loop_claim(data)[1])


def _decide(data: dict, checks, proof=None) -> Verdict:
    bad = [c for c in checks if not c.ok]
    mode = str(lookup_or(data, "bounds.mode"))
    ratio = attained_ratio(data)
    if bad:
        c = bad[0]
        where = "" if c.slab is None else f" (slab {c.slab})"
        return Verdict(NOT_CERTIFIED, f"{c.label}{where} fails: {c.detail or c.max_eig}",
                       ratio, None if proof is None else False)
    pbad = [c for c in proof or () if not c.ok]
    model_bad = [c for c in pbad if c.label != "proof.eps"]
    if model_bad:
        c = model_bad[0]
        where = "" if c.slab is None else f" (slab {c.slab})"
        return Verdict(NOT_CERTIFIED, f"{c.label}{where}: the record does not match "
                                      f"system.dynamics: {c.detail}", ratio, False)
    if mode != CERTIFIED and proof is not None and not pbad:
        return Verdict(PLANT, f"every LMI holds, and the {mode} eps they use were proved "
                              "from system.dynamics by interval arithmetic", ratio, True)
    if mode != CERTIFIED:
        if pbad:   # the proof's attained ratio (its value is the ratio minus 1)
            # a proof row's value is the attained ratio minus 1 ("reaches 4.756x": rigorous
            # counterexamples or attained points of the proof itself, not the stored brackets)
            att = [c.max_eig + 1.0 for c in pbad
                   if any(w in (c.detail or "") for w in ("attained", "reaches"))
                   and c.max_eig is not None and c.max_eig == c.max_eig]
            if att:
                ratio = max(att + ([ratio] if ratio is not None else []))
        why = (f"the LMIs hold, but the eps are {mode} values, not bounds proved from the "
               "dynamics")
        if ratio is not None:
            why += (f"; the attained error reaches {ratio:.3g}x what they allow"
                    if ratio > 1 else f"; the attained error reaches {ratio:.3g} of them")
        return Verdict(GIVEN_EPS, why, ratio, None)
    if proof is None:
        return Verdict(PLANT, "every LMI holds on certified eps (the interval proof of the "
                              "eps was skipped: --fast; they are the bounds stage's certified "
                              "upper bounds)", ratio, None)
    if pbad:
        c = pbad[0]
        where = "" if c.slab is None else f" (slab {c.slab})"
        return Verdict(NOT_CERTIFIED, f"{c.label}{where}: the eps are not proved from the "
                                      f"dynamics: {c.detail}", ratio, False)
    return Verdict(PLANT, "every LMI holds, and the eps they use were proved from "
                          "system.dynamics by interval arithmetic", ratio, True)


def at_design(mode: str, scaled: tuple[float, str] | None = None,
              value: str | None = None, why: str = "") -> Verdict:
    """The verdict the design stage records; ``scaled`` is ``(scale, how)`` when its box is
    the spec's scaled (:func:`region_note`).

    ``value`` None: what the mode gives (its own bounds proved certified eps: "certified for the
    plant"; explicit or sampled eps: "certified for the given eps only"). ``value`` "not
    certified": the design-time interval proof did not close, ``why`` says what it found.
    The reason is a function of these arguments only, so ``certify`` re-derives it
    (:func:`ismpc_gen.derived.verdict_record`).
    """
    if value == NOT_CERTIFIED:
        return Verdict(NOT_CERTIFIED, "the LMIs hold, but the interval proof of the eps from "
                                      "system.dynamics did not close at design time"
                       + (f": {why}" if why else "") + region_note(scaled))
    if mode == CERTIFIED:
        return Verdict(PLANT, "every LMI holds on eps proved by interval branch and bound "
                              "(bounds stage) and proved again from system.dynamics by "
                              "`certify`'s interval prover" + region_note(scaled))
    return Verdict(GIVEN_EPS, f"the LMIs hold for {mode} eps, which are not bounds proved "
                              "from the dynamics" + region_note(scaled))
