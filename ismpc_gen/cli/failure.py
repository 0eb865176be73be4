"""What ``design`` writes when the search finds no certified design: ``attempts.json`` and
``report.md`` (every attempt, the closest miss and the ranked next steps)."""

from __future__ import annotations

import json
from pathlib import Path

from .console import ATTEMPT_COLUMNS, _attempt_rows


def _failure_dir(args) -> Path:
    """Where a failed ``design`` writes its record: ``-o DIR``, else ``generated/<name>``."""
    if args.output:
        return Path(args.output)
    from ..spec import load_spec

    return Path("generated") / load_spec(args.spec).name


def _table_rows(table) -> list[dict]:
    """The per-LMI rows of an :class:`InfeasibleError` as records."""
    out = []
    for c in table:
        label, slab, val = (c.label, c.slab, c.max_eig) if hasattr(c, "label") else c[:3]
        out.append({"label": str(label), "slab": slab, "max_eig": _finite(val),
                    "detail": getattr(c, "detail", "") or ""})
    return out


def _finite(v):
    import math

    return float(v) if v is not None and math.isfinite(float(v)) else None


def _next_steps(hint: str | None) -> tuple[str, list[str]]:
    """``(what binds, [next steps, most promising first])`` from a design-search hint
    (``"Binding: ... Next steps, most promising first: (1) ...; (2) ..."``)."""
    import re

    text = hint or ""
    head, sep, tail = text.partition("Next steps, most promising first:")
    if not sep:
        return "", [text] if text else []
    head = head.strip().rstrip(".")
    head = head[:1].lower() + head[1:]
    steps = [t.strip(" ;.") for t in re.split(r"\(\d+\)\s", tail) if t.strip(" ;.")]
    return head, steps


def _failure_files(spec_src: str, exc) -> dict[str, bytes]:
    """``attempts.json`` and ``report.md`` of a design search that found no certified design:
    every attempt, the closest miss and the ranked next steps (what the terminal showed)."""
    import hashlib

    from ..spec import load_spec

    spec = load_spec(spec_src)
    binding, steps = _next_steps(exc.hint)
    rows = [{**a.record(), "seconds": round(float(getattr(a, "seconds", 0.0)), 3)}
            for a in exc.attempt_rows]
    record = {
        "schema": "ismpc-gen/attempts/1", "spec": spec.name, "origin": spec.origin,
        "spec_sha256": hashlib.sha256(spec.source.encode("utf-8")).hexdigest(),
        "exit_code": exc.exit_code, "result": "no certified design (infeasible)",
        "message": exc.message,
        "closest_miss": {"eps_margin": _finite(exc.eps_margin), "binding": binding,
                         "fastest_eigenvalue": _finite(exc.fastest),
                         "lmi_table": _table_rows(exc.table)},
        "next_steps": steps,
        "attempts": rows if rows else [{"line": line} for line in exc.attempts],
    }
    text = json.dumps(record, sort_keys=True, indent=1, allow_nan=False) + "\n"
    k = exc.eps_margin
    lines = [f"# {spec.name}: no certified design", "",
             f"`ismpc-gen design {spec_src}` found no certified design (exit 3). Every attempt, "
             "the per-LMI table of the closest miss and the next steps are in "
             "`attempts.json`; design.json and the code, if this directory has them, are from "
             "an earlier run.", "", f"**{exc.message}**", ""]
    if k is not None:
        lines += [f"Closest miss: Theorem 2 holds up to {100 * float(k):.3g}% of the eps it "
                  "needs" + (f"; {binding}" if binding else "") + ".", ""]
    if steps:
        lines += ["Next steps, most promising first:", ""]
        lines += [f"{n + 1}. {t}" for n, t in enumerate(steps)] + [""]
    cols = ATTEMPT_COLUMNS[:-1]
    lines += [f"Attempts ({len(exc.attempt_rows) or len(exc.attempts)}):", "",
              "| " + " | ".join(cols) + " |", "|" + "---|" * len(cols)]
    for a in exc.attempt_rows:
        lines.append("| " + " | ".join(str(c).replace("|", "\\|") for c in _attempt_rows([a])[0][
            -len(ATTEMPT_COLUMNS):-1]) + " |")
    if not exc.attempt_rows:
        lines = lines[:-2] + [f"- {line}" for line in exc.attempts]
    return {"attempts.json": text.encode("utf-8"),
            "report.md": ("\n".join(lines).rstrip() + "\n").encode("utf-8")}
