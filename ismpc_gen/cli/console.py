"""The command line's printing helpers: the console, one-line errors on stderr, the tables
(the design search's attempts, the per-LMI checks) and what a failing check says."""

from __future__ import annotations

import contextlib
import io
import os
import sys


@contextlib.contextmanager
def native_output_to_stderr():
    """Send what native code writes to file descriptor 1 (SCS prints "WARNING - large
    complementary slackness residual" with ``printf``, whatever its ``verbose``) to stderr
    for the duration, so that ``--json`` output on stdout stays one JSON document. Python's
    own ``sys.stdout`` keeps writing where it did: when it is file descriptor 1, to a duplicate
    of it; when it is something else (a pipe the caller set, a test's capture), untouched. Pool
    workers started inside inherit the redirected descriptor."""
    try:
        sys.stdout.flush()
        real = sys.stdout.fileno() == 1
    except (AttributeError, OSError, ValueError, io.UnsupportedOperation):
        real = False
    try:
        saved = os.dup(1)
    except OSError:                     # no descriptor 1 at all: nothing to protect
        yield
        return
    os.dup2(2, 1)
    old = sys.stdout
    if real:
        sys.stdout = io.TextIOWrapper(os.fdopen(os.dup(saved), "wb"), encoding=old.encoding,
                                      errors=old.errors, line_buffering=True)
    try:
        yield
    finally:
        if real:
            sys.stdout.flush()
            sys.stdout.close()
            sys.stdout = old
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
