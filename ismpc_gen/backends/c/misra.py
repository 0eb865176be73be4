"""MISRA C:2012 in one place: the Advisory deviations the generated library declares, the
reader of that table in a rendered header, the parser of ``cppcheck --addon=misra`` output and
the verdict comparing the two.

The table (:data:`MISRA_DEVIATIONS`, counted per rendering by :func:`deviation_table`) is what
``templates/c/ismpc.h.j2`` prints; :func:`misra_deviations` reads it back from a rendered
header, and the ``misra c:2012 (cppcheck)`` host check
(:func:`~ismpc_gen.backends.c.host.run_misra`) runs cppcheck with :data:`MISRA_CPPCHECK` and
holds its findings (:func:`misra_findings`) to that table (:func:`misra_verdict`). Pure text
work: it imports nothing but the standard library (the C backend's configuration reads it at
import).
"""

from __future__ import annotations

import re
from pathlib import Path

__all__ = ["MISRA_CPPCHECK", "MISRA_DEVIATIONS", "SINGLE_USE_TABLES", "deviation_table",
           "misra_deviations", "misra_findings", "misra_verdict"]

#: MISRA C:2012 Advisory rules the generated library deviates from, with the reason; every
#: other rule (Mandatory, Required, the other Advisory ones) must have no finding (``ismpc-gen
#: verify`` runs ``cppcheck --addon=misra``). The counts are those of one rendering
#: (:func:`deviation_table`).
MISRA_DEVIATIONS = {
    "2.5": "the header's macros (IDX_*, AXIS_INTERCEPT_*, EXTENT_*, SAMPLE_TIME, VERDICT...) "
           "are the caller's interface, not used by the library itself",
    "8.9": "the constant tables stay together at file scope, so a review diff of the gains "
           "reads in one place (block-scope statics compile the same)",
    "19.2": "the NaN/Inf test reads the IEEE bit pattern through a union: memcpy would break "
            "the required 21.15, isfinite() is folded by -ffinite-math-only",
}

#: File-scope tables of ``ismpc.c.j2`` each read by a single function (rule 8.9), without
#: ``k_P`` (the certified set's matrix, present only when the record has a set) and a
#: partition's cell tables ``k_cut<d>`` (one per added direction).
SINGLE_USE_TABLES = 13

#: MISRA C:2012 through cppcheck's addon (C99); findings are ``misra-c2012-<rule>``.
MISRA_CPPCHECK = ("--addon=misra", "--std=c99", "--enable=style", "-q",
                  "--template={file}:{line}:{id}")

_DEVIATION_ROW = re.compile(r"^\s*\*\s+(\d+\.\d+)\s+Advisory\s+(\d+)\s", re.M)
_FINDING = re.compile(r"^(.*):(\d+):misra-c2012-(\d+\.\d+)\s*$")


def deviation_table(common: dict) -> list[dict]:
    """The Advisory deviations of one rendering, as the header template prints them.

    Parameters
    ----------
    common : dict
        The common template context of the rendering (its ``variables``,
        ``axis_intercepts``, ``extent`` and ``certified_set`` entries are read).

    Returns
    -------
    list of dict
        One ``{"rule", "count", "reason"}`` row per rule of :data:`MISRA_DEVIATIONS`, in its
        order; ``count`` is how many findings of the rule the rendering has.
    """
    per_variable = 1 + bool(common["axis_intercepts"]) + bool(common["extent"])
    # IDX_*, AXIS_INTERCEPT_*, EXTENT_* per variable + SAMPLE_TIME, VERDICT, HAS_CERTIFIED_SET
    unused_macros = per_variable * len(common["variables"]) + 3
    # a partition into cells adds one breakpoint table per added direction (k_cut<d>)
    tables = SINGLE_USE_TABLES + (1 if common["certified_set"] else 0) + \
        len(common.get("directions") or ())
    counts = {"2.5": unused_macros, "8.9": tables, "19.2": 2}
    return [{"rule": r, "count": counts[r], "reason": why} for r, why in MISRA_DEVIATIONS.items()]


def misra_deviations(header_text: str) -> dict[str, int]:
    """The Advisory deviation table a generated header declares.

    Parameters
    ----------
    header_text : str
        The text of ``c/<name>_ismpc.h``.

    Returns
    -------
    dict
        ``{rule: count}`` for every row of the header's table (the rows
        :func:`deviation_table` rendered).
    """
    return {rule: int(count) for rule, count in _DEVIATION_ROW.findall(header_text)}


def misra_findings(output: str) -> dict[str, list[str]]:
    """The MISRA findings in cppcheck's output.

    Parameters
    ----------
    output : str
        What ``cppcheck`` printed with the :data:`MISRA_CPPCHECK` template
        (``file:line:id`` lines; the ones of other checkers are ignored).

    Returns
    -------
    dict
        ``{rule: ["file:line", ...]}`` (file names without their folder).
    """
    found: dict[str, list[str]] = {}
    for line in output.splitlines():
        m = _FINDING.match(line.strip())
        if m:
            found.setdefault(m[3], []).append(f"{Path(m[1]).name}:{m[2]}")
    return found


def misra_verdict(found: dict[str, list[str]], declared: dict[str, int]) -> tuple[bool, str]:
    """Compare the findings with the declared deviations.

    Any rule outside the table, or a deviated rule found more often than declared, fails; no
    finding at all while some are declared means cppcheck did not analyse the file (e.g. an
    ``#error`` branch), and fails.

    Parameters
    ----------
    found : dict
        The findings (:func:`misra_findings`).
    declared : dict
        The header's table (:func:`misra_deviations`).

    Returns
    -------
    tuple of (bool, str)
        Whether the library complies, and the check's detail.
    """
    bad = [f"rule {rule} (not a listed deviation): {', '.join(where[:6])}"
           + (f" (+{len(where) - 6})" if len(where) > 6 else "")
           for rule, where in sorted(found.items()) if rule not in declared]
    bad += [f"rule {rule}: {len(found[rule])} findings, {declared[rule]} declared: "
            f"{', '.join(found[rule][:6])}"
            for rule in sorted(declared) if len(found.get(rule, ())) > declared[rule]]
    if not found and any(declared.values()):
        bad.append("no finding at all, while the header declares deviations: cppcheck did "
                   "not analyse the file")
    table = ", ".join(f"{rule} x{len(found.get(rule, ()))}/{declared[rule]}"
                      for rule in sorted(declared, key=lambda r: tuple(map(int, r.split(".")))))
    if bad:
        return False, "MISRA C:2012 findings outside the deviations:\n" + "\n".join(bad)
    return True, (f"0 findings outside the Advisory deviations ({table} "
                  "found/declared); no Mandatory or Required finding")

