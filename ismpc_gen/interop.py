"""A design as python-control systems (optional extra ``pip install "ismpc-gen[control]"``).

Per slab ``i`` of a design (``design.json``, physical coordinates) two linear time-invariant
systems, as :class:`control.StateSpace`:

- the PALM (eq. ``pls``), ``x' = A_i x + B_i u + C_i``: the affine term is an extra input
  column held at 1, so the inputs are ``[u; 1]`` (the last one named ``"one"``), the states and
  outputs ``x``::

      x' = [A_i, B_i, C_i] [x; u; 1],   y = x

- the nominal closed loop (eq. ``nomi``, the sliding motion without the switching term and
  without the PALM's error): the controller state is ``u``, integrated from ``udot = K_i xbar +
  D_i`` (the integral action; :mod:`ismpc_gen.reference` step 3 without the switching term,
  step 4's ``[Abar_i; K_i]`` and ``[C_i; D_i]``), so with ``xbar = [x; u]``::

      xbar' = Acl_i xbar + c_i,   Acl_i = [[A_i, B_i], [K_i]],   c_i = [C_i; D_i],
      y = xbar

  as a system with one input (``"one"``, held at 1) whose column is ``c_i``; states and outputs
  are ``xbar`` (the design's state names, then its input names).

The matrices are the design's float arrays exactly (no rescaling, no rounding). What the
design's Lemma 1 certificate (``certificate.lemma1``) promises about them, with ``a =
decay_rate`` and ``V = xbar^T W^-1 xbar``: on the origin slab ``Acl_0 W + W Acl_0^T + 2 a W <
0`` (so every eigenvalue of ``Acl_0`` has real part below ``-a``: Hurwitz with decay rate a);
on any other slab ``Vdot + 2 a V < 0`` along ``xbar' = Acl_i xbar + c_i`` on that slab only
(S-procedure on ``|Q_i xbar + f_i| <= 1``), which does *not* make ``Acl_i`` Hurwitz by itself.
:func:`closed_loop_matrices` gives the same ``(Acl_i, c_i)`` as NumPy arrays, without
python-control.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from .design import Design, DesignSlab
from .executor import require_extra

AFFINE_INPUT = "one"
"""Name of the input held at 1 that carries the affine term (``C_i``, or ``[C_i; D_i]``)."""


def _control():
    return require_extra("control", "control", "ismpc_gen.interop (python-control systems)")


def _design(design: Design | str | Path) -> Design:
    if isinstance(design, Design):
        return design
    from . import design as design_mod

    return design_mod.load(design)


def closed_loop_matrices(slab: DesignSlab) -> tuple[np.ndarray, np.ndarray]:
    """``(Acl_i, c_i)`` of the nominal closed loop ``xbar' = Acl_i xbar + c_i`` of one slab.

    Parameters
    ----------
    slab : DesignSlab
        A slab of a :class:`~ismpc_gen.design.Design`.

    Returns
    -------
    Acl : numpy.ndarray, shape (N, N)
        ``[[A_i, B_i], [K_i]]``.
    c : numpy.ndarray, shape (N,)
        ``[C_i; D_i]``.
    """
    A, B, K = (np.asarray(a, float) for a in (slab.A, slab.B, slab.K))
    Acl = np.vstack([np.hstack([A, B]), K])
    c = np.concatenate([np.asarray(slab.C, float).ravel(), np.asarray(slab.D, float).ravel()])
    return Acl, c


def palm_system(design: Design | str | Path, slab: int):
    """The PALM of one slab as a :class:`control.StateSpace`, inputs ``[u; 1]``, outputs ``x``.

    Parameters
    ----------
    design : Design or path
        A design, or the path of a ``design.json`` (or its directory).
    slab : int
        The slab index (``0 .. len(design.slabs) - 1``).

    Returns
    -------
    control.StateSpace
        ``A = A_i``, ``B = [B_i, C_i]``, ``C = I_n``, ``D = 0``; named ``<design>_palm_<i>``,
        with the design's state and input names (the last input is :data:`AFFINE_INPUT`).

    Raises
    ------
    MissingExtraError
        python-control is not installed (``pip install "ismpc-gen[control]"``).
    IndexError
        No such slab.
    """
    ct = _control()
    d = _design(design)
    s = _slab(d, slab)
    n = d.n
    Bu = np.hstack([np.asarray(s.B, float), np.asarray(s.C, float).reshape(n, 1)])
    return ct.ss(np.asarray(s.A, float), Bu, np.eye(n), np.zeros((n, d.m + 1)),
                 states=list(d.states), inputs=[*d.inputs, AFFINE_INPUT],
                 outputs=list(d.states), name=f"{d.name}_palm_{s.index}")


def closed_loop_system(design: Design | str | Path, slab: int):
    """The nominal closed loop of one slab as a :class:`control.StateSpace`.

    Parameters
    ----------
    design : Design or path
        A design, or the path of a ``design.json`` (or its directory).
    slab : int
        The slab index.

    Returns
    -------
    control.StateSpace
        ``A = Acl_i = [[A_i, B_i], [K_i]]``, ``B = [C_i; D_i]`` (one input,
        :data:`AFFINE_INPUT`, held at 1), ``C = I_N``, ``D = 0``; states and outputs ``xbar =
        [x; u]``; named ``<design>_closed_loop_<i>``. Its poles are the eigenvalues of
        ``Acl_i``.

    Raises
    ------
    MissingExtraError
        python-control is not installed (``pip install "ismpc-gen[control]"``).
    IndexError
        No such slab.
    """
    ct = _control()
    d = _design(design)
    s = _slab(d, slab)
    Acl, c = closed_loop_matrices(s)
    names = [*d.states, *d.inputs]
    return ct.ss(Acl, c.reshape(-1, 1), np.eye(d.N), np.zeros((d.N, 1)), states=names,
                 inputs=[AFFINE_INPUT], outputs=names, name=f"{d.name}_closed_loop_{s.index}")


def palm_systems(design: Design | str | Path) -> tuple:
    """:func:`palm_system` of every slab, in slab order."""
    d = _design(design)
    return tuple(palm_system(d, s.index) for s in d.slabs)


def closed_loop_systems(design: Design | str | Path) -> tuple:
    """:func:`closed_loop_system` of every slab, in slab order."""
    d = _design(design)
    return tuple(closed_loop_system(d, s.index) for s in d.slabs)


def _slab(d: Design, index: int) -> DesignSlab:
    i = int(index)
    if not 0 <= i < len(d.slabs):
        raise IndexError(f"{d.name} has slabs 0 .. {len(d.slabs) - 1}, not {index}")
    return d.slabs[i]


__all__ = ["AFFINE_INPUT", "closed_loop_matrices", "closed_loop_system", "closed_loop_systems",
           "palm_system", "palm_systems"]
