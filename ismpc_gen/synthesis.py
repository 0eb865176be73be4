"""Synthesis: Lemma 1 + Algorithm 1 (gains, offsets), Theorem 2 (sliding surface), Theorem 1
(switching terms), Algorithm 2's refinement loop, and the certified set of initial states.

cvxpy objects never leave this module. Every solve is re-checked by :mod:`ismpc_gen.certify`
(numpy eigenvalues) before it is accepted.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .bounds import Bounds
from .progress import SILENT, Progress


@dataclass(frozen=True)
class LmiCheck:
    """One LMI block re-checked in numpy: its largest eigenvalue (must be <= -margin)."""

    label: str               # e.g. "lemma1.origin", "lemma1.slab", "theorem2.slab", "invariant.box"
    slab: int | None
    max_eig: float
    ok: bool


@dataclass(frozen=True, eq=False)
class Lemma1Certificate:
    """Lemma 1 (eq. ``lemmaf``), physical coordinates: V = xbar^T W^-1 xbar, K_i = H_i W^-1."""

    W: np.ndarray                          # (N, N)
    H: tuple[np.ndarray, ...]              # per slab (m, N)
    lam: tuple[float | None, ...]          # per slab; None for the origin slab
    checks: tuple[LmiCheck, ...]


@dataclass(frozen=True, eq=False)
class Theorem2Certificate:
    """Theorem 2 (eq. ``lmi2``), physical coordinates: V = xbar^T P xbar, S = R2^T P."""

    P: np.ndarray                                        # (N, N)
    eta0: float
    eta: tuple[tuple[float, float, float] | None, ...]   # per slab (eta1, eta2, eta3); None origin
    eps: tuple[tuple[float, float], ...]                 # per slab (eps_f, eps_g) used
    checks: tuple[LmiCheck, ...]


@dataclass(frozen=True, eq=False)
class InvariantSet:
    """{xbar : xbar^T P xbar <= level} inside X x U (extension of Remark 3.1)."""

    P: np.ndarray
    level: float
    max_abs: tuple[float, ...]             # largest certified |xbar_k(0)| along each axis
    checks: tuple[LmiCheck, ...]


@dataclass(frozen=True, eq=False)
class Synthesis:
    bounds: Bounds
    K: tuple[np.ndarray, ...]              # per slab (m, N) = [F_i, G_i]
    D: tuple[np.ndarray, ...]              # per slab (m,)
    S: np.ndarray                          # (m, N) = [S_x, S_u]
    alpha: tuple[float, ...]               # per slab (eq. errd)
    upsilon_coeff: tuple[float, ...]       # per slab: upsilon_i = coeff * ||xbar||
    gamma: float
    delta: float
    lemma1: Lemma1Certificate
    theorem2: Theorem2Certificate
    invariant_set: InvariantSet | None
    scaling: np.ndarray                    # (N,) box half-widths used inside the solver
    margin: float
    sdp_count: int
    solver: str
    attempts: tuple[str, ...]              # one line per Algorithm 2 attempt
    seconds: float = 0.0


def synthesize(bounds: Bounds, *, progress: Progress = SILENT) -> Synthesis:
    """Run Algorithm 2 on a PALM with its bounds; raise InfeasibleError with a per-LMI table."""
    raise NotImplementedError
