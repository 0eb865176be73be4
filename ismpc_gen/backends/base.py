"""What a backend is: its files, printer, context, reserved names and verification targets.

This module is a leaf: it imports no stage of the pipeline (render, verify, synthesis...), so
the spec, the renderer and the verifier can all read the registry.
"""

from __future__ import annotations

import importlib.resources
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Protocol

#: Fuzzed ``step`` calls per precision by default (``verify(fuzz_steps=...)``; the issue asks
#: for at least 10^5).
FUZZ_STEPS = 100_000
#: Every exported name of a rendering starts with ``<name><PREFIX_SUFFIX>``.
PREFIX_SUFFIX = "_ismpc"


def symbol_prefix(name: str) -> str:
    """The prefix of every generated symbol and file of the design ``name`` (``chua_ismpc``)."""
    return f"{name}{PREFIX_SUFFIX}"


def template_root() -> Path:
    """The top-level ``templates/`` folder.

    Installed wheel: ``ismpc_gen/templates``; source checkout: ``<repo>/templates``.
    """
    try:
        packaged = importlib.resources.files("ismpc_gen") / "templates"
        if packaged.is_dir():
            return Path(str(packaged))
    except (ModuleNotFoundError, TypeError):  # pragma: no cover - odd loaders
        pass
    return Path(__file__).resolve().parent.parent.parent / "templates"


class Printer(Protocol):
    """Prints a number as a literal of the backend's language."""

    def lit(self, value: float) -> str:  # pragma: no cover - protocol
        ...


@dataclass(frozen=True)
class OutputFile:
    """One template and the file it renders to.

    Parameters
    ----------
    template : str
        Path inside the backend's template folder (``ismpc.c.j2``).
    output : str
        Relative output path; ``{prefix}`` is replaced by :func:`symbol_prefix`.
    context : str
        Which of the backend's contexts (:meth:`Backend.contexts`) the template reads.
    states_precision : bool
        Whether the preamble names the precision the file was rendered in.
    """

    template: str
    output: str
    context: str = "main"
    states_precision: bool = True

    def path(self, name: str) -> str:
        """The output path for the design ``name``."""
        return self.output.format(prefix=symbol_prefix(name))


@dataclass(frozen=True)
class RenderJob:
    """What a backend's context is built from (one :func:`ismpc_gen.render.render` call)."""

    design: Any                  # ismpc_gen.design.Design
    constants: Any               # ismpc_gen.reference.Constants
    precision: str
    vectors: dict
    tolerance: Mapping[str, float]


@dataclass(frozen=True)
class Check:
    """One verification step of a target.

    Parameters
    ----------
    name : str
        Row name; ``{this}``/``{other}`` become the committed and the other precision.
    run : callable or None
        ``run(state) -> (ok, detail)``. None: the check is only a placeholder (see
        ``if_failed``).
    group : str
        The selectable group (``verify(checks=...)``); empty: always run.
    tools : tuple of str
        Tools the check calls (for the toolchain hint).
    requires : callable, optional
        ``requires(state) -> bool``; when false the check is not run.
    skip_reason : str, optional
        When ``requires`` is false: record a failed "not run: <reason>" row (else no row).
    if_failed : tuple of (str, str), optional
        When the check fails, also record the "not run" row ``(name, reason)``.
    """

    name: str
    run: Callable[[Any], tuple[bool, str]] | None
    group: str = ""
    tools: tuple[str, ...] = ()
    requires: Callable[[Any], bool] | None = None
    skip_reason: str | None = None
    if_failed: tuple[str, str] | None = None

    def title(self, state: Any) -> str:
        """The row name for this run (precisions filled in)."""
        return fill(self.name, state)


def fill(name: str, state: Any) -> str:
    """A row name with ``{this}``/``{other}`` replaced by the state's committed and other
    precision (empty when the state has none)."""
    return name.format(this=getattr(state, "this", ""),
                       other=getattr(state, "other_precision", ""))


@dataclass(frozen=True)
class RunOptions:
    """Options of one ``verify`` run that targets may read."""

    fuzz_steps: int
    seed: int
    qemu_timeout: float
    enabled: frozenset[str] | None = None      # selected groups (None: all)
    #: What the runner (:func:`ismpc_gen.verify.verify`) lends the checks, so that the backends
    #: import no stage: ``render_into(design, root, precision) -> root`` writes the rendering
    #: of another precision into a scratch directory (the backend opens it);
    #: ``rounding_gamma(n, m, unit_roundoff) -> gamma_k`` bounds a chain of roundings
    #: (:func:`ismpc_gen.reference.rounding_gamma`).
    render_into: Callable[[Any, Path, str], Path] | None = None
    rounding_gamma: Callable[[int, int, float], float] | None = None

    def want(self, group: str) -> bool:
        """Whether the checks of ``group`` are selected."""
        return self.enabled is None or group in self.enabled


@dataclass(frozen=True)
class Target:
    """A verification target (``verify --target NAME``) a backend brings.

    Parameters
    ----------
    name : str
        The ``--target`` value.
    tools : tuple of str
        Tools the target needs, checked before any step runs.
    packages : mapping
        Tool -> Debian package that provides it (for the ToolchainError hint).
    checks : callable
        ``checks() -> sequence of Check`` (imported lazily: the checks build programs).
    state : callable
        ``state(design, committed, work, options) -> object`` the checks share
        (``committed``: what ``rendering`` opened); its ``report_fields()`` gives the extra
        :class:`~ismpc_gen.verify.VerifyReport` fields.
    groups : tuple of str
        Selectable check groups (``verify(checks=...)``).
    implied : mapping
        Group -> groups it needs (``nm`` reads the objects ``compile`` builds).
    extra_toolchain : callable, optional
        A further toolchain probe (raises ToolchainError), after ``tools``.
    core : tuple of str, optional
        The tools without which nothing runs (default: all of ``tools``); the others make
        their checks SKIPPED when missing (unless ``verify(require_all=True)``).
    probes : mapping
        Name -> ``probe() -> bool`` for components that are not programs on PATH (the clang
        sanitizer runtime); such a name may appear in ``tools`` and in a check's tools.
    rendering : callable, optional
        ``rendering(root, name) -> object``: the committed rendering of the design ``name``
        in the directory ``root`` as the checks read it (its files, its precision), passed to
        ``state``; raises :class:`~ismpc_gen.errors.InputError` when ``root`` is not a
        rendering. None: the checks get ``root`` itself.
    summary : callable, optional
        ``summary(report) -> list of str``: the lines :meth:`ismpc_gen.verify.VerifyReport.lines`
        prints below the table of steps (the target's figures: sizes, stack).
    """

    name: str
    tools: tuple[str, ...]
    packages: Mapping[str, str]
    checks: Callable[[], Sequence[Check]]
    state: Callable[..., Any]
    groups: tuple[str, ...] = ()
    implied: Mapping[str, tuple[str, ...]] = field(default_factory=dict)
    extra_toolchain: Callable[[], None] | None = None
    core: tuple[str, ...] | None = None
    probes: Mapping[str, Callable[[], bool]] = field(default_factory=dict)
    rendering: Callable[[Path, str], Any] | None = None
    summary: Callable[[Any], list[str]] | None = None

    def open(self, root: Path, name: str) -> Any:
        """The committed rendering in ``root`` (see ``rendering``)."""
        return root if self.rendering is None else self.rendering(root, name)

    @property
    def core_tools(self) -> tuple[str, ...]:
        """The tools a run needs whatever ``require_all`` says."""
        return self.tools if self.core is None else self.core


@dataclass(frozen=True)
class Backend:
    """The configuration of one code-generation backend.

    Subclasses set the fields and implement :meth:`printer` and :meth:`contexts`.

    Parameters
    ----------
    name : str
        Short name (the folder ``ismpc_gen/backends/<name>``).
    label : str
        Language name in messages ("C", "Python").
    template_folder : str
        Folder under the top-level ``templates/``.
    files : tuple of OutputFile
        The templates and their output files.
    code_suffixes : tuple of str
        Suffixes of the generated source files (listed in the report).
    keywords : frozenset of str
        Words of the language no spec name may take.
    generated_names : frozenset of str
        Identifiers the generated code defines beside the spec's names.
    targets : tuple of Target
        Verification targets.
    precisions : tuple of str
        The precisions the backend renders in (``render --precision``); the first is the
        default. A backend that computes in one precision whatever the rendering's (Python)
        lists only that one.
    """

    name: str
    label: str
    template_folder: str
    files: tuple[OutputFile, ...]
    code_suffixes: tuple[str, ...]
    keywords: frozenset[str] = frozenset()
    generated_names: frozenset[str] = frozenset()
    targets: tuple[Target, ...] = field(default=())
    precisions: tuple[str, ...] = ("double",)

    def printer(self, precision: str) -> Printer:
        """The literal printer for ``precision``."""
        raise NotImplementedError

    def contexts(self, job: RenderJob, common: dict) -> dict[str, dict]:
        """Template contexts by name (see :attr:`OutputFile.context`).

        ``common`` holds what every backend prints (dimensions, names, every constant as a
        literal of :meth:`printer`).
        """
        return {"main": common}

    def rendered_precision(self, directory: Path, name: str) -> str | None:
        """The precision the rendering in ``directory`` was made with, as this backend's
        files state it (None: they do not say, or are not there)."""
        return None

    @property
    def output_dirs(self) -> tuple[str, ...]:
        """Top-level output folders this backend writes (sorted)."""
        return tuple(sorted({f.output.split("/", 1)[0] for f in self.files if "/" in f.output}))


class PrecisionPair:
    """For a target's shared state with a ``committed`` rendering: ``this`` is its precision,
    ``other_precision`` the other one (the checks render and build both)."""

    @property
    def this(self) -> str:
        return self.committed.precision

    @property
    def other_precision(self) -> str:
        return "single" if self.this == "double" else "double"
