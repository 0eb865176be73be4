"""Independent, numpy-only re-check of every LMI of a design (Lemma 1, Theorem 2, invariant set).

Nothing here imports cvxpy, the synthesis stage or the design stage: a certificate is re-checked
from plain arrays, either handed over by :mod:`ismpc_gen.synthesis` right after a solve (it never
trusts a solver status) or read back from a ``design.json`` tree by :func:`check_tree`.

Coordinates
-----------
Every matrix handed to this module is in physical coordinates. The LMIs are assembled in the
coordinates the solver used, ``xbar = T z`` with ``T = diag(scaling)`` (the box half-widths),
by an *exact congruence*: each block matrix ``M`` below is ``Gamma^T M_phys Gamma`` for a
block-diagonal nonsingular ``Gamma``, so ``M_phys < 0`` iff ``M < 0`` (Sylvester's law of
inertia); the scaling changes the conditioning the solver sees, never the claim. The margin
``max_eig <= -margin`` is measured on the scaled matrices.

Scaled quantities, for ``T = diag(T_x, T_u)``::

    Abar_z = T_x^-1 [A, B] T,  c_z = T^-1 [C; D],  Q_z = Q T,
    W_z = T^-1 W T^-1,  H_z = T_u^-1 H T^-1,  P_z = T P T,  L_z = T_u^-1 L T_x.

Lemma 1 (eq. ``lemmaf``), with decay rate ``a`` (``Vdot <= -2 a V`` for V = xbar^T W^-1 xbar)::

    origin:  Omega_0 + 2 a W < 0
    slab i:  [[Omega_i + 2 a W - lam_i c_i c_i^T, W Q_i^T - lam_i c_i f_i],
              [*,                                lam_i (1 - f_i^2)     ]] < 0

with ``Omega_i = R1 Abar_i W + R2 H_i + (.)^T``. The slab LMI is the S-procedure for
``Vdot < 0`` on ``{|Q_i xbar + f_i| <= 1}`` written in its dual form (multiplier ``1/lam_i``):
both Schur complements in the last entry coincide, so it is exact, and needs ``|f_i| > 1``
(the slab does not contain the origin).

Theorem 2 (eq. ``lmi2``), ``form = "paper"`` (S = R2^T P), on slab i with ``(eps_f, eps_g)``
and the error channel ``R1 E`` (``E`` = the columns of I_n for the uncertain rows; E = I_n in
the paper)::

    [[Lam_i + eta1 eps_f^2 I - eta3 Q^T Q, P R1 E, P R1 E, P c - eta3 Q^T f, P R2       ],
     [*, E^T R1^T P R1 E - eta1 I,  0,                 0,                      0          ],
     [*, *,  E^T R1^T P R1 E - eta2 I,                 0,                      0          ],
     [*, *,  *,   eta2 eps_g^2 - eta3 (f^2 - 1),                               0          ],
     [*, *,  *,   *,                               -1/2 R2^T P R2                          ]] < 0

and, on the origin slab, ``[[Lam_0 + eta0 eps_f0^2 I, P R1 E, P R2], [*, E^T R1^T P R1 E -
eta0 I, 0], [*, *, -R2^T P R2]] < 0``. ``Lam_i = P Acl_i + Acl_i^T P``.

Theorem 2, ``form = "exact"`` (extension, any S with S_u nonsingular, L = S_u^-1 S_x): along the
sliding motion (eq. ``eqslm``) ``Vdot = xbar^T Lam_i xbar + 2 xbar^T P c_i + 2 xbar^T P (R1 -
R2 L) E e'`` exactly (no Young inequality, so no ``2 P R2 (R2^T P R2)^-1 R2^T P`` term). The
S-procedure with ``||e_A|| <= eps_f ||xbar||``, ``||e_C|| <= eps_g`` and the slab gives::

    [[Lam_i + eta1 eps_f^2 I - eta3 Q^T Q, P Pi E, P Pi E, P c - eta3 Q^T f],
     [*, -eta1 I, 0, 0], [*, *, -eta2 I, 0], [*, *, *, eta2 eps_g^2 - eta3 (f^2 - 1)]] < 0,

``Pi = R1 - R2 L``; on the origin slab ``[[Lam_0 + eta0 eps_f0^2 I, P Pi E], [*, -eta0 I]] < 0``.
With ``S = R2^T P`` one has ``P Pi = R1 (P_xx - P_xu P_uu^-1 P_ux)``, which is what the paper's
proof over-bounds, so ``exact`` accepts every design ``paper`` accepts (and more).

Why splitting the error is sound: any ``e`` with ``||e|| <= eps_f ||xbar|| + eps_g`` is
``e_A + e_C`` with ``e_A = e eps_f ||xbar|| / (eps_f ||xbar|| + eps_g)``, ``||e_A|| <= eps_f
||xbar||``, ``||e_C|| <= eps_g``; and ``e = E e'`` with ``||e'|| = ||e||`` when the other rows of
``e`` vanish identically on the box.

Invariant set (extension of Remark 3.1): ``{xbar : xbar^T P xbar <= level}`` lies in the box iff
``level (P^-1)_kk <= h_k^2`` for every axis k (``h_k`` the smaller distance from 0 to a face),
i.e. ``[[P / level, e_k], [e_k^T, h_k^2]] >= 0``, checked here (scaled) as a non-strict LMI.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

__all__ = [
    "LmiCheck",
    "check_blocks",
    "check_tree",
    "invariant_blocks",
    "lemma1_blocks",
    "max_eig",
    "theorem2_blocks",
]


@dataclass(frozen=True)
class LmiCheck:
    """One LMI block re-checked in numpy: its largest eigenvalue (must be <= -margin)."""

    label: str               # e.g. "lemma1.origin", "lemma1.slab", "theorem2.slab", "invariant.box"
    slab: int | None
    max_eig: float
    ok: bool


@dataclass(frozen=True, eq=False)
class Block:
    """A symmetric matrix that must satisfy ``max_eig <= bound`` (``bound = -margin`` if strict)."""

    label: str
    slab: int | None
    matrix: np.ndarray
    strict: bool = True


def max_eig(M: np.ndarray) -> float:
    """Largest eigenvalue of the symmetric part of ``M``."""
    M = np.asarray(M, dtype=float)
    return float(np.linalg.eigvalsh(0.5 * (M + M.T))[-1])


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


def _selector(n: int, rows: Sequence[int] | None) -> np.ndarray:
    if rows is None:
        return np.eye(n)
    return np.eye(n)[:, sorted(int(r) for r in rows)]


def theorem2_blocks(h: np.ndarray, n: int, slabs: Sequence[dict], P: np.ndarray, S: np.ndarray,
                    eta0: float, eta: Sequence[Sequence[float] | None],
                    eps: Sequence[Sequence[float]], *, form: str = "paper",
                    rows: Sequence[int] | None = None) -> list[Block]:
    """Scaled Theorem 2 blocks (eq. ``lmi2``, or the ``exact`` extension) from physical data.

    ``slabs`` as in :func:`lemma1_blocks` plus ``K`` (m, N). ``eps[i] = (eps_f, eps_g)`` of slab
    i (the origin slab's eps_f is eps_f0). ``rows`` are the uncertain rows of f (None = all).
    """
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
    if form == "paper":
        # S must be R2^T P; in scaled terms T_u S T = R2^T P_z, compared relative to ||P_z||.
        gap = np.max(np.abs(h[n:, None] * S * h[None, :] - Pz[n:, :]))
        gap /= max(float(np.max(np.abs(Pz))), 1e-300)
        blocks.append(Block("theorem2.surface", None, np.array([[gap - 1e-9]]), strict=False))
        Pi_z = None
    elif form == "exact":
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
        if form == "paper":
            X = Pz @ R1 @ E
            Pee = E.T @ R1.T @ Pz @ R1 @ E
        else:
            X = Pz @ Pi_z @ E
            Pee = np.zeros((r, r))
        if s["contains_origin"]:
            e0 = float(eta0)
            parts = [[Lam + e0 * ef * ef * T2, X], [X.T, Pee - e0 * Ur2]]
            if form == "paper":
                PR2 = Pz @ R2
                parts = [parts[0] + [PR2], parts[1] + [np.zeros((r, m))],
                         [PR2.T, np.zeros((m, r)), -R2.T @ Pz @ R2]]
            blocks.append(Block("theorem2.origin", i, np.block(parts)))
            blocks.append(Block("theorem2.eta", i, np.array([[-e0]]), strict=False))
            continue
        e1, e2, e3 = (float(v) for v in eta[i])
        f = float(s["f"])
        q = Q_z.reshape(-1)
        col = (Pz @ c_z - e3 * q * f).reshape(-1, 1)
        z_rr = np.zeros((r, r))
        z_r1 = np.zeros((r, 1))
        corner = np.array([[e2 * eg * eg - e3 * (f * f - 1.0)]])
        rows_ = [
            [Lam + e1 * ef * ef * T2 - e3 * np.outer(q, q), X, X, col],
            [X.T, Pee - e1 * Ur2, z_rr, z_r1],
            [X.T, z_rr, Pee - e2 * Ur2, z_r1],
            [col.T, z_r1.T, z_r1.T, corner],
        ]
        if form == "paper":
            PR2 = Pz @ R2
            rows_[0].append(PR2)
            rows_[1].append(np.zeros((r, m)))
            rows_[2].append(np.zeros((r, m)))
            rows_[3].append(np.zeros((1, m)))
            rows_.append([PR2.T, np.zeros((m, r)), np.zeros((m, r)), np.zeros((m, 1)),
                          -0.5 * R2.T @ Pz @ R2])
        blocks.append(Block("theorem2.slab", i, np.block(rows_)))
        blocks.append(Block("theorem2.eta", i, -np.diag([e1, e2, e3]), strict=False))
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


# ----------------------------------------------------------------------------- design.json

def _get(tree: dict, path: str):
    node = tree
    for part in path.split("."):
        if not isinstance(node, dict) or part not in node:
            raise KeyError(path)
        node = node[part]
    return node


def _opt(tree: dict, path: str, default):
    try:
        v = _get(tree, path)
    except KeyError:
        return default
    return default if v is None else v


def check_tree(data: dict) -> tuple[LmiCheck, ...]:
    """Re-check every LMI stored in a design.json tree, with numpy only.

    Reads ``slabs`` (A, B, C, Q, f, contains_origin), ``gains`` (K, D, S) and ``certificate``
    (``scaling``, ``margin``, ``lemma1`` W/H/lambda, ``theorem2`` P/eta0/eta/eps and the optional
    ``form``/``rows``/``decay_rate``, ``invariant_set`` P/level) and rebuilds Lemma 1
    (eq. ``lemmaf``), Theorem 2 (eq. ``lmi2``) and the invariant-set blocks.

    Returns
    -------
    tuple of LmiCheck
        One row per LMI (label, slab, max eigenvalue, ok). A malformed tree gives a single
        failing row labelled ``certificate.missing`` naming the key.
    """
    try:
        states = _get(data, "system.states")
        n = len(states)
        h = np.asarray(_get(data, "certificate.scaling"), float)
        margin = float(_get(data, "certificate.margin"))
        K = _get(data, "gains.K")
        D = _get(data, "gains.D")
        S = np.asarray(_get(data, "gains.S"), float)
        slabs = []
        for i, s in enumerate(_get(data, "slabs")):
            slabs.append({"A": s["A"], "B": s["B"], "C": s["C"], "Q": s["Q"], "f": s["f"],
                          "contains_origin": bool(s["contains_origin"]), "K": K[i],
                          "D": D[i]})
        l1 = _get(data, "certificate.lemma1")
        t2 = _get(data, "certificate.theorem2")
        decay = float(_opt(l1, "decay_rate",
                           _opt(data, "provenance.options.decay_rate", 0.0)))
        checks = list(check_blocks(lemma1_blocks(h, n, slabs, l1["W"], l1["H"], l1["lambda"],
                                                 decay), margin))
        # K_i = H_i W^-1 (Lemma 1) must be the gains actually stored.
        W = np.asarray(l1["W"], float)
        for i, s in enumerate(slabs):
            Kl = np.linalg.solve(W.T, np.asarray(l1["H"][i], float).T).T
            Kz = np.asarray(s["K"], float) / h[n:, None] * h[None, :]
            Klz = Kl / h[n:, None] * h[None, :]
            gap = float(np.max(np.abs(Kz - Klz)) / max(1.0, float(np.max(np.abs(Klz)))))
            checks.append(LmiCheck("lemma1.gain", i, gap, gap <= 1e-6))
        form = str(_opt(t2, "form", "paper"))
        rows = _opt(t2, "rows", None)
        checks += check_blocks(theorem2_blocks(h, n, slabs, t2["P"], S, t2["eta0"], t2["eta"],
                                               t2["eps"], form=form, rows=rows), margin)
        inv = _opt(data, "certificate.invariant_set", None)
        if inv is not None:
            lower = np.asarray(_get(data, "region.lower"), float)
            upper = np.asarray(_get(data, "region.upper"), float)
            checks += check_blocks(invariant_blocks(h, lower, upper, inv["P"], inv["level"]),
                                   margin)
            gap = float(np.max(np.abs(np.asarray(inv["P"], float) - np.asarray(t2["P"], float))
                               * np.outer(h, h)))
            checks.append(LmiCheck("invariant.lyapunov", None, gap, gap <= 1e-9))
    except KeyError as exc:
        return (LmiCheck(f"certificate.missing:{exc.args[0]}", None, float("inf"), False),)
    except (TypeError, ValueError, IndexError, np.linalg.LinAlgError) as exc:
        return (LmiCheck(f"certificate.malformed:{type(exc).__name__}", None, float("inf"),
                         False),)
    return tuple(checks)
