"""The row every check of a design produces: :class:`LmiCheck` (a leaf module).

:mod:`ismpc_gen.certify` (the LMI and record checks) and :mod:`ismpc_gen.prove` (the interval
proof of the error model) both return these rows, and ``certify.prove`` runs the prover, so
the row type sits below both: the prover imports it from here, not from the checker.
``ismpc_gen.certify.LmiCheck`` is this class.
"""

from __future__ import annotations

from dataclasses import dataclass

__all__ = ["LmiCheck"]


@dataclass(frozen=True)
class LmiCheck:
    """One re-checked row: an LMI block (largest eigenvalue, must be <= -margin) or a record check.

    For a record check (``theorem2.eps``, ``partition.par3``, ...) ``max_eig`` holds the signed
    relative shortfall or gap (``<= 0`` or tiny passes) and ``detail`` says what is wrong.
    ``warning`` is set on a row that passes but whose claim does not cover the plant (explicit
    or sampled eps below an attained lower bound of the sup they stand for): ``ok`` stays True.
    """

    label: str               # e.g. "lemma1.origin", "lemma1.slab", "theorem2.slab", "invariant.box"
    slab: int | None
    max_eig: float
    ok: bool
    warning: str | None = None
    detail: str = ""

