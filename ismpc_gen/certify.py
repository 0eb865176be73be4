"""Independent, numpy-only re-check of every LMI of a design (Lemma 1, Theorem 2, invariant set).

Nothing here imports cvxpy, the bounds or the synthesis stage: a certificate is re-checked from
plain arrays, either handed over by :mod:`ismpc_gen.synthesis` right after a solve (it never
trusts a solver status) or read back from a ``design.json`` tree by :func:`check_tree`, which
treats the tree as untrusted and walks it with :func:`ismpc_gen.design.lookup` (the record's one
accessor; :mod:`ismpc_gen.design` imports no stage at module level).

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
proof over-bounds, so for the same surface ``S = R2^T P`` the ``exact`` check accepts every
design the ``paper`` check accepts (and more). Synthesis in ``exact`` form uses ``S = [0, I]``
instead (so ``s`` is the input error and the implication does not carry over); either way the
check that is stored is the one re-done here.

Why splitting the error is sound: any ``e`` with ``||e|| <= eps_f ||xbar|| + eps_g`` is
``e_A + e_C`` with ``e_A = e eps_f ||xbar|| / (eps_f ||xbar|| + eps_g)``, ``||e_A|| <= eps_f
||xbar||``, ``||e_C|| <= eps_g``; and ``e = E e'`` with ``||e'|| = ||e||`` when the other rows of
``e`` vanish identically on the box.

Invariant set (extension of Remark 3.1): ``{xbar : xbar^T P xbar <= level}`` lies in the box iff
``level (P^-1)_kk <= h_k^2`` for every axis k (``h_k`` the smaller distance from 0 to a face),
i.e. ``[[P / level, e_k], [e_k^T, h_k^2]] >= 0``, checked here (scaled) as a non-strict LMI.

Record checks (:func:`check_tree`). The blocks above are only as good as the numbers put into
them, and a design.json carries those numbers itself. So every number that decides pass/fail is
also checked against the record it must agree with: the margin (``>= MARGIN_FLOOR``) and decay
rate (``>= 0``); Lemma 1 is built from the *stored gains* (``H_i := K_i W``); the eps of
Theorem 2 against ``bounds`` (their certified upper ends in mode "certified", and the attained
lower ends of the sups as necessary conditions, a warning for explicit or sampled eps); the
uncertain rows (rows left out must be affine and exact on every slab); ``Cbar_0 = 0``; the
partition the controller runs on against eq. ``par3``; Theorem 1's gamma, delta, alpha_i and
upsilon_i (eqs. ``cont``, ``errd``). What stays out of reach without the model: that the
stored A_i, B_i, C_i are the PALM of ``system.dynamics`` (eq. ``pls``), and that the attained
and certified brackets were computed from it (re-run ``ismpc-gen bounds`` for that).
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from .checks import LmiCheck
from .design import lookup, lookup_or
from .options import BOUNDS_MODES, CERTIFIED, EXACT_FORM, EXPLICIT, PAPER_FORM

__all__ = [
    "LmiCheck",
    "check_blocks",
    "check_tree",
    "invariant_blocks",
    "lemma1_blocks",
    "lmi_groups",
    "max_eig",
    "prove",
    "theorem2_blocks",
    "young_weight",
]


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
        if form == PAPER_FORM:
            PR2 = Pz @ R2
            rows_[0].append(PR2)
            rows_[1].append(np.zeros((r, m)))
            rows_[2].append(np.zeros((r, m)))
            rows_[3].append(np.zeros((1, m)))
            rows_.append([PR2.T, np.zeros((m, r)), np.zeros((m, r)), np.zeros((m, 1)),
                          -R2.T @ Pz @ R2 * (0.5 / young)])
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

MARGIN_FLOOR = 1e-9      # strict LMIs are checked as max_eig <= -margin: margin must be > 0
RTOL = 1e-9              # relative tolerance of the record checks (rounding of stored floats)


def _row(label: str, slab: int | None, value: float, ok: bool, detail: str = "",
         warning: str | None = None) -> LmiCheck:
    return LmiCheck(label, slab, float(value), bool(ok), warning, detail)


def _short(need: float, have: float) -> float:
    """Relative shortfall of ``have`` below ``need`` (positive = below)."""
    return (need - have) / max(abs(need), 1e-300)


def _rel_gap(a, b) -> float:
    a = np.asarray(a, float)
    b = np.asarray(b, float)
    if a.shape != b.shape:
        return float("inf")
    if a.size == 0:
        return 0.0
    return float(np.max(np.abs(a - b)) / max(1.0, float(np.max(np.abs(b)))))


def _scalar_checks(margin: float, decay: float) -> list[LmiCheck]:
    """``certificate.margin`` >= MARGIN_FLOOR and ``lemma1.decay_rate`` >= 0."""
    return [
        _row("certificate.margin", None, margin,
             bool(np.isfinite(margin) and margin >= MARGIN_FLOOR),
             f"margin {margin:.3g} must be >= {MARGIN_FLOOR:g} (strict LMIs are checked as "
             "max eig <= -margin)"),
        _row("lemma1.decay_rate", None, decay, bool(np.isfinite(decay) and decay >= 0.0),
             f"decay rate {decay:.3g} must be >= 0 (Vdot <= -2 a V, eq. lemmaf)"),
    ]


def _partition_checks(data: dict, raw: list, lower: np.ndarray,
                      upper: np.ndarray) -> list[LmiCheck]:
    """The partition the controller runs on (``partition.theta``, ``partition.breakpoints``)
    is the one the LMIs certify: eq. ``par3`` for every slab's (Q_i, f_i)."""
    theta = np.asarray(lookup(data, "partition.theta"), float)
    bps = np.asarray(lookup(data, "partition.breakpoints"), float).ravel()
    L = len(raw)
    out = []
    # the partition covers the box along theta (the bounds were computed slab by slab)
    lo_box = float(np.sum(np.minimum(theta * lower, theta * upper)))
    hi_box = float(np.sum(np.maximum(theta * lower, theta * upper)))
    scale = max(1.0, abs(lo_box), abs(hi_box))
    ok = (bps.size == L + 1 and bool(np.all(np.isfinite(bps))) and bool(np.all(np.diff(bps) > 0))
          and theta.shape == lower.shape and bool(np.any(theta != 0)))
    gap = float("inf")
    if ok:
        gap = max(bps[0] - lo_box, hi_box - bps[-1]) / scale
        ok = gap <= RTOL
    out.append(_row("partition.breakpoints", None, gap, ok,
                    f"{L + 1} strictly increasing breakpoints covering theta^T xbar over the box "
                    f"[{lo_box:.6g}, {hi_box:.6g}]"))
    if bps.size != L + 1:
        return out
    for i, s in enumerate(raw):
        lo, hi = float(bps[i]), float(bps[i + 1])
        g = max(_rel_gap(s["lower"], lo), _rel_gap(s["upper"], hi), _rel_gap(s["theta"], theta))
        out.append(_row("partition.slab", i, g, g <= RTOL,
                        f"slabs[{i}] lower/upper/theta must be breakpoints [{i}], [{i + 1}] and "
                        "partition.theta"))
        width = hi - lo
        Q = (2.0 * theta / width).reshape(1, -1)
        f = -(hi + lo) / width
        g = max(_rel_gap(np.asarray(s["Q"], float).reshape(1, -1), Q), _rel_gap(s["f"], f))
        out.append(_row("partition.par3", i, g, g <= RTOL,
                        f"slabs[{i}] Q, f must be 2 theta^T/(hi - lo), -(hi + lo)/(hi - lo) "
                        "(eq. par3) of the partition"))
        inside = lo < 0.0 < hi
        out.append(_row("partition.origin", i, 0.0 if bool(s["contains_origin"]) == inside
                        else 1.0, bool(s["contains_origin"]) == inside,
                        f"slabs[{i}].contains_origin must be {inside} (lower < 0 < upper)"))
    return out


def _origin_offset_checks(slabs: Sequence[dict]) -> list[LmiCheck]:
    """The origin slab's blocks (eqs. ``lemmaf``, ``lmi2``) assume Cbar_0 = [C_0; D_0] = 0."""
    out = []
    for i, s in enumerate(slabs):
        if s["contains_origin"]:
            c = np.concatenate([np.asarray(s["C"], float).ravel(),
                                np.asarray(s["D"], float).ravel()])
            v = float(np.max(np.abs(c))) if c.size else 0.0
            out.append(_row("slab.origin_offset", i, v, v == 0.0,
                            "the origin slab needs C_0 = 0 and D_0 = 0 (its LMI blocks have no "
                            "affine term)"))
    return out


def _rows_check(rows, n: int, slabs: Sequence[dict]) -> tuple[LmiCheck, tuple[int, ...] | None]:
    """``theorem2.rows``: the rows of f left out of the error channel carry no PALM error.

    A row k not in ``rows`` must have the same A_i, B_i rows on every slab and C_i[k] = 0: then
    (f(0) = 0, the PALM linearises f) the row is affine and e_i's row k vanishes. Necessary
    only: that the row of f itself is affine is the model's business (``uncertain_rows``).
    Returns the row and the rows to use for the Theorem 2 blocks (None if malformed).
    """
    if rows is None:
        return _row("theorem2.rows", None, 0.0, True, "all rows of f are uncertain"), None
    try:
        idx = [int(r) for r in rows]
    except (TypeError, ValueError):
        idx = []
    if (not idx or len(set(idx)) != len(idx) or any(r < 0 or r >= n for r in idx)
            or any(isinstance(r, bool) or float(r) != int(r) for r in rows)):
        return _row("theorem2.rows", None, float("inf"), False,
                    f"rows {rows!r} must be distinct row indices in [0, {n}), at least one"), None
    worst = 0.0
    bad = []
    for k in sorted(set(range(n)) - set(idx)):
        A0 = np.asarray(slabs[0]["A"], float)[k]
        B0 = np.asarray(slabs[0]["B"], float)[k]
        for s in slabs:
            g = max(_rel_gap(np.asarray(s["A"], float)[k], A0),
                    _rel_gap(np.asarray(s["B"], float)[k], B0),
                    abs(float(np.asarray(s["C"], float).ravel()[k])))
            if g > RTOL:
                bad.append(k)
            worst = max(worst, g)
    bad = sorted(set(bad))
    detail = (f"rows {sorted(idx)} uncertain; " + (
        f"row(s) {bad} of f carry PALM error (A/B rows differ across slabs or C != 0) but are "
        "left out of the error channel" if bad else "the others are affine and exact"))
    return _row("theorem2.rows", None, worst, not bad, detail), tuple(sorted(idx))


def _bracket(entry, key: str) -> float | None:
    b = entry.get(key) if isinstance(entry, dict) else None
    if not isinstance(b, dict) or b.get("lower") is None:
        return None
    return float(b["lower"])


def slab_radii(theta: np.ndarray, lo: float, hi: float, lower: np.ndarray,
           upper: np.ndarray) -> tuple[float, float]:
    """(lower bound of min ||xbar||, upper bound of max ||xbar||) on {lo <= theta^T xbar <= hi}
    intersected with the box."""
    tn = float(np.linalg.norm(theta))
    rmin = 0.0 if lo <= 0.0 <= hi else min(abs(lo), abs(hi)) / tn
    a, b = lower.copy(), upper.copy()
    nz = np.flatnonzero(theta)
    if nz.size == 1:                        # a slab on one coordinate: clip that axis
        k = int(nz[0])
        e1, e2 = sorted((lo / theta[k], hi / theta[k]))
        a[k], b[k] = max(a[k], e1), min(b[k], e2)
    rmax = float(np.linalg.norm(np.maximum(np.abs(a), np.abs(b))))
    return rmin, rmax


def brackets_cover(entry: dict, a: float, b: float, rmin: float, rmax: float) -> bool:
    """Do the slab's certified sups alone prove ``||e|| <= a ||xbar|| + b`` on the slab?

    ``||e|| <= min(R ||xbar||, A)`` with R, A the upper ends of ``error_ratio``/``error_abs``;
    ``min(R r, A) - a r - b`` is concave in r, so it is checked at r_min, r_max and the kink.
    """
    er, ea = entry.get("error_ratio") or {}, entry.get("error_abs") or {}
    if er.get("upper") is None or ea.get("upper") is None:
        return False
    R, A = float(er["upper"]), float(ea["upper"])
    pts = [rmin, rmax] + ([min(max(A / R, rmin), rmax)] if R > 0 else [])
    return all(min(R * r, A) <= a * r + b for r in pts)


def _eps_checks(data: dict, raw: list, eps: list, lower: np.ndarray,
                upper: np.ndarray) -> list[LmiCheck]:
    """Where Theorem 2's eps come from (eq. ``erro1``): ``bounds.record``, ``theorem2.eps`` and
    ``bounds.attained`` rows.

    ``theorem2.eps`` (slab i): the pair used equals ``slabs[i].eps``; without ``per_slab_eps``
    it is >= the global value (``bounds.eps_f0.value`` on the origin slab, ``eps_f``/``eps_g``
    elsewhere); in mode "certified" it is >= the certified upper bound it stands for
    (``bounds.eps_*.upper``; on the origin slab also ``slabs[o].error_ratio.upper``).

    ``bounds.attained`` (slab i): necessary conditions from the *attained* lower bounds. Origin:
    eps_f0 >= sup ||e_0||/||xbar|| >= lower. Slab j with (a, b): ||e|| <= a ||xbar|| + b on the
    slab needs ``ratio_lower <= a + b / r_min`` and ``abs_lower <= a r_max + b`` (r_min, r_max
    bounds of ||xbar|| on the slab in the box). Failing them, the certificate does not cover
    the plant: a failure in mode "certified", a warning (ok stays True) for explicit or
    sampled eps, which the user chose.
    """
    mode = str(lookup(data, "bounds.mode"))
    ev = {k: lookup(data, f"bounds.{k}") for k in EPS_KEYS}
    out = [_bounds_record_row(data, mode, ev)]
    L = len(raw)
    if len(eps) != L:
        out.append(_row("theorem2.eps", None, float("inf"), False,
                        f"{len(eps)} eps pairs for {L} slabs"))
        return out
    ctx = _EpsContext(
        certified=mode == CERTIFIED,
        per_slab=bool(lookup_or(data, "provenance.options.per_slab_eps", False)),
        theta=np.asarray(lookup(data, "partition.theta"), float), lower=lower, upper=upper,
        value={k: float(v["value"]) for k, v in ev.items()},
        upper_end={k: (None if v.get("upper") is None else float(v["upper"]))
                   for k, v in ev.items()})
    for i, s in enumerate(raw):
        out.append(_slab_eps_row(ctx, i, s, eps[i]))
    # necessary conditions from the attained lower bounds
    f0_lower = ev["eps_f0"].get("lower")
    for i, s in enumerate(raw):
        out.append(_attained_row(ctx, mode, i, s, eps[i], f0_lower))
    return out


#: The warning of a per-slab pair the stored brackets do not imply (the bounds stage proved the
#: pair itself): only ``certify``'s interval proof settles it, so only ``certify --fast`` (which
#: skips that proof) prints it; the readers that refuse uncertified records do not.
PAIR_BY_PROOF = ("per-slab pair not implied by the stored brackets (the bounds stage proved the "
                 "pair itself): `ismpc-gen certify DIR` without --fast proves it from "
                 "system.dynamics")

#: The global eps of the bounds stage, in the order (eps_f0, eps_f, eps_g).
EPS_KEYS = ("eps_f0", "eps_f", "eps_g")


@dataclass(frozen=True, eq=False)
class _EpsContext:
    """What every slab's eps check reads: the mode, the options, the partition and box, and
    the global eps (their values and certified upper ends)."""

    certified: bool
    per_slab: bool
    theta: np.ndarray
    lower: np.ndarray
    upper: np.ndarray
    value: dict
    upper_end: dict


def _bounds_record_row(data: dict, mode: str, ev: dict) -> LmiCheck:
    """``bounds.record``: a known mode, every eps obtained by it, explicit eps as given."""
    methods = {str(v.get("method")) for v in ev.values()}
    ok = mode in BOUNDS_MODES and methods == {mode}
    detail = f"bounds.mode {mode!r}, eps methods {sorted(methods)}"
    if ok and mode == EXPLICIT:
        given = lookup_or(data, "provenance.options.eps", None)
        values = [float(ev[k]["value"]) for k in EPS_KEYS]
        if given is not None and _rel_gap(values, given) > RTOL:
            ok = False
            detail += f"; eps values {values} differ from options.eps {list(given)}"
    return _row("bounds.record", None, 0.0 if ok else 1.0, ok, detail)


def _slab_eps_row(ctx: _EpsContext, i: int, s: dict, pair) -> LmiCheck:
    """``theorem2.eps`` of slab i: see :func:`_eps_checks`."""
    a, b = (float(v) for v in pair)
    origin = bool(s["contains_origin"])
    stored = s.get("eps") or {}
    short, why = -np.inf, []
    if not (np.isfinite(a) and np.isfinite(b) and a >= 0 and b >= 0):
        short, why = np.inf, [f"eps ({a:.4g}, {b:.4g}) must be finite and >= 0"]
    g = _rel_gap([a, b], [float(stored.get("f", np.nan)), float(stored.get("g", np.nan))])
    if not g <= RTOL:
        short = max(short, g if np.isfinite(g) else np.inf)
        why.append(f"eps used ({a:.6g}, {b:.6g}) differ from slabs[{i}].eps "
                   f"({stored.get('f')}, {stored.get('g')})")
    need: list[tuple[str, float, float]] = []     # (what, required, used)
    if not ctx.per_slab:
        if origin:
            need.append(("bounds.eps_f0.value", ctx.value["eps_f0"], a))
        else:
            need += [("bounds.eps_f.value", ctx.value["eps_f"], a),
                     ("bounds.eps_g.value", ctx.value["eps_g"], b)]
    warning = None
    if ctx.certified:
        short, warning = _certified_needs(ctx, i, s, a, b, origin, need, why, short)
    for what, req, used in need:
        sh = _short(req, used)
        if sh > RTOL:
            why.append(f"eps {used:.6g} below {what} = {req:.6g}")
        short = max(short, sh)
    return _row("theorem2.eps", i, 0.0 if short == -np.inf else short, short <= RTOL,
                "; ".join(why) or f"eps ({a:.6g}, {b:.6g}) as recorded in bounds", warning)


def _certified_needs(ctx: _EpsContext, i: int, s: dict, a: float, b: float, origin: bool,
                     need: list, why: list, short: float) -> tuple[float, str | None]:
    """Mode "certified": add to ``need`` the certified upper ends slab i's pair must reach
    (``why`` gets what is missing). Returns the updated shortfall and the warning, if any."""
    up = ctx.upper_end
    if origin:
        er = s.get("error_ratio") or {}
        for what, v in (("bounds.eps_f0.upper", up["eps_f0"]),
                        (f"slabs[{i}].error_ratio.upper", er.get("upper"))):
            if v is None:
                short = np.inf
                why.append(f"{what} is missing (certified mode)")
            else:
                need.append((what, float(v), a))
    elif not ctx.per_slab:
        for key, used in (("eps_f", a), ("eps_g", b)):
            if up[key] is None:
                short = np.inf
                why.append(f"bounds.{key}.upper is missing")
            else:
                need.append((f"bounds.{key}.upper", up[key], used))
    elif not brackets_cover(s, a, b, *slab_radii(ctx.theta, float(s["lower"]),
                                                 float(s["upper"]), ctx.lower, ctx.upper)):
        return short, PAIR_BY_PROOF
    return short, None


def _attained_row(ctx: _EpsContext, mode: str, i: int, s: dict, pair,
                  f0_lower) -> LmiCheck:
    """``bounds.attained`` of slab i: the pair is not below the attained lower bounds."""
    a, b = (float(v) for v in pair)
    lo, hi = float(s["lower"]), float(s["upper"])
    rl = _bracket(s, "error_ratio")
    conds: list[tuple[str, float, float]] = []
    if s["contains_origin"]:
        lows = [v for v in (rl, f0_lower) if v is not None]
        if lows:
            conds.append(("sup ||e_0||/||xbar||", max(float(v) for v in lows), a))
    else:
        rmin, rmax = slab_radii(ctx.theta, lo, hi, ctx.lower, ctx.upper)
        al = _bracket(s, "error_abs")
        if rl is not None and rmin > 0:
            conds.append(("sup ||e||/||xbar|| (vs eps_f + eps_g/r_min)", rl, a + b / rmin))
        if al is not None:
            conds.append(("sup ||e|| (vs eps_f r_max + eps_g)", al, a * rmax + b))
    short, why = -np.inf, []
    for what, req, have in conds:
        sh = _short(req, have)
        short = max(short, sh)
        if sh > RTOL:
            why.append(f"{what}: attained {req:.4g} > {have:.4g}")
    bad = short > RTOL
    msg = "; ".join(why)
    if bad and not ctx.certified:
        msg = (f"{mode} eps do not bound the PALM error on slab {i} ({msg}): the certificate "
               "does not cover the plant")
    return _row("bounds.attained", i, short if conds else 0.0, not (bad and ctx.certified),
                msg or "eps not below the attained lower bounds",
                msg if bad and not ctx.certified else None)


def _theorem1_checks(data: dict, S: np.ndarray, n: int, rows, eps: list,
                     L: int) -> list[LmiCheck]:
    """Theorem 1 (eqs. ``cont``, ``errd``): gamma, delta > 0, alpha_i >= eps_g,i ||S_x E||_2,
    upsilon_coeff_i >= eps_f,i ||S_x E||_2."""
    gamma = float(lookup(data, "gains.gamma"))
    delta = float(lookup(data, "gains.delta"))
    alpha = [float(v) for v in lookup(data, "gains.alpha")]
    ups = [float(v) for v in lookup(data, "gains.upsilon_coeff")]
    out = [_row("theorem1.gamma", None, gamma, bool(np.isfinite(gamma) and gamma > 0),
                f"gamma {gamma:.3g} must be > 0 (eq. cont)"),
           _row("theorem1.delta", None, delta, bool(np.isfinite(delta) and delta > 0),
                f"delta {delta:.3g} must be > 0 (s/(||s|| + delta), eq. cont)")]
    if len(alpha) != L or len(ups) != L or len(eps) != L:
        out.append(_row("theorem1.alpha", None, float("inf"), False,
                        "gains.alpha, gains.upsilon_coeff need one entry per slab"))
        return out
    Sx = S[:, :n] @ _selector(n, rows)
    nS = float(np.linalg.norm(Sx, 2)) if Sx.size else 0.0
    for i in range(L):
        ef, eg = (float(v) for v in eps[i])
        for label, have, e, what in (("theorem1.alpha", alpha[i], eg, "eps_g"),
                                     ("theorem1.upsilon", ups[i], ef, "eps_f")):
            need = e * nS
            sh = _short(need, have) if need > 0 else (0.0 if have >= 0 else np.inf)
            out.append(_row(label, i, sh, bool(np.isfinite(have)) and sh <= RTOL,
                            f"{label.split('.')[1]} {have:.6g} must be >= {what} ||S_x E|| = "
                            f"{need:.6g} (eq. errd)"))
    return out


def check_tree(data: dict) -> tuple[LmiCheck, ...]:
    """Re-check every LMI stored in a design.json tree, with numpy only, and every number
    that decides it against the records it must agree with.

    Reads ``slabs`` (A, B, C, Q, f, contains_origin, eps, brackets), ``partition``, ``region``,
    ``bounds``, ``gains`` (K, D, S, alpha, upsilon_coeff, gamma, delta) and ``certificate``
    (``scaling``, ``margin``, ``lemma1`` W/lambda/decay_rate, ``theorem2`` P/eta0/eta/eps/form/
    rows, ``invariant_set`` P/level) and rebuilds Lemma 1 (eq. ``lemmaf``) with
    ``H_i = K_i W`` from the *stored gains* (so the certificate is of what is rendered),
    Theorem 2 (eq. ``lmi2``) and the invariant-set blocks; then the record checks:

    - ``certificate.margin`` (>= MARGIN_FLOOR), ``lemma1.decay_rate`` (>= 0);
    - ``lemma1.gain``: the stored K_i equal H_i W^-1 of the stored H;
    - ``theorem2.rows``: rows left out of the error channel are affine and exact on every slab;
    - ``slab.origin_offset``: Cbar_0 = [C_0; D_0] = 0 on the origin slab;
    - ``partition.breakpoints``, ``partition.slab``, ``partition.par3``, ``partition.origin``:
      the partition the controller runs on is the certified one (eq. ``par3``);
    - ``bounds.record``, ``theorem2.eps``, ``bounds.attained``: the eps of Theorem 2 are the
      ones the bounds record (eq. ``erro1``), see :func:`_eps_checks`;
    - ``theorem1.gamma``, ``theorem1.delta``, ``theorem1.alpha``, ``theorem1.upsilon``
      (eqs. ``cont``, ``errd``).

    Returns
    -------
    tuple of LmiCheck
        One row per LMI or record check (label, slab, value, ok, warning, detail), the LMI
        rows first. When the LMI blocks cannot be built (a missing key, a wrong shape, absent
        multipliers) the first row is a failing ``certificate.missing:<key>`` or
        ``certificate.malformed:<error>``, followed by the record checks that could still be
        read (they often name the edit).
    """
    lmi = _guarded(_lmi_rows, data)
    record = _guarded(_record_rows, data)
    if not lmi[0].label.startswith("certificate.") or lmi[0].ok:
        return lmi + record
    # a malformed LMI section: its row first (the one the CLI names), then whatever record
    # checks could still be read (they often say what was edited)
    return lmi + tuple(r for r in record if not r.label.startswith("certificate."))


def prove(data: dict, *, progress=None, max_boxes: int | None = None) -> tuple[LmiCheck, ...]:
    """Prove the error model of a design.json from ``system.dynamics`` alone (interval
    arithmetic, no solver): ``proof.partition``, ``proof.palm`` and ``proof.eps`` rows, see
    :func:`ismpc_gen.prove.prove_design`. :func:`check_tree` trusts the stored eps; this does
    not. ``max_boxes``: the interval prover's adaptive budget cap per slab (None: its default,
    :data:`ismpc_gen.prove.DEFAULT_MAX_BOXES`)."""
    from .prove import prove_design

    return prove_design(data, progress=progress, max_boxes=max_boxes)


_ERRORS = (TypeError, ValueError, IndexError, AttributeError, np.linalg.LinAlgError)


def _guarded(fn, data: dict) -> tuple[LmiCheck, ...]:
    """Run one section of :func:`check_tree`; a malformed tree gives one failing row."""
    try:
        return tuple(fn(data))
    except KeyError as exc:
        return (LmiCheck(f"certificate.missing:{exc.args[0]}", None, float("inf"), False),)
    except _ERRORS as exc:
        return (LmiCheck(f"certificate.malformed:{type(exc).__name__}", None, float("inf"),
                         False),)


def _slab_dicts(data: dict) -> tuple[int, list, list[dict]]:
    n = len(lookup(data, "system.states"))
    K = lookup(data, "gains.K")
    D = lookup(data, "gains.D")
    raw = lookup(data, "slabs")
    slabs = [{"A": s["A"], "B": s["B"], "C": s["C"], "Q": s["Q"], "f": s["f"],
              "contains_origin": bool(s["contains_origin"]), "K": K[i], "D": D[i]}
             for i, s in enumerate(raw)]
    return n, raw, slabs


def _decay(data: dict) -> float:
    """Lemma 1's stored decay rate (required: provenance is never read for it)."""
    return float(lookup(data, "certificate.lemma1.decay_rate"))


def lmi_groups(data: dict) -> dict[str, list[LmiCheck]]:
    """The LMI rows of a design tree by part: ``"lemma1"`` (Lemma 1 of the stored gains and the
    ``lemma1.gain`` agreement rows), ``"theorem2"`` and ``"invariant_set"`` (the box blocks of
    the stored level and the ``invariant.lyapunov`` row; empty without a set). The stored
    ``max_eig`` lists of the record are the first two parts' block rows
    (:mod:`ismpc_gen.derived`).

    Raises
    ------
    KeyError, TypeError, ValueError, IndexError, numpy.linalg.LinAlgError
        On a missing or malformed part (:func:`check_tree` turns them into one failing row).
    """
    n, raw, slabs = _slab_dicts(data)
    h = np.asarray(lookup(data, "certificate.scaling"), float)
    margin = float(lookup(data, "certificate.margin"))
    S = np.asarray(lookup(data, "gains.S"), float)
    l1 = lookup(data, "certificate.lemma1")
    t2 = lookup(data, "certificate.theorem2")
    W = np.asarray(l1["W"], float)
    # Lemma 1 of the stored gains: H_i := K_i W (K_i = H_i W^-1, eq. lemmaf)
    HK = [np.asarray(s["K"], float) @ W for s in slabs]
    lemma1 = list(check_blocks(lemma1_blocks(h, n, slabs, W, HK, l1["lambda"], _decay(data)),
                               margin))
    gains = []
    # the stored H agrees with the stored gains (a file whose two copies disagree is corrupt)
    for i, s in enumerate(slabs):
        Kl = np.linalg.solve(W.T, np.asarray(l1["H"][i], float).T).T
        Kz = np.asarray(s["K"], float) / h[n:, None] * h[None, :]
        Klz = Kl / h[n:, None] * h[None, :]
        gap = float(np.max(np.abs(Kz - Klz)) / max(1.0, float(np.max(np.abs(Klz)))))
        gains.append(LmiCheck("lemma1.gain", i, gap, gap <= 1e-6))
    form = str(lookup_or(t2, "form", PAPER_FORM))
    _, rows = _rows_check(lookup_or(t2, "rows", None), n, slabs)
    theorem2 = list(check_blocks(theorem2_blocks(h, n, slabs, t2["P"], S, t2["eta0"], t2["eta"],
                                                 list(t2["eps"]), form=form, rows=rows,
                                                 young=young_weight(t2)), margin))
    inv_rows: list[LmiCheck] = []
    inv = lookup_or(data, "certificate.invariant_set", None)
    if inv is not None:
        lower = np.asarray(lookup(data, "region.lower"), float)
        upper = np.asarray(lookup(data, "region.upper"), float)
        inv_rows = list(check_blocks(invariant_blocks(h, lower, upper, inv["P"], inv["level"]),
                                     margin))
        gap = float(np.max(np.abs(np.asarray(inv["P"], float) - np.asarray(t2["P"], float))
                           * np.outer(h, h)))
        inv_rows.append(LmiCheck("invariant.lyapunov", None, gap, gap <= 1e-9))
    return {"lemma1": lemma1, "gains": gains, "theorem2": theorem2, "invariant_set": inv_rows}


def _lmi_rows(data: dict) -> list[LmiCheck]:
    """Lemma 1 (of the stored gains), Theorem 2 and the invariant-set blocks."""
    g = lmi_groups(data)
    return g["lemma1"] + g["gains"] + g["theorem2"] + g["invariant_set"]


def _record_rows(data: dict) -> list[LmiCheck]:
    """The numbers that decide the LMIs, against the records they must agree with."""
    n, raw, slabs = _slab_dicts(data)
    margin = float(lookup(data, "certificate.margin"))
    S = np.asarray(lookup(data, "gains.S"), float)
    t2 = lookup(data, "certificate.theorem2")
    eps = list(t2["eps"])
    lower = np.asarray(lookup(data, "region.lower"), float)
    upper = np.asarray(lookup(data, "region.upper"), float)
    rows_row, rows = _rows_check(lookup_or(t2, "rows", None), n, slabs)
    checks = _scalar_checks(margin, _decay(data))
    checks.append(rows_row)
    checks += _origin_offset_checks(slabs)
    checks += _partition_checks(data, raw, lower, upper)
    checks += _eps_checks(data, raw, eps, lower, upper)
    checks += _theorem1_checks(data, S, n, rows, eps, len(raw))
    return checks
