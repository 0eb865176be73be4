"""A design.json tree re-checked (:mod:`ismpc_gen.certify`): the LMI rows of its blocks by part
(:func:`lmi_groups`), the record rows, both guarded against a malformed tree
(:func:`check_tree`), and the interval proof of its eps (:func:`prove`)."""

from __future__ import annotations

import numpy as np

from ..checks import LmiCheck
from ..design import lookup, lookup_or
from ..options import PAPER_FORM
from .blocks import (
    cell_entry,
    check_blocks,
    invariant_blocks,
    lemma1_blocks,
    theorem2_blocks,
    young_weight,
)
from .eps import _eps_checks
from .records import (
    _origin_offset_checks,
    _partition_checks,
    _rows_check,
    _scalar_checks,
    _theorem1_checks,
)


def check_tree(data: dict) -> tuple[LmiCheck, ...]:
    """Re-check every LMI stored in a design.json tree, with numpy only, and every number
    that decides it against the records it must agree with.

    Reads ``slabs`` (A, B, C, Q, f, contains_origin, eps, brackets), ``partition``, ``region``,
    ``bounds``, ``gains`` (K, D, S, alpha, upsilon_coeff, gamma, delta) and ``certificate``
    (``scaling``, ``margin``, ``lemma1`` W/lambda/decay_rate, ``theorem2`` P/eta0/eta/eps/form/
    rows, ``invariant_set`` P/level) and rebuilds Lemma 1 (eq. ``lemmaf``) with
    ``H_i = K_i W`` from the *stored gains* (so the certificate is of what is rendered),
    Theorem 2 (eq. ``lmi2``) and the invariant-set blocks; then the record checks:

    - ``certificate.margin`` (>= MARGIN_FLOOR), ``lemma1.decay_rate`` (>= 0);
    - ``lemma1.gain``: the stored K_i equal H_i W^-1 of the stored H;
    - ``theorem2.rows``: rows left out of the error channel are affine and exact on every slab;
    - ``slab.origin_offset``: Cbar_0 = [C_0; D_0] = 0 on the origin slab;
    - ``partition.breakpoints``, ``partition.slab``, ``partition.par3``, ``partition.origin``:
      the partition the controller runs on is the certified one (eq. ``par3``);
    - ``bounds.record``, ``theorem2.eps``, ``bounds.attained``: the eps of Theorem 2 are the
      ones the bounds record (eq. ``erro1``), see :func:`_eps_checks`;
    - ``theorem1.gamma``, ``theorem1.delta``, ``theorem1.alpha``, ``theorem1.upsilon``
      (eqs. ``cont``, ``errd``).

    Returns
    -------
    tuple of LmiCheck
        One row per LMI or record check (label, slab, value, ok, warning, detail), the LMI
        rows first. When the LMI blocks cannot be built (a missing key, a wrong shape, absent
        multipliers) the first row is a failing ``certificate.missing:<key>`` or
        ``certificate.malformed:<error>``, followed by the record checks that could still be
        read (they often name the edit).
    """
    lmi = _guarded(_lmi_rows, data)
    record = _guarded(_record_rows, data)
    if not lmi[0].label.startswith("certificate.") or lmi[0].ok:
        return lmi + record
    # a malformed LMI section: its row first (the one the CLI names), then whatever record
    # checks could still be read (they often say what was edited)
    return lmi + tuple(r for r in record if not r.label.startswith("certificate."))


def prove(data: dict, *, progress=None, max_boxes: int | None = None) -> tuple[LmiCheck, ...]:
    """Prove the error model of a design.json from ``system.dynamics`` alone (interval
    arithmetic, no solver): ``proof.partition``, ``proof.palm`` and ``proof.eps`` rows, see
    :func:`ismpc_gen.prove.prove_design`. :func:`check_tree` trusts the stored eps; this does
    not. ``max_boxes``: the interval prover's adaptive budget cap per slab (None: its default,
    :data:`ismpc_gen.prove.DEFAULT_MAX_BOXES`)."""
    from ..prove import prove_design

    return prove_design(data, progress=progress, max_boxes=max_boxes)


_ERRORS = (TypeError, ValueError, IndexError, AttributeError, np.linalg.LinAlgError)


def _guarded(fn, data: dict) -> tuple[LmiCheck, ...]:
    """Run one section of :func:`check_tree`; a malformed tree gives one failing row."""
    try:
        return tuple(fn(data))
    except KeyError as exc:
        return (LmiCheck(f"certificate.missing:{exc.args[0]}", None, float("inf"), False),)
    except _ERRORS as exc:
        return (LmiCheck(f"certificate.malformed:{type(exc).__name__}", None, float("inf"),
                         False),)


def _slab_dicts(data: dict) -> tuple[int, list, list[dict]]:
    n = len(lookup(data, "system.states"))
    K = lookup(data, "gains.K")
    D = lookup(data, "gains.D")
    raw = lookup(data, "slabs")
    slabs = [{"A": s["A"], "B": s["B"], "C": s["C"], "Q": s["Q"], "f": s["f"],
              "contains_origin": bool(s["contains_origin"]), "K": K[i], "D": D[i],
              **cell_entry(s)} for i, s in enumerate(raw)]
    return n, raw, slabs


def _decay(data: dict) -> float:
    """Lemma 1's stored decay rate (required: provenance is never read for it)."""
    return float(lookup(data, "certificate.lemma1.decay_rate"))


def lmi_groups(data: dict) -> dict[str, list[LmiCheck]]:
    """The LMI rows of a design tree by part: ``"lemma1"`` (Lemma 1 of the stored gains and the
    ``lemma1.gain`` agreement rows), ``"theorem2"`` and ``"invariant_set"`` (the box blocks of
    the stored level and the ``invariant.lyapunov`` row; empty without a set). The stored
    ``max_eig`` lists of the record are the first two parts' block rows
    (:mod:`ismpc_gen.derived`).

    Raises
    ------
    KeyError, TypeError, ValueError, IndexError, numpy.linalg.LinAlgError
        On a missing or malformed part (:func:`check_tree` turns them into one failing row).
    """
    n, raw, slabs = _slab_dicts(data)
    h = np.asarray(lookup(data, "certificate.scaling"), float)
    margin = float(lookup(data, "certificate.margin"))
    S = np.asarray(lookup(data, "gains.S"), float)
    l1 = lookup(data, "certificate.lemma1")
    t2 = lookup(data, "certificate.theorem2")
    W = np.asarray(l1["W"], float)
    # Lemma 1 of the stored gains: H_i := K_i W (K_i = H_i W^-1, eq. lemmaf)
    HK = [np.asarray(s["K"], float) @ W for s in slabs]
    lemma1 = list(check_blocks(lemma1_blocks(h, n, slabs, W, HK, l1["lambda"], _decay(data)),
                               margin))
    gains = []
    # the stored H agrees with the stored gains (a file whose two copies disagree is corrupt)
    for i, s in enumerate(slabs):
        Kl = np.linalg.solve(W.T, np.asarray(l1["H"][i], float).T).T
        Kz = np.asarray(s["K"], float) / h[n:, None] * h[None, :]
        Klz = Kl / h[n:, None] * h[None, :]
        gap = float(np.max(np.abs(Kz - Klz)) / max(1.0, float(np.max(np.abs(Klz)))))
        gains.append(LmiCheck("lemma1.gain", i, gap, gap <= 1e-6))
    form = str(lookup_or(t2, "form", PAPER_FORM))
    _, rows = _rows_check(lookup_or(t2, "rows", None), n, slabs)
    theorem2 = list(check_blocks(theorem2_blocks(h, n, slabs, t2["P"], S, t2["eta0"], t2["eta"],
                                                 list(t2["eps"]), form=form, rows=rows,
                                                 young=young_weight(t2)), margin))
    inv_rows: list[LmiCheck] = []
    inv = lookup_or(data, "certificate.invariant_set", None)
    if inv is not None:
        lower = np.asarray(lookup(data, "region.lower"), float)
        upper = np.asarray(lookup(data, "region.upper"), float)
        inv_rows = list(check_blocks(invariant_blocks(h, lower, upper, inv["P"], inv["level"]),
                                     margin))
        gap = float(np.max(np.abs(np.asarray(inv["P"], float) - np.asarray(t2["P"], float))
                           * np.outer(h, h)))
        inv_rows.append(LmiCheck("invariant.lyapunov", None, gap, gap <= 1e-9))
    return {"lemma1": lemma1, "gains": gains, "theorem2": theorem2, "invariant_set": inv_rows}


def _lmi_rows(data: dict) -> list[LmiCheck]:
    """Lemma 1 (of the stored gains), Theorem 2 and the invariant-set blocks."""
    g = lmi_groups(data)
    return g["lemma1"] + g["gains"] + g["theorem2"] + g["invariant_set"]


def _record_rows(data: dict) -> list[LmiCheck]:
    """The numbers that decide the LMIs, against the records they must agree with."""
    n, raw, slabs = _slab_dicts(data)
    margin = float(lookup(data, "certificate.margin"))
    S = np.asarray(lookup(data, "gains.S"), float)
    t2 = lookup(data, "certificate.theorem2")
    eps = list(t2["eps"])
    lower = np.asarray(lookup(data, "region.lower"), float)
    upper = np.asarray(lookup(data, "region.upper"), float)
    rows_row, rows = _rows_check(lookup_or(t2, "rows", None), n, slabs)
    checks = _scalar_checks(margin, _decay(data))
    checks.append(rows_row)
    checks += _origin_offset_checks(slabs)
    checks += _partition_checks(data, raw, lower, upper)
    checks += _eps_checks(data, raw, eps, lower, upper)
    checks += _theorem1_checks(data, S, n, rows, eps, len(raw))
    return checks
