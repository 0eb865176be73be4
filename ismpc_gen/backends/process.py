"""Running the tools a backend's checks call: one subprocess with its output captured
(:func:`run`, a missing program a :class:`~ismpc_gen.errors.ToolchainError` naming its Debian
package), and the lines of it a failed check reports (:func:`failure`, :func:`tail`).

A leaf of the backends: it imports no stage.
"""

from __future__ import annotations

import os
import subprocess
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

from ..errors import ToolchainError
from . import registry

__all__ = ["APT_PACKAGES", "Result", "failure", "run", "tail"]

#: tool -> Debian package that provides it (for the ToolchainError hint).
APT_PACKAGES = {tool: pkg for t in registry.targets() for tool, pkg in t.packages.items()}


@dataclass(frozen=True)
class Result:
    """What a run of a tool gave: exit status, output, and whether it timed out."""

    returncode: int
    stdout: str
    stderr: str
    timed_out: bool = False


def run(cmd: Sequence[str], *, cwd: Path | None = None, timeout: float = 300,
        env: dict | None = None) -> Result:
    """Run ``cmd`` (output captured as text, ``env`` added to the environment)."""
    try:
        proc = subprocess.run(list(cmd), cwd=cwd, capture_output=True, text=True,
                              errors="replace", timeout=timeout,
                              env=None if env is None else {**os.environ, **env})
    except subprocess.TimeoutExpired as exc:
        def _s(v):
            return v.decode(errors="replace") if isinstance(v, bytes) else (v or "")
        return Result(-1, _s(exc.stdout), _s(exc.stderr), timed_out=True)
    except FileNotFoundError:
        raise ToolchainError(f"`{cmd[0]}` is not installed", field="verify",
                             hint=f"Consider `apt-get install {APT_PACKAGES.get(cmd[0], cmd[0])}`"
                             ) from None
    return Result(proc.returncode, proc.stdout, proc.stderr)


def tail(text: str, lines: int = 12) -> str:
    """The last ``lines`` non-empty lines of ``text`` (with how many were left out)."""
    rows = [r for r in text.strip().splitlines() if r.strip()]
    if len(rows) > lines:
        rows = [f"... ({len(rows) - lines} more lines)"] + rows[-lines:]
    return "\n".join(rows)


def _head(text: str, lines: int = 8) -> str:
    rows = [r for r in text.strip().splitlines() if r.strip()]
    if len(rows) > lines + 1:
        rows = rows[:lines] + [f"... ({len(rows) - lines - 1} more lines)", rows[-1]]
    return "\n".join(rows)


def failure(res: Result, what: str, *, head: bool = False) -> str:
    """A failed check's detail: ``what``, the exit status (or the timeout) and the end of the
    output (its start, with ``head``)."""
    text = res.stdout + res.stderr if head else res.stderr + res.stdout
    body = _head(text) if head else tail(text)
    if res.timed_out:
        return f"{what}: timed out\n{body}"
    return f"{what}: exit status {res.returncode}\n{body}"
