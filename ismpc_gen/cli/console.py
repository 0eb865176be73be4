"""The command line's printing helpers: the console, one-line errors on stderr, the tables
(the design search's attempts, the per-LMI checks) and what a failing check says."""

from __future__ import annotations

import contextlib
import io
import os
import sys

#: Where :func:`emit_json` writes while :func:`json_stdout` is active (None: ``sys.stdout``).
_JSON_STREAM = None


def emit_json(doc, indent: int | None = None) -> None:
    """Write ``doc`` as one JSON document (sorted keys) and a newline to the command's real
    stdout."""
    import json

    stream = _JSON_STREAM if _JSON_STREAM is not None else sys.stdout
    stream.write(json.dumps(doc, sort_keys=True, indent=indent) + "\n")
    stream.flush()


def emits_json(fn):
    """Mark a command function whose ``--json`` output is one document (:func:`json_stdout`)."""
    fn.emits_json = True
    return fn


@contextlib.contextmanager
def json_stdout():
    """While a ``--json`` command runs, everything but its one document goes to stderr: Python's
    ``sys.stdout`` (SCS prints "WARNING - large complementary slackness residual" through
    ``PySys_WriteStdout``, whatever its ``verbose``) and file descriptor 1 (a C library's
    ``printf``; pool workers started inside inherit it). :func:`emit_json` writes to the real
    stdout: a duplicate of descriptor 1 when ``sys.stdout`` was on it, else the object
    ``sys.stdout`` was (a pipe the caller set, a test's capture)."""
    global _JSON_STREAM
    old = sys.stdout
    try:
        old.flush()
        real = old.fileno() == 1
    except (AttributeError, OSError, ValueError, io.UnsupportedOperation):
        real = False
    try:
        saved = os.dup(1)
    except OSError:                     # no descriptor 1: only Python's stream is moved
        saved = None
    out = old
    if saved is not None:
        try:
            if real:
                out = io.TextIOWrapper(os.fdopen(os.dup(saved), "wb"), encoding=old.encoding,
                                       errors=old.errors)
            os.dup2(2, 1)
        except OSError:                 # no descriptor 2 to point at: leave descriptor 1
            if out is not old:
                out.close()
            out = old
            os.close(saved)
            saved = None
    sys.stdout, _JSON_STREAM = sys.stderr, out
    try:
        yield out
    finally:
        sys.stdout, _JSON_STREAM = old, None
        if out is not old:
            out.flush()
            out.close()
        if saved is not None:
            os.dup2(saved, 1)
            os.close(saved)


def _console(stderr: bool = False):
    import shutil

    from rich.console import Console

    width = max(110, shutil.get_terminal_size((110, 24)).columns)
    return Console(highlight=False, soft_wrap=True, width=width, stderr=stderr)


def _err(msg: str) -> None:
    print(f"ismpc-gen: {msg}", file=sys.stderr)


def _why(c) -> str:
    """What a failing check says: its detail, or its largest eigenvalue."""
    where = f" (slab {c.slab})" if c.slab is not None else ""
    detail = getattr(c, "detail", "")
    return f"{c.label}{where}: {detail}" if detail else \
        f"{c.label}{where} has max eigenvalue {c.max_eig:.3e}"


def _print_table(console, title: str, columns: list[str], rows: list[list[str]]) -> None:
    from rich.table import Table

    t = Table(title=title, title_justify="left")
    for c in columns:
        t.add_column(c, justify="right" if c not in ("label", "LMI", "check", "step") else "left")
    for r in rows:
        t.add_row(*r)
    console.print(t)


def _attempt_rows(attempts) -> list[list[str]]:
    """The design search's rows: slabs, Lemma 1 variant, eps point, result, margin, time (and
    first the box scale, when a region fallback or search probed other boxes)."""
    boxes = _boxes(attempts)
    out = []
    for a in attempts:
        out.append(([f"x{a.box_scale:.4g}"] if boxes else []) + [
            str(a.slabs), a.lemma1, a.eps, a.result,
            "-" if a.max_eig is None else f"{a.max_eig:.3g}",
            "-" if a.eps_scale is None else f"{a.eps_scale:.3g}", f"{a.seconds:.2f}"])
    return out


def _boxes(attempts) -> bool:
    """Whether some row ran off the spec's box (then the table gets a ``box`` column)."""
    return any(a.box_scale != 1.0 for a in attempts)


ATTEMPT_COLUMNS = ["slabs", "Lemma 1", "eps", "result", "Thm 2 max eig", "eps margin k", "s"]


def _live_warning(c, proved=frozenset()) -> str | None:
    """The warning of a check row, unless the interval proof settled it: a ``theorem2.eps``
    row of a slab whose eps ``proof.eps`` proved (``proved``: those slabs). ``certify``'s
    warning count and ``--verbose``'s "warn" rows both use it."""
    warning = getattr(c, "warning", None)
    if not warning or (getattr(c, "label", None) == "theorem2.eps" and c.slab in proved):
        return None
    return warning


def _lmi_rows(checks, proved=frozenset()) -> list[list[str]]:
    """Table rows: label, slab, value, status (FAIL, warn, ok), note; a warning the interval
    proof of slab ``proved`` settled is an "ok" row that says so."""
    rows = []
    for c in checks:
        label, slab, val = (c.label, c.slab, c.max_eig) if hasattr(c, "label") else c
        ok = getattr(c, "ok", None)
        warning = _live_warning(c, proved)
        status = "" if ok is None else ("FAIL" if not ok else ("warn" if warning else "ok"))
        note = getattr(c, "detail", "") if ok is False else (warning or "")
        if ok and not warning and getattr(c, "warning", None):
            note = "settled: the interval proof proved this slab's eps (proof.eps)"
        rows.append([str(label), "-" if slab is None else str(slab), f"{val:.3e}", status,
                     note or ""])
    return rows
