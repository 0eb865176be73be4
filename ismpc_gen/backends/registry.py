"""The backends, one line each: everything that lists backends derives from :data:`BACKENDS`.

Adding a backend: a folder ``ismpc_gen/backends/<lang>/`` with its :class:`~.base.Backend`
subclass, its templates in ``templates/<lang>/``, and one line here.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from pathlib import Path

from .base import Backend, Target
from .c import BACKEND as C
from .python import BACKEND as PYTHON

BACKENDS: tuple[Backend, ...] = (
    C,
    PYTHON,
)

#: Folders of a rendering that belong to the renderer but to no backend.
RENDER_DIRS = ("vectors",)


def backends() -> tuple[Backend, ...]:
    """The registered backends, in registry order."""
    return BACKENDS


def output_dirs(registered: tuple[Backend, ...] | None = None) -> tuple[str, ...]:
    """Output folders of every backend and of the renderer, in registry order."""
    seen: list[str] = []
    for b in BACKENDS if registered is None else registered:
        seen += [d for d in b.output_dirs if d not in seen]
    return tuple(seen + [d for d in RENDER_DIRS if d not in seen])


def code_suffixes(registered: tuple[Backend, ...] | None = None) -> tuple[str, ...]:
    """Suffixes of generated source files, in registry order."""
    seen: list[str] = []
    for b in BACKENDS if registered is None else registered:
        seen += [s for s in b.code_suffixes if s not in seen]
    return tuple(seen)


def keywords() -> frozenset[str]:
    """Words no spec name may take: every backend's language keywords."""
    return frozenset().union(*(b.keywords for b in BACKENDS))


def generated_names() -> frozenset[str]:
    """Identifiers some generated code defines beside the spec's names."""
    return frozenset().union(*(b.generated_names for b in BACKENDS))


def languages() -> str:
    """The languages for messages: ``"C or Python"``."""
    return " or ".join(b.label for b in BACKENDS)


def precisions() -> tuple[str, ...]:
    """Every precision some backend renders in (``--precision`` choices), in registry order;
    the first is the default."""
    seen: list[str] = []
    for b in BACKENDS:
        seen += [p for p in b.precisions if p not in seen]
    return tuple(seen)


def rendered_precision(directory: Path, name: str) -> str:
    """The precision the rendering of ``name`` in ``directory`` was made with: the first
    backend whose files state it (:meth:`~.base.Backend.rendered_precision`), else the default
    (the first of :func:`precisions`)."""
    for b in BACKENDS:
        found = b.rendered_precision(directory, name)
        if found is not None:
            return found
    return precisions()[0]


def targets() -> tuple[Target, ...]:
    """Every verification target of every backend, in registry order."""
    return tuple(t for b in BACKENDS for t in b.targets)


def target(name: str) -> Target:
    """The target called ``name`` (KeyError if none)."""
    for t in targets():
        if t.name == name:
            return t
    raise KeyError(name)


def target_names() -> tuple[str, ...]:
    """Names of every verification target (``--target`` choices), in registry order."""
    return tuple(t.name for t in targets())


class LiveTuple(Sequence):
    """A read-only sequence recomputed from the registry at every use.

    Module constants such as ``output.MANAGED_DIRS`` are these, so that a backend added to
    :data:`BACKENDS` (even at run time, in a test) is seen without editing the module.
    """

    def __init__(self, compute: Callable[[], tuple]) -> None:
        self._compute = compute

    def __getitem__(self, index):
        return self._compute()[index]

    def __len__(self) -> int:
        return len(self._compute())

    def __eq__(self, other: object) -> bool:
        return tuple(self) == (tuple(other) if isinstance(other, Sequence) else other)

    def __hash__(self) -> int:
        return hash(tuple(self))

    def __repr__(self) -> str:
        return repr(tuple(self))
