"""ismpc-gen: certified integral sliding-mode parallel controllers from nonlinear plant models.

The pipeline (the paper's Algorithm 2), one module per stage, each a function from one frozen
record to the next:

    spec -> model -> bounds -> synthesis -> design -> simulate -> render -> verify

No stage imports a later one; :mod:`ismpc_gen.cli` and :mod:`ismpc_gen.api` import them all.

The Python API (:mod:`ismpc_gen.api`), loaded on first use so that ``import ismpc_gen`` stays
light::

    d = ismpc_gen.design(ismpc_gen.load_spec("duffing"), delta=0.02)

``ismpc_gen.design`` is the module of the design record (``ismpc_gen.design.Design``) and,
called, runs :func:`ismpc_gen.api.design`.
"""

# Before anything imports NumPy: pin OpenBLAS's kernels and threads (see ismpc_gen.numerics).
from . import numerics as _numerics

_numerics.pin()

__version__ = "0.1.0"

__all__ = ["__version__", "design", "load_design", "load_spec"]


class DesignModule(type(_numerics)):
    """The class of the module :mod:`ismpc_gen.design`: callable, ``ismpc_gen.design(spec,
    **options)`` runs the pipeline (:func:`ismpc_gen.api.design`), while
    ``ismpc_gen.design.Design`` stays the record. The API is imported at call time only: the
    design module imports no stage, and the package root (not a module of the import graph:
    it is loaded before any of them) is the API's facade."""

    def __call__(self, spec, **options):
        from . import api

        return api.design(spec, **options)


def __getattr__(name: str):
    """The API's names, imported on first use."""
    if name in ("load_spec", "load_design"):
        from . import api

        return getattr(api, name)
    if name == "design":
        import importlib

        return importlib.import_module(f"{__name__}.design")
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
