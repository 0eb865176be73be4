"""The Python API: the command line's everyday use, for notebooks and scripts.

A facade like :mod:`ismpc_gen.cli` (it may import every stage; nothing imports it but the lazy
exports of :mod:`ismpc_gen` and the call hook of :mod:`ismpc_gen.design`)::

    import ismpc_gen

    spec = ismpc_gen.load_spec("duffing")              # a file, or a built-in example name
    d = ismpc_gen.design(spec, delta=0.02)             # options override the spec's [design]
    d.verdict                                          # value and reason
    d.certified_set                                    # P, level, extent, axis intercepts
    run = d.simulate({"x": 0.3})                       # a SimResult
    d.render("out/duffing")                            # the C and Python, design.json
    c = d.controller([0.3, 0.0])                       # the generated Python Controller
    u = c.step([0.3, 0.0])
    d.save("out/duffing")                              # design.json only

``ismpc_gen.design`` is also the module of the design record (``ismpc_gen.design.Design``, the
typed view of design.json); calling it runs :func:`design`. The object returned here is this
module's :class:`Design`, which wraps that record (``.record``).
"""

from __future__ import annotations

import tempfile
from collections.abc import Mapping
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from . import design as design_mod
from .errors import InputError
from .progress import SILENT, Progress
from .spec import Spec, with_options
from .spec import load_spec as _load_spec

__all__ = ["CertifiedSet", "Design", "Verdict", "design", "load_design", "load_spec"]


def load_spec(source: str | Path) -> Spec:
    """Load and validate a spec: a TOML path or a built-in example name (``ismpc-gen
    examples`` lists them: ``pendulum``, ``chua``, the corpus plants such as ``duffing``).

    Raises
    ------
    SpecError
        On the first validation failure, naming the field (with did-you-mean suggestions).
    """
    return _load_spec(source)


# ----------------------------------------------------------------------------- records

@dataclass(frozen=True)
class Verdict:
    """What the design is certified for: ``value`` (``"certified for the plant"``, ``"certified
    for the given eps"`` or ``"not certified"``) and why."""

    value: str
    reason: str
    attained_ratio: float | None = None
    #: which loop the verdict covers: "implemented loop at dt = 0.001 s in single precision",
    #: or how far the implemented loop falls short (:func:`ismpc_gen.verdict.loop_claim`)
    loop: str = ""

    @property
    def certified_for_plant(self) -> bool:
        from .verdict import PLANT

        return self.value == PLANT

    @property
    def implemented_loop_certified(self) -> bool:
        """True when the loop the generated code runs is certified at the spec's sample time."""
        return self.loop.startswith("implemented loop at dt")

    @property
    def headline(self) -> str:
        """The one verdict line the header, report.md, ``design`` and ``certify`` print."""
        from .verdict import compose

        return compose(self.value, self.loop)

    def __str__(self) -> str:
        return f"{self.headline}: {self.reason}"

    def __repr__(self) -> str:
        return f"Verdict({self.headline!r},\n  reason={self.reason!r})"


@dataclass(frozen=True, eq=False)
class CertifiedSet:
    """The certified set of initial states ``{xbar = [x; u] : xbar^T P xbar <= level}``.

    By variable name (states, then inputs):

    - ``axis_intercepts``: ``sqrt(level / P_kk)``, where the axis of ``xbar_k`` meets the
      boundary (a start with only that variable non-zero), design.json's
      ``invariant_set.axis_intercepts``. Not a bound on ``|xbar_k|`` over the set.
    - ``extent``: ``sqrt(level (P^-1)_kk)``, the set's extent along ``xbar_k`` with the other
      variables free: every point of the set has ``|xbar_k| <= extent[k]``, and one attains it
      (design.json's ``invariant_set.extent``).
    """

    P: np.ndarray
    level: float
    variables: tuple[str, ...]
    axis_intercepts: Mapping[str, float]
    extent: Mapping[str, float]

    @property
    def half_widths(self) -> Mapping[str, float]:
        """Deprecated name of :attr:`axis_intercepts` (where each axis meets the boundary; not
        a bound on the set: :attr:`extent` is)."""
        return self.axis_intercepts

    def V(self, xbar) -> float:
        """``xbar^T P xbar`` (inside the set when ``<= level``)."""
        xb = np.asarray(xbar, dtype=float).reshape(len(self.variables))
        return float(xb @ self.P @ xb)

    def contains(self, x, u=None) -> bool:
        """Whether the start ``[x; u]`` (``u`` zeros by default) lies in the set."""
        x = np.asarray(x, dtype=float).ravel()
        u = np.zeros(len(self.variables) - len(x)) if u is None else \
            np.asarray(u, dtype=float).ravel()
        return self.V(np.concatenate([x, u])) <= self.level

    def boundary_point(self, direction) -> np.ndarray:
        """The point of the boundary (``V = level``) along ``direction`` from the origin."""
        d = np.asarray(direction, dtype=float).reshape(len(self.variables))
        q = float(d @ self.P @ d)
        if not q > 0:
            raise InputError("direction must be non-zero", field="direction")
        return d * np.sqrt(self.level / q)

    def __repr__(self) -> str:
        over = ", ".join(self.variables)
        return (f"CertifiedSet(xbar^T P xbar <= {self.level:.6g} over [{over}];\n"
                f"  extent (others free): {_bounds(self.extent)};\n"
                f"  axis intercepts (others 0): {_values(self.axis_intercepts)})")


def _bounds(by_name: Mapping[str, float]) -> str:
    return ", ".join(f"|{k}| <= {v:.4g}" for k, v in by_name.items())


def _values(by_name: Mapping[str, float]) -> str:
    return ", ".join(f"{k} {v:.4g}" for k, v in by_name.items())


# ----------------------------------------------------------------------------- the design

class Design:
    """A solved design: the record (:class:`ismpc_gen.design.Design`, ``.record``), with the
    everyday operations. Build it with :func:`design` or :func:`load_design`."""

    def __init__(self, record: design_mod.Design, *, spec: Spec | None = None,
                 synthesis=None, notes: tuple[str, ...] = ()):
        self.record = record
        self.spec = spec
        self.synthesis = synthesis
        self.notes = tuple(notes)
        self._rendered: Path | None = None
        self._scratch: tempfile.TemporaryDirectory | None = None

    # -- views
    @property
    def name(self) -> str:
        return self.record.name

    @property
    def states(self) -> tuple[str, ...]:
        return self.record.states

    @property
    def inputs(self) -> tuple[str, ...]:
        return self.record.inputs

    @property
    def verdict(self) -> Verdict:
        """The verdict the design stage recorded (``ismpc-gen certify`` re-checks it)."""
        cert = self.record.certificate
        v = None if cert is None else cert.verdict
        if v is None:
            from .verdict import NOT_CERTIFIED

            return Verdict(NOT_CERTIFIED, "the record carries no certificate")
        from .verdict import loop_claim

        return Verdict(v.value, v.reason, v.attained_ratio, loop_claim(self.record.data)[1])

    @property
    def certified_set(self) -> CertifiedSet | None:
        """The certified set of initial states, or None when the design has none."""
        inv = self.record.invariant_set
        if inv is None:
            return None
        names = self.states + self.inputs
        P = np.array(inv.P, dtype=float)
        from .reference import set_widths

        ai, ex = set_widths(inv)
        return CertifiedSet(P, float(inv.level), names, dict(zip(names, map(float, ai))),
                            dict(zip(names, map(float, ex))))

    # -- operations
    def simulate(self, x0, *, u0=None, t_end: float | None = None, mode: str = "continuous",
                 **options):
        """Simulate the closed loop from ``x0`` (array, mapping name -> value, or text
        ``"x=0.3,v=0"``); see :func:`ismpc_gen.simulate.simulate` for ``options``. ``t_end``
        (in the design's time unit) defaults to the design's own decay time, as ``ismpc-gen
        simulate`` chooses it (``SimResult.t_end_note`` says how).

        Returns
        -------
        ismpc_gen.simulate.SimResult
        """
        from .simulate import simulate

        return simulate(self.record, x0, u0=u0, t_end=t_end, mode=mode, **options)

    def render(self, directory: str | Path, *, precision: str = "double") -> Path:
        """Write the generated C and Python (and design.json, vectors/) into ``directory``
        (replaced atomically); returns it."""
        from .output import write_tree
        from .render import render

        out = Path(directory)
        write_tree(out, render(self.record, precision=precision))
        self._rendered = out
        return out

    def controller(self, x0=None, u0=None):
        """The generated pure-Python ``Controller``, started at ``x0`` (zeros by default) and
        ``u0``: loaded from the rendering (the last :meth:`render`, else a scratch one), not a
        re-implementation. ``step(x, dt=None)`` returns the input as a list."""
        from .simulate import load_generated_controller

        if self._rendered is None:
            self._scratch = tempfile.TemporaryDirectory(prefix=f"ismpc-{self.name}-")
            self.render(self._scratch.name)
        found = sorted((self._rendered / "python").glob("*.py"))
        if not found:
            raise InputError(f"{self._rendered} holds no generated Python module",
                             field="controller", hint="Call render() again")
        cls = load_generated_controller(found[0])
        x0 = [0.0] * len(self.states) if x0 is None else [float(v) for v in
                                                            np.ravel(x0)]
        return cls(x0, None if u0 is None else [float(v) for v in np.ravel(u0)])

    def save(self, directory: str | Path) -> Path:
        """Write ``design.json`` into ``directory`` (created); returns the file's path."""
        out = Path(directory)
        out.mkdir(parents=True, exist_ok=True)
        path = out / "design.json"
        design_mod.save(self.record, path)
        return path

    def __repr__(self) -> str:
        r = self.record
        cs = self.certified_set
        lines = [f"Design({self.name!r}: {self.verdict.value}; states {', '.join(r.states)}; "
                 f"inputs {', '.join(r.inputs)}; {len(r.slabs)} slabs; sha256 {r.sha256[:12]})"]
        if cs is not None:
            lines.append(f"  certified set: {_bounds(cs.extent)} (extent, others free)")
        return "\n".join(lines)


# ----------------------------------------------------------------------------- the pipeline

def _script_safe_workers() -> int | None:
    """None (all cores) unless ``__main__`` is a script file, whose unguarded top level the
    pool's workers would run again: then 1 (serial)."""
    import sys

    main = sys.modules.get("__main__")
    if getattr(main, "__file__", None) and getattr(main, "__spec__", None) is None:
        return 1
    return None


def design(spec: Spec | str | Path, *, workers: int | None = None,
           bounds_file: str | Path | None = None, progress: Progress = SILENT,
           **options) -> Design:
    """Run the pipeline (bounds, synthesis, design record) on ``spec``.

    Parameters
    ----------
    spec
        A :class:`~ismpc_gen.spec.Spec`, a TOML path or a built-in example name.
    workers
        Processes for the bounds stage. Default: all cores from a notebook or an interactive
        session; 1 (serial, the same results) from a plain script, because a process pool's
        workers re-import a script's ``__main__`` and a script without an
        ``if __name__ == "__main__":`` guard would run again in each of them. Pass a number
        (from a guarded script) to use a pool anyway.
    bounds_file
        Reuse the bounds of ``ismpc-gen bounds SPEC --json > FILE`` (checked against the
        spec's sha256, mode and bounds options, as ``design --bounds``).
    progress
        A :class:`~ismpc_gen.progress.Progress` reporter (silent by default).
    **options
        ``[design]`` keys (:data:`ismpc_gen.options.OPTIONS`), overriding the spec's; validated
        like the spec (an unknown name is an error with the closest names).

    Returns
    -------
    Design

    Raises
    ------
    SpecError
        An invalid spec or option.
    InfeasibleError
        No certified design (``.table`` has the per-LMI rows).
    """
    from .options import REGION_SEARCH
    from .pipeline import run

    sp = spec if isinstance(spec, Spec) else load_spec(spec)
    sp = with_options(sp, options)
    if sp.design.region == REGION_SEARCH and bounds_file is not None:
        raise InputError("cannot be combined with region = \"search\"", field="bounds_file")
    got = run(sp, bounds_file=bounds_file, progress=progress,
              workers=_script_safe_workers() if workers is None else workers)
    return Design(got.design, spec=sp, synthesis=got.synthesis, notes=got.notes)


def load_design(path: str | Path) -> Design:
    """A design from its design.json (or its directory); validated, not re-certified (``ismpc-gen
    certify`` does that)."""
    return Design(design_mod.load(path))
