"""The LMI blocks of :mod:`ismpc_gen.certify` (Lemma 1, Theorem 2 in either form, the
invariant set), assembled in the solver's scaled coordinates by an exact congruence, and their
numpy eigenvalue check."""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from ..cells import extra_rows
from ..checks import LmiCheck
from ..design import lookup_or
from ..options import EXACT_FORM, PAPER_FORM


@dataclass(frozen=True, eq=False)
class Block:
    """A symmetric matrix that must satisfy ``max_eig <= bound`` (``bound = -margin`` if strict)."""

    label: str
    slab: int | None
    matrix: np.ndarray
    strict: bool = True


def max_eig(M: np.ndarray) -> float:
    """Largest eigenvalue of the symmetric part of ``M`` (inf when ``M`` is not finite: such a
    block never passes)."""
    M = np.asarray(M, dtype=float)
    if not np.all(np.isfinite(M)):
        return math.inf
    try:
        return float(np.linalg.eigvalsh(0.5 * (M + M.T))[-1])
    except np.linalg.LinAlgError:
        return math.inf


def check_blocks(blocks: Sequence[Block], margin: float) -> tuple[LmiCheck, ...]:
    """Eigenvalue check of each block: strict blocks need ``<= -margin``, others ``<= 0``."""
    out = []
    for b in blocks:
        v = max_eig(b.matrix)
        bound = -margin if b.strict else 0.0
        out.append(LmiCheck(b.label, b.slab, v, bool(np.isfinite(v) and v <= bound)))
    return tuple(out)


def _r(n: int, m: int) -> tuple[np.ndarray, np.ndarray]:
    N = n + m
    return np.eye(N)[:, :n], np.eye(N)[:, n:]


def _sym(M: np.ndarray) -> np.ndarray:
    return 0.5 * (M + M.T)


def _scaled_slab(h: np.ndarray, n: int, A, B, C, D, Q) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(Abar_z, c_z, Q_z) of one slab."""
    T = np.diag(h)
    Abar = np.hstack([np.asarray(A, float), np.asarray(B, float)])
    Abar_z = (Abar / h[:n, None]) @ T
    c = np.concatenate([np.asarray(C, float).ravel(), np.asarray(D, float).ravel()])
    return Abar_z, c / h, np.asarray(Q, float).reshape(1, -1) @ T


def lemma1_blocks(h: np.ndarray, n: int, slabs: Sequence[dict], W: np.ndarray,
                  H: Sequence[np.ndarray], lam: Sequence[float | None],
                  decay_rate: float = 0.0) -> list[Block]:
    """Scaled Lemma 1 blocks (eq. ``lemmaf``) from physical W, H_i, lambda_i.

    Parameters
    ----------
    h : (N,) scaling (box half-widths).
    slabs : per slab a dict with ``A, B, C, D, Q, f, contains_origin``.
    """
    h = np.asarray(h, float)
    N = h.size
    R1, R2 = _r(n, N - n)
    Wz = _sym(np.asarray(W, float) / np.outer(h, h))
    blocks = [Block("lemma1.W", None, -Wz)]              # W > 0 (the solver also had W_z >= I)
    for i, s in enumerate(slabs):
        Abar_z, c_z, Q_z = _scaled_slab(h, n, s["A"], s["B"], s["C"], s["D"], s["Q"])
        Hz = np.asarray(H[i], float) / np.outer(h[n:], h)
        Om = R1 @ Abar_z @ Wz + R2 @ Hz
        Om = Om + Om.T + 2.0 * decay_rate * Wz
        if s["contains_origin"]:
            blocks.append(Block("lemma1.origin", i, Om))
            continue
        li = float(lam[i]) if lam[i] is not None else float("nan")
        f = float(s["f"])
        q = Q_z.reshape(-1)
        M = np.zeros((N + 1, N + 1))
        M[:N, :N] = Om - li * np.outer(c_z, c_z)
        M[:N, N] = Wz @ q - li * c_z * f
        M[N, :N] = M[:N, N]
        M[N, N] = li * (1.0 - f * f)
        blocks.append(Block("lemma1.slab", i, M))
        blocks.append(Block("lemma1.lambda", i, np.array([[-li]]), strict=False))
    return blocks


def cell_entry(s: dict) -> dict:
    """A record slab's cell keys (``cuts`` and theta's slab, which :func:`other_rows` reads),
    for the block builders' slab dicts; empty for a slab."""
    return {k: s[k] for k in ("cuts", "theta", "lower", "upper")} if s.get("cuts") else {}


def other_rows(s: dict, N: int) -> tuple[np.ndarray, np.ndarray]:
    """A cell's other directions' ``par3`` rows (physical), re-derived from its record entry
    (``theta``, ``lower``, ``upper``, ``cuts``; :func:`ismpc_gen.cells.extra_rows`); none for
    a slab."""
    cuts = s.get("cuts") or ()
    if not cuts:
        return np.zeros((0, N)), np.zeros(0)
    return extra_rows(np.asarray(s["theta"], float).reshape(-1), float(s["lower"]),
                      float(s["upper"]), [(int(c["index"]), float(c["lower"]),
                                           float(c["upper"])) for c in cuts])


def _selector(n: int, rows: Sequence[int] | None) -> np.ndarray:
    if rows is None:
        return np.eye(n)
    return np.eye(n)[:, sorted(int(r) for r in rows)]


def young_weight(t2: dict) -> float:
    """The Young weight a stored Theorem 2 certificate was solved with (1 when the record
    predates the field: eq. ``lmi2`` as printed)."""
    return float(lookup_or(t2, "young_weight", 1.0))


def theorem2_blocks(h: np.ndarray, n: int, slabs: Sequence[dict], P: np.ndarray, S: np.ndarray,
                    eta0: float, eta: Sequence[Sequence[float] | None],
                    eps: Sequence[Sequence[float]], *, form: str = PAPER_FORM,
                    rows: Sequence[int] | None = None, young: float = 1.0) -> list[Block]:
    """Scaled Theorem 2 blocks (eq. ``lmi2``, or the ``exact`` extension) from physical data.

    ``slabs`` as in :func:`lemma1_blocks` plus ``K`` (m, N). ``eps[i] = (eps_f, eps_g)`` of slab
    i (the origin slab's eps_f is eps_f0). ``rows`` are the uncertain rows of f (None = all).

    ``young`` is the weight mu > 0 of the Young inequality in the proof's cross-term bounds
    (eqs. ``lemma11``, ``lemma12``): ``-2 a^T b <= mu a^T a + b^T b / mu`` with
    ``a = M R2 (R2^T P R2)^-1 R2^T P xbar`` and ``b = M R1 w`` (w an error channel,
    ``M^2 = P``). The printed proof takes mu = 1. For any mu the bound holds, so the LMIs prove
    the same Vdot < 0 with ``Pi_0 = 2 mu P R2 (R2^T P R2)^-1 R2^T P`` (the R2 row's corner is
    ``-R2^T P R2 / (2 mu)``; on the origin slab, with one channel, ``-R2^T P R2 / mu``) and
    ``R1^T P R1 / mu`` in each error channel's diagonal. The surface is still ``S = R2^T P``.
    """
    young = float(young)
    if not (math.isfinite(young) and young > 0.0):
        raise ValueError(f"the Young weight must be a positive number, got {young!r}")
    h = np.asarray(h, float)
    N = h.size
    m = N - n
    R1, R2 = _r(n, m)
    E = _selector(n, rows)
    hx = h[:n]
    Ur2 = np.diag((E.T @ hx) ** 2)         # (E^T T_x E)^2
    T2 = np.diag(h ** 2)
    Pz = _sym(np.asarray(P, float) * np.outer(h, h))
    S = np.asarray(S, float)
    blocks = [Block("theorem2.P", None, -Pz)]
    if form == PAPER_FORM:
        # S must be R2^T P; in scaled terms T_u S T = R2^T P_z, compared relative to ||P_z||.
        gap = np.max(np.abs(h[n:, None] * S * h[None, :] - Pz[n:, :]))
        gap /= max(float(np.max(np.abs(Pz))), 1e-300)
        blocks.append(Block("theorem2.surface", None, np.array([[gap - 1e-9]]), strict=False))
        Pi_z = None
    elif form == EXACT_FORM:
        Su, Sx = S[:, n:], S[:, :n]
        L = np.linalg.solve(Su, Sx)
        Lz = (L / h[n:, None]) * hx[None, :]
        Pi_z = R1 - R2 @ Lz
    else:
        raise ValueError(f"unknown Theorem 2 form {form!r} (expected 'paper' or 'exact')")
    r = E.shape[1]
    for i, s in enumerate(slabs):
        Abar_z, c_z, Q_z = _scaled_slab(h, n, s["A"], s["B"], s["C"], s["D"], s["Q"])
        Kz = np.asarray(s["K"], float) / h[n:, None] * h[None, :]
        Acl = R1 @ Abar_z + R2 @ Kz
        Lam = Pz @ Acl + Acl.T @ Pz
        ef, eg = float(eps[i][0]), float(eps[i][1])
        if form == PAPER_FORM:
            X = Pz @ R1 @ E
            Pee = E.T @ R1.T @ Pz @ R1 @ E / young
        else:
            X = Pz @ Pi_z @ E
            Pee = np.zeros((r, r))
        if s["contains_origin"]:
            e0 = float(eta0)
            parts = [[Lam + e0 * ef * ef * T2, X], [X.T, Pee - e0 * Ur2]]
            if form == PAPER_FORM:
                PR2 = Pz @ R2
                parts = [parts[0] + [PR2], parts[1] + [np.zeros((r, m))],
                         [PR2.T, np.zeros((m, r)), -R2.T @ Pz @ R2 / young]]
            blocks.append(Block("theorem2.origin", i, np.block(parts)))
            blocks.append(Block("theorem2.eta", i, np.array([[-e0]]), strict=False))
            continue
        Qx, fx = other_rows(s, N)        # a cell's other directions, one multiplier each
        e1, e2, e3, *ex = (float(v) for v in eta[i])
        if len(ex) != len(fx):
            blocks.append(Block("theorem2.slab", i, np.full((1, 1), np.inf)))
            continue
        f = float(s["f"])
        q = Q_z.reshape(-1)
        col = (Pz @ c_z - e3 * q * f).reshape(-1, 1)
        z_rr = np.zeros((r, r))
        z_r1 = np.zeros((r, 1))
        corner = np.array([[e2 * eg * eg - e3 * (f * f - 1.0)]])
        S3 = e3 * np.outer(q, q)
        for ek, qk, fk in zip(ex, Qx * h[None, :], fx):
            col = col - (ek * fk * qk).reshape(-1, 1)
            corner = corner - ek * (fk * fk - 1.0)
            S3 = S3 + ek * np.outer(qk, qk)
        rows_ = [
            [Lam + e1 * ef * ef * T2 - S3, X, X, col],
            [X.T, Pee - e1 * Ur2, z_rr, z_r1],
            [X.T, z_rr, Pee - e2 * Ur2, z_r1],
            [col.T, z_r1.T, z_r1.T, corner],
        ]
        if form == PAPER_FORM:
            PR2 = Pz @ R2
            rows_[0].append(PR2)
            rows_[1].append(np.zeros((r, m)))
            rows_[2].append(np.zeros((r, m)))
            rows_[3].append(np.zeros((1, m)))
            rows_.append([PR2.T, np.zeros((m, r)), np.zeros((m, r)), np.zeros((m, 1)),
                          -R2.T @ Pz @ R2 * (0.5 / young)])
        blocks.append(Block("theorem2.slab", i, np.block(rows_)))
        blocks.append(Block("theorem2.eta", i, -np.diag([e1, e2, e3, *ex]), strict=False))
    return blocks


def invariant_blocks(h: np.ndarray, lower: np.ndarray, upper: np.ndarray, P: np.ndarray,
                     level: float) -> list[Block]:
    """``{xbar^T P xbar <= level}`` inside the box: one non-strict block per axis (scaled)."""
    h = np.asarray(h, float)
    N = h.size
    Pz = _sym(np.asarray(P, float) * np.outer(h, h))
    reach = np.minimum(-np.asarray(lower, float), np.asarray(upper, float)) / h
    blocks = []
    lev = float(level)
    for k in range(N):
        M = np.zeros((N + 1, N + 1))
        M[:N, :N] = Pz / lev if lev > 0 else np.full((N, N), np.inf)
        M[k, N] = M[N, k] = 1.0
        M[N, N] = reach[k] ** 2
        blocks.append(Block("invariant.box", k, -M, strict=False))
    return blocks
