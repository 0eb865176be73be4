"""What the argument of :mod:`ismpc_gen.implemented` reads from a record: the decrease of the
sliding motion per slab (step 1, :func:`decay_rate`), the per-slab rates, the stored models
and the matrices of the sampled-data argument (:class:`LoopData`, :func:`loop_data`)."""

from __future__ import annotations

import math
from dataclasses import dataclass
from dataclasses import replace as _replace

import numpy as np

from .. import certify, prove
from ..reference import step_gains
from .ellipsoid import _norm, _sqrt_p, set_extent
from .enclosure import Enclosure, enclose, error_sup
from .rounding import RoundingData, rounding_data


def decay_rate(block: np.ndarray, Pz: np.ndarray, origin: bool, r: int) -> float:
    """The largest ``nu`` with ``Vdot <= -nu V`` on the slab, from its Theorem 2 block.

    The proof of Theorem 2 bounds ``Vdot`` of the sliding motion by ``[xbar_z; 1]^T N [xbar_z; 1]``
    (just ``xbar_z^T N xbar_z`` on the origin slab), ``N`` the Schur complement of the block's
    auxiliary rows (the two error channels and the ``R2`` row). ``nu`` is the largest number with
    ``N + nu diag(P_z, 0) <= 0``: ``1 / lambda_max((-N)^-1 diag(P_z, 0))``. Returns 0 (no
    certified decrease) when the block or ``N`` is not negative definite.
    """
    M = np.asarray(block, float)
    Nn = Pz.shape[0]
    keep = list(range(Nn)) if origin else list(range(Nn)) + [Nn + 2 * r]
    rest = [j for j in range(M.shape[0]) if j not in keep]
    Mkk = M[np.ix_(keep, keep)]
    if rest:
        Mke = M[np.ix_(keep, rest)]
        Mee = M[np.ix_(rest, rest)]
        if np.max(np.linalg.eigvalsh(0.5 * (Mee + Mee.T))) >= 0.0:
            return 0.0
        Mkk = Mkk - Mke @ np.linalg.solve(Mee, Mke.T)
    Ns = 0.5 * (Mkk + Mkk.T)
    if np.max(np.linalg.eigvalsh(Ns)) >= 0.0:
        return 0.0
    Dm = np.zeros_like(Ns)
    Dm[:Nn, :Nn] = Pz
    top = float(np.max(np.real(np.linalg.eigvals(np.linalg.solve(-Ns, Dm)))))
    return 1.0 / top if top > 0.0 else math.inf


@dataclass(frozen=True)
class SlabRates:
    """Per slab, the coefficients of the bounds (``v = sqrt(V(xbar))`` on the slab, in the set).

    ``Vdot_slide <= -mu v^2``; ``||S_u^-T (M_i xbar + c_i)|| <= G v + g``;
    ``||f(xbar)|| <= f1 v + f0``; ``||Ks_i xbar + Ds_i|| <= k1 v + k0`` (the step's gains
    ``H_i K_i``, ``H_i D_i``); ``||P^1/2 F_i(xbar)|| <= p1 v + p0`` (``F_i`` the sliding-motion
    field with the step's gains in the row of ``u``: what moves ``xbar`` between samples).
    """

    mu: float
    G: float
    g: float
    f1: float
    f0: float
    k1: float
    k0: float
    p1: float
    p0: float


@dataclass(frozen=True, eq=False)
class _SlabModel:
    """One slab's stored PALM, gains, partition row and Theorem 2 multipliers (physical)."""

    A: np.ndarray
    B: np.ndarray
    C: np.ndarray
    K: np.ndarray
    D: np.ndarray
    Q: np.ndarray
    f: float
    origin: bool
    ef: float
    eg: float
    eta: tuple[float, ...]        # (eta0,) on the origin slab, else (eta1, eta2, eta3, ...)
    #: a cell's other directions' rows (physical; ismpc_gen.cells.extra_rows), one multiplier
    #: each after eta3; none for a slab
    XQ: np.ndarray | None = None
    XF: np.ndarray | None = None
    # the step's integrand is M_i + dM, c_i + dc (gains.integrand_dM/dc; 0: the rectangle rule)
    dM: np.ndarray | None = None
    dc: np.ndarray | None = None
    # the step updates u by dt (Ks xbar + Ds - switching), (Ks, Ds) = (H K, H D) with the
    # record's gains.input_hold H (None: H = I, forward Euler, Ks = K, Ds = D)
    H: np.ndarray | None = None
    Ks: np.ndarray | None = None
    Ds: np.ndarray | None = None

    def __post_init__(self):
        if self.Ks is None:
            ks, ds = step_gains(self.H, self.K, self.D)
            object.__setattr__(self, "Ks", ks)
            object.__setattr__(self, "Ds", ds)


@dataclass(frozen=True, eq=False)
class _Sampled:
    """What the sampled-data argument needs beyond :class:`LoopData`'s norms."""

    h: np.ndarray
    Pz: np.ndarray
    Pi: np.ndarray            # R1 - R2 S_u^-1 S_x
    E: np.ndarray             # the uncertain rows' selector (n, r)
    Ph: np.ndarray
    Pih: np.ndarray
    S: np.ndarray
    Su_inv: np.ndarray
    R2P: np.ndarray           # R2^T P (= S in the paper form)
    p_inv: float
    models: tuple[_SlabModel, ...]
    enc: Enclosure


@dataclass(frozen=True, eq=False)
class LoopData:
    """The numbers the argument uses, all from the record (see the module docstring)."""

    paper_form: bool
    c: float                 # the ideal-loop level (certificate.invariant_set.level)
    P: np.ndarray
    P_max: float             # lambda_max(P)
    gamma: float
    delta: float
    slabs: tuple[SlabRates, ...]
    a_max: float             # sup of the switching magnitude alpha_i + upsilon_i ||xbar||
    Su_inv: float            # ||S_u^-1||
    f_max: float
    L_x: float
    L_u: float
    Sx_norm: float
    e_norm: float            # ||P^1/2 R2 S_u^-1||
    r1_norm: float           # ||P^1/2 R1||
    sampled: _Sampled        # the matrices of the sampled-data argument (dt > 0)
    Su_norm: float = 0.0     # ||S_u||
    r2_norm: float = 0.0     # ||P^1/2 R2||
    rounding: RoundingData | None = None     # step 2' (None: exact arithmetic)
    active: tuple[bool, ...] = ()   # per slab: it meets {V <= c} (empty: every slab does)
    a_err: float | None = None      # sup ||S_x e_i|| on the set, <= a_max (None: a_max)
    solved_at: float | None = None  # P is the sampled-data P_d solved at this dt (None: P)

    @property
    def a_e(self) -> float:
        """The bound of the matched error ``||S_x e_i(xbar)||`` the switching must dominate: the
        enclosed sup on the set (:func:`~ismpc_gen.implemented.enclosure.error_sup`) where it is
        below Theorem 1's ``a_max``."""
        return self.a_max if self.a_err is None else min(self.a_max, self.a_err)

    @property
    def mu(self) -> tuple[float, ...]:
        return tuple(r.mu for r in self.slabs)

    def meets(self, i: int) -> bool:
        """Slab ``i`` meets the ideal-loop set ``{V <= c}`` (:func:`slabs_meeting`): the only
        slabs a state of the implemented loop can be on."""
        return not self.active or self.active[i]

    @property
    def in_set(self) -> tuple[int, ...]:
        """The indices of the slabs that meet ``{V <= c}``."""
        return tuple(i for i in range(len(self.slabs)) if self.meets(i))


def slabs_meeting(P: np.ndarray, c: float, rows) -> tuple[bool, ...]:
    """Per slab ``|q^T xbar + f| <= 1`` (``rows`` the pairs ``(q, f)``): whether it meets
    ``{xbar^T P xbar <= c}``, where ``q^T xbar`` ranges over exactly ``+-sqrt(c q^T P^-1 q)``.
    The half-width is widened by a relative 1e-9 (and 1e-12) so a slab that touches the set
    within the rounding of this test counts as meeting it: more slabs is always sound."""
    Pinv = np.linalg.inv(0.5 * (P + P.T))
    out = []
    for q, f in rows:
        q = np.asarray(q, float).reshape(-1)
        w = math.sqrt(max(0.0, c * float(q @ Pinv @ q))) * (1.0 + 1e-9) + 1e-12
        out.append(abs(float(f)) <= 1.0 + w)
    return tuple(out)


#: The Lyapunov matrices the implemented-loop argument may use: Theorem 2's ``P`` (the ideal
#: loop's, every sample time and the limit dt -> 0) or the sampled-data ``P_d`` of
#: ``certificate.sampled_lyapunov`` (solved at the spec's sample time with its own S-procedure
#: multipliers, :mod:`ismpc_gen.synthesis.sampled`; sample times > 0 only).
LYAPUNOV = ("theorem2", "sampled")


def box_level(P: np.ndarray, lower, upper) -> float:
    """The largest ``c`` with ``{xbar^T P xbar <= c}`` inside the box: ``min_k h_k^2 /
    (P^-1)_kk`` with ``h_k`` the smaller distance from 0 to a face of axis ``k``, rounded down
    by a relative 1e-9 (the ideal loop's rule, ``certificate.invariant_set``)."""
    Pinv = np.linalg.inv(0.5 * (P + P.T))
    h = np.minimum(-np.asarray(lower, float), np.asarray(upper, float))
    return float(min(h[k] ** 2 / Pinv[k, k] for k in range(h.size))) * (1.0 - 1e-9)


def _theorem2_decays(t2: dict, h, n: int, slabs, P, S, Pz, rows) -> dict[int, float]:
    """Per slab, the decrease of the sliding motion its Theorem 2 block proves (step 1)."""
    blocks = certify.theorem2_blocks(h, n, slabs, P, S, t2["eta0"], t2["eta"], list(t2["eps"]),
                                     form=str(t2.get("form", "paper")), rows=rows,
                                     young=certify.young_weight(t2))
    r_aux = n if rows is None else len(rows)
    return {b.slab: decay_rate(b.matrix, Pz, b.label == "theorem2.origin", r_aux)
            for b in blocks if b.label in ("theorem2.origin", "theorem2.slab")}


def _sampled_lyapunov(cert: dict, N: int, lower, upper) -> tuple[dict, np.ndarray, float]:
    """``(record, P_d, its box-inscribed level)`` of ``certificate.sampled_lyapunov``."""
    sl = cert.get("sampled_lyapunov")
    if not sl:
        raise ValueError("the record has no sampled-data Lyapunov matrix "
                         "(certificate.sampled_lyapunov)")
    P = np.asarray(sl["P"], float)
    if P.shape != (N, N) or np.min(np.linalg.eigvalsh(0.5 * (P + P.T))) <= 0.0:
        raise ValueError("certificate.sampled_lyapunov.P is not positive definite")
    return sl, P, box_level(P, lower, upper)


def _with_multipliers(models: tuple[_SlabModel, ...], eta) -> tuple[_SlabModel, ...]:
    """The slab models with ``certificate.sampled_lyapunov.eta`` as their multipliers."""
    etas = [tuple(float(v) for v in e) for e in eta]
    if len(etas) != len(models) or any(len(e) != len(m.eta) or min(e) < 0.0
                                       for e, m in zip(etas, models)):
        raise ValueError("certificate.sampled_lyapunov.eta: one tuple of nonnegative "
                         "multipliers per slab, as many as the slab's constraints")
    return tuple(_replace(m, eta=e) for m, e in zip(models, etas))


def integrand_correction(gains: dict, count: int, n: int,
                         N: int) -> tuple[list[np.ndarray], list[np.ndarray]]:
    """Per slab, ``(dM_i, dc_i)`` of ``gains.integrand_dM`` / ``gains.integrand_dc``: the step
    integrates ``M_i + dM_i``, ``c_i + dc_i`` (zeros for a record without them: the rectangle
    rule of the continuous integrand). The argument holds for whatever the record stores."""
    m = N - n
    dM, dc = gains.get("integrand_dM"), gains.get("integrand_dc")
    if dM is None and dc is None:
        return [np.zeros((m, N))] * count, [np.zeros(m)] * count
    if dM is None or dc is None or len(dM) != count or len(dc) != count:
        raise ValueError("gains.integrand_dM and gains.integrand_dc: one entry per slab each")
    outM = [np.asarray(v, float).reshape(m, N) for v in dM]
    outc = [np.asarray(v, float).reshape(m) for v in dc]
    if not all(np.all(np.isfinite(a)) for a in outM + outc):
        raise ValueError("gains.integrand_dM / integrand_dc: every entry must be finite")
    return outM, outc


def _slab_rates(sd: _Sampled, m: _SlabModel, mu: float) -> SlabRates:
    """Slab ``m``'s :class:`SlabRates` (``mu`` its decay): the continuous integrand and sliding
    motion with the design's gains, the step's own field between samples (``u`` moves by
    ``dt (Ks xbar + Ds - switching)``) with the step's gains."""
    N, n = sd.Pz.shape[0], sd.E.shape[0]
    R1, R2 = np.eye(N)[:, :n], np.eye(N)[:, n:]
    Abar = np.hstack([m.A, m.B])
    Acl = R1 @ Abar + R2 @ m.K
    Cbar = np.concatenate([m.C, m.D])
    Acl_s = R1 @ Abar + R2 @ m.Ks
    Cbar_s = np.concatenate([m.C, m.Ds])
    PiE = _norm(sd.Ph @ sd.Pi @ sd.E)
    return SlabRates(
        mu=mu, G=_norm(sd.Su_inv.T @ sd.S @ Acl @ sd.Pih),
        g=float(np.linalg.norm(sd.Su_inv.T @ sd.S @ Cbar)),
        f1=_norm(Abar @ sd.Pih) + m.ef * sd.p_inv, f0=float(np.linalg.norm(m.C)) + m.eg,
        k1=_norm(m.Ks @ sd.Pih), k0=float(np.linalg.norm(m.Ds)),
        p1=_norm(sd.Ph @ Acl_s @ sd.Pih) + PiE * m.ef * sd.p_inv,
        p0=float(np.linalg.norm(sd.Ph @ Cbar_s)) + PiE * m.eg)


def input_hold(gains: dict, count: int, m: int) -> list[np.ndarray | None]:
    """Per slab, ``H_i`` of ``gains.input_hold`` (``None`` each for a record without it: forward
    Euler). The argument holds for whatever the record stores."""
    hold = gains.get("input_hold")
    if hold is None:
        return [None] * count
    if len(hold) != count:
        raise ValueError("gains.input_hold: one entry per slab")
    out = [np.asarray(v, float).reshape(m, m) for v in hold]
    if not all(np.all(np.isfinite(a)) for a in out):
        raise ValueError("gains.input_hold: every entry must be finite")
    return out


def loop_data(data: dict, enc: Enclosure | None = None,
              precision: str | None = "single", lyapunov: str = "theorem2") -> LoopData:
    """Collect :class:`LoopData` from a design.json tree (KeyError/ValueError if malformed).

    ``precision``: the rounding of the step covered (step 2'; ``None``: exact arithmetic).
    ``lyapunov``: one of :data:`LYAPUNOV`; ``"sampled"`` reads ``certificate.sampled_lyapunov``
    (its ``P``, the largest box-inscribed level of it, and its multipliers per slab, whose
    decrease of ``V`` over one sample is re-derived by eigenvalues, :func:`discrete_decay`)."""
    rp = prove.palm_from_record(data)
    n, N = rp.n, rp.N
    cert = data["certificate"]
    t2 = cert["theorem2"]
    inv = cert["invariant_set"]
    if inv is None:
        raise ValueError("the design has no certified set (certificate.invariant_set)")
    if lyapunov not in LYAPUNOV:
        raise ValueError(f"lyapunov must be one of {LYAPUNOV}, not {lyapunov!r}")
    h = np.asarray(cert["scaling"], float)
    P = np.asarray(t2["P"], float)
    c = float(inv["level"])
    sl = None
    if lyapunov == "sampled":
        sl, P, c = _sampled_lyapunov(cert, N, rp.lower, rp.upper)
    if enc is None:          # every bound is needed only on {V <= c}: its bounding box
        reach = np.array(set_extent(P, c)) * (1.0 + 1e-9)
        enc = enclose(rp, lower=np.maximum(rp.lower, -reach), upper=np.minimum(rp.upper, reach))
    gains = data["gains"]
    S = np.asarray(gains["S"], float)
    Sx, Su = S[:, :n], S[:, n:]
    Su_inv = np.linalg.inv(Su)
    gamma, delta = float(gains["gamma"]), float(gains["delta"])
    rows = t2.get("rows")
    E = certify._selector(n, rows)
    slabs = [{"A": s["A"], "B": s["B"], "C": s["C"], "Q": s["Q"], "f": s["f"],
              "contains_origin": bool(s["contains_origin"]),
              "K": gains["K"][i], "D": gains["D"][i], **certify.cell_entry(s)}
             for i, s in enumerate(data["slabs"])]
    dM_all, dc_all = integrand_correction(gains, len(slabs), n, N)
    H_all = input_hold(gains, len(slabs), N - n)
    Pz = P * np.outer(h, h)
    # P_d: the one-sample decrease, below
    mu_of = dict.fromkeys(range(len(slabs)), 0.0) if sl is not None else \
        _theorem2_decays(t2, h, n, slabs, P, S, Pz, rows)
    Ph, Pih = _sqrt_p(P)
    p_inv = _norm(Pih)                                   # ||xbar|| <= p_inv v
    reach = np.maximum(np.abs(rp.lower), np.abs(rp.upper))
    r = min(float(np.linalg.norm(reach)), p_inv * math.sqrt(c))     # sup ||xbar|| on the set
    alpha = [float(v) for v in gains["alpha"]]
    ups = [float(v) for v in gains["upsilon_coeff"]]
    # the implemented loop's states stay in {V <= c} (step 4): only the slabs meeting it count
    active = slabs_meeting(P, c, [(s["Q"], s["f"]) for s in slabs])
    a_max = max(a + u * r for a, u, on in zip(alpha, ups, active) if on)
    R1 = np.eye(N)[:, :n]
    R2 = np.eye(N)[:, n:]
    Pi = R1 - R2 @ Su_inv @ Sx
    models = tuple(_SlabModel(
        A=np.asarray(s["A"], float).reshape(n, n), B=np.asarray(s["B"], float).reshape(n, N - n),
        C=np.asarray(s["C"], float).reshape(n), K=np.asarray(s["K"], float).reshape(N - n, N),
        D=np.asarray(s["D"], float).reshape(N - n), Q=np.asarray(s["Q"], float).reshape(-1),
        f=float(s["f"]), origin=s["contains_origin"], ef=float(t2["eps"][i][0]),
        eg=0.0 if s["contains_origin"] else float(t2["eps"][i][1]),
        eta=(float(t2["eta0"]),) if s["contains_origin"] else tuple(float(v) for v in
                                                                     t2["eta"][i]),
        dM=dM_all[i], dc=dc_all[i], H=H_all[i],
        **dict(zip(("XQ", "XF"), certify.other_rows(s, N)) if s.get("cuts") else {}))
        for i, s in enumerate(slabs))
    if sl is not None:          # the sampled-data multipliers, one tuple per slab
        models = _with_multipliers(models, sl["eta"])
    # the matched error's own sup on each slab that meets the set (mean-value enclosure on
    # the grid), never above that slab's switching magnitude alpha_i + upsilon_i r
    a_err = max(min(error_sup(enc, Sx, m.A, m.B, m.C, m.Q, m.f), a + u * r)
                for m, a, u, on in zip(models, alpha, ups, active) if on)
    sampled = _Sampled(h=h, Pz=Pz, Pi=Pi, E=E, Ph=Ph, Pih=Pih, S=S, Su_inv=Su_inv,
                       R2P=R2.T @ P, p_inv=p_inv, models=models, enc=enc)
    rates = [_slab_rates(sampled, m, float(mu_of[i])) for i, m in enumerate(models)]
    if sl is not None:
        # no Theorem 2 block is about P_d: its decrease is the one-sample one at the sample
        # time it was solved for (re-derived here from the stored multipliers)
        from .sampled_state import discrete_decay, one_sample_map
        at = float(sl["sample_time"])
        rates = [_replace(r, mu=discrete_decay(sampled, m, one_sample_map(sampled, m, at), at))
                 for r, m in zip(rates, models)]
    rounding = None if precision is None else rounding_data(data, precision, P, c,
                                                            float(a_max), _norm(Su_inv))
    return LoopData(
        paper_form=str(t2.get("form", "paper")) == "paper", c=c, P=P,
        P_max=float(np.max(np.linalg.eigvalsh(P))), gamma=gamma, delta=delta,
        slabs=tuple(rates), a_max=float(a_max), Su_inv=_norm(Su_inv), f_max=enc.f_max,
        L_x=enc.L_x, L_u=enc.L_u, Sx_norm=_norm(Sx),
        e_norm=_norm(Ph @ R2 @ Su_inv), r1_norm=_norm(Ph @ R1), sampled=sampled,
        Su_norm=_norm(Su), r2_norm=_norm(Ph @ R2), rounding=rounding, active=active,
        a_err=float(a_err), solved_at=None if sl is None else float(sl["sample_time"]))
