"""Progress reporting shared by the long stages (bounds, synthesis, Monte Carlo).

Stages take an optional ``progress`` argument implementing :class:`Progress`. The CLI passes a
rich-backed reporter on a TTY and :data:`SILENT` otherwise (or with ``--quiet``). Stages never
print directly.
"""

from __future__ import annotations

import contextlib
import sys
from collections.abc import Iterator


class Progress:
    """Silent progress reporter; subclasses display something."""

    @contextlib.contextmanager
    def task(self, description: str, total: int | None = None) -> Iterator[Task]:
        yield Task()

    def log(self, message: str) -> None:
        """A one-line note about long work (e.g. 'slab 3: bracket [1.2, 1.21]')."""


class Task:
    def advance(self, amount: int = 1) -> None:
        pass

    def update(self, description: str) -> None:
        pass


SILENT = Progress()


class RichProgress(Progress):
    """Progress bars on stderr via rich."""

    def __init__(self) -> None:
        from rich.console import Console

        self.console = Console(stderr=True)

    @contextlib.contextmanager
    def task(self, description: str, total: int | None = None) -> Iterator[Task]:
        from rich.progress import (
            BarColumn,
            MofNCompleteColumn,
            SpinnerColumn,
            TextColumn,
            TimeElapsedColumn,
        )
        from rich.progress import Progress as _RP

        with _RP(SpinnerColumn(), TextColumn("{task.description}"), BarColumn(),
                 MofNCompleteColumn(), TimeElapsedColumn(), console=self.console,
                 transient=True) as bar:
            tid = bar.add_task(description, total=total)

            class _T(Task):
                def advance(self, amount: int = 1) -> None:
                    bar.advance(tid, amount)

                def update(self, desc: str) -> None:
                    bar.update(tid, description=desc)

            yield _T()

    def log(self, message: str) -> None:
        self.console.print(message, highlight=False)


def default(quiet: bool = False) -> Progress:
    """Rich progress on an interactive stderr, silent otherwise."""
    if quiet or not sys.stderr.isatty():
        return SILENT
    return RichProgress()
