"""The synthesis stage's records: the certificates and the design (:class:`Synthesis`), the
options synthesis reads (:class:`Options`, :func:`read_options`), the design search's attempt
rows (:class:`Attempt`) and its closest miss (:class:`ClosestMiss`)."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .. import options as _opt
from ..bounds import Bounds
from ..certify import LmiCheck
from ..errors import InputError


@dataclass(frozen=True, eq=False)
class Lemma1Certificate:
    """Lemma 1 (eq. ``lemmaf``), physical coordinates: V = xbar^T W^-1 xbar, K_i = H_i W^-1."""

    W: np.ndarray                          # (N, N)
    H: tuple[np.ndarray, ...]              # per slab (m, N)
    lam: tuple[float | None, ...]          # per slab; None for the origin slab
    checks: tuple[LmiCheck, ...]
    decay_rate: float = 0.0


@dataclass(frozen=True, eq=False)
class Theorem2Certificate:
    """Theorem 2 (eq. ``lmi2``), physical coordinates: V = xbar^T P xbar, S = R2^T P."""

    P: np.ndarray                                        # (N, N)
    eta0: float
    eta: tuple[tuple[float, float, float] | None, ...]   # per slab (eta1, eta2, eta3); None origin
    eps: tuple[tuple[float, float], ...]                 # per slab (eps_f, eps_g) used
    checks: tuple[LmiCheck, ...]
    form: str = _opt.PAPER_FORM                          # "paper" | "exact" (extension)
    rows: tuple[int, ...] | None = None                  # uncertain rows of f (None = all)
    young: float = 1.0                                   # Young weight mu (1: eq. lmi2)


@dataclass(frozen=True, eq=False)
class InvariantSet:
    """{xbar : xbar^T P xbar <= level} inside X x U (extension of Remark 3.1)."""

    P: np.ndarray
    level: float
    max_abs: tuple[float, ...]             # largest certified |xbar_k(0)| along each axis
    checks: tuple[LmiCheck, ...]


@dataclass(frozen=True, eq=False)
class SampledLyapunov:
    """``certificate.sampled_lyapunov``: the implemented loop's Lyapunov matrix ``P_d``
    (physical coordinates) and its S-procedure multipliers per slab, solved at ``sample_time``
    for the one-sample decay ``decay`` (:mod:`ismpc_gen.synthesis.sampled`). Not trusted:
    ``certify`` re-derives every decrease from them."""

    P: np.ndarray
    eta: tuple[tuple[float, ...], ...]
    sample_time: float
    decay: float

    def record(self) -> dict:
        return {"P": [[float(v) for v in row] for row in self.P],
                "eta": [list(e) for e in self.eta], "sample_time": self.sample_time,
                "decay": self.decay}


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
    max_speed: float = 0.0                 # largest |eig(R1 Abar_i + R2 K_i)| over the slabs
    euler_dt: float = 0.0                  # largest dt with |1 + dt lambda| < 1 for all of them
    eps_scale: float | None = None         # largest k with k * eps feasible (search only)
    lemma1_label: str = ""                 # the Lemma 1 variant the design uses
    eps_label: str = ""                    # the eps point the design uses
    attempt_rows: tuple = ()               # the search's Attempt rows
    region_rows: tuple = ()                # region search probes (ismpc_gen.region)
    region_scale: float | None = None      # the scale of the spec's box the design is on
    variant: tuple | None = None           # the search's Lemma 1 (condition_bound, decay_rate)
    sampled_lyapunov: SampledLyapunov | None = None   # P_d of the implemented loop, if solved


_FORMS = _opt.choices("sliding_form")


@dataclass(frozen=True)
class Options:
    """The options synthesis reads, taken from :class:`~ismpc_gen.spec.DesignOptions` (whose
    defaults and allowed values are :data:`ismpc_gen.options.OPTIONS`)."""

    margin: float
    decay_rate: float
    gain_bound: float | None
    input_speed: float | None
    speed_limit: float | None
    per_slab_eps: bool
    invariant_set: bool
    form: str
    rows_mode: str
    coupling: str
    alternations: int
    offsets: tuple[tuple[float, ...], ...] | None
    gamma: float
    delta: float
    condition_bound: float | None
    search: bool
    budget: float
    eps_split: str
    given: tuple[str, ...]
    sliding_decay: float | None
    young: float | None = None          # Theorem 2's Young weight (None: searched, else given)


def read_options(opts) -> Options:
    """Check the options synthesis relies on and gather them (``opts``: DesignOptions)."""
    form = str(opts.sliding_form)
    if form not in _FORMS:
        raise InputError(f"unknown sliding_form {form!r}, expected one of {_FORMS}",
                         field="design.sliding_form")
    rows_mode = str(opts.uncertain_rows)
    if rows_mode not in _opt.choices("uncertain_rows"):
        raise InputError(f"unknown uncertain_rows {rows_mode!r}, expected 'all' or 'auto'",
                         field="design.uncertain_rows")
    coupling = str(opts.coupling)
    if coupling not in _opt.choices("coupling"):
        raise InputError(f"unknown coupling {coupling!r}, expected 'auto' or 'none'",
                         field="design.coupling")
    margin = float(opts.margin)
    if not margin > 0:
        raise InputError(f"margin must be positive, got {margin!r}", field="design.margin")
    return Options(margin=margin, decay_rate=float(opts.decay_rate or 0.0),
                   gain_bound=opts.gain_bound, input_speed=opts.input_speed,
                   speed_limit=opts.speed_limit, per_slab_eps=bool(opts.per_slab_eps),
                   invariant_set=bool(opts.invariant_set), form=form, rows_mode=rows_mode,
                   coupling=coupling, alternations=int(opts.alternations), offsets=opts.offsets,
                   gamma=float(opts.gamma), delta=float(opts.delta),
                   condition_bound=opts.condition_bound, search=bool(opts.search),
                   budget=float(opts.budget), eps_split=str(opts.eps_split),
                   given=tuple(opts.given),
                   sliding_decay=None if opts.sliding_decay is None
                   else float(opts.sliding_decay),
                   young=None if opts.young_weight is None else float(opts.young_weight))


@dataclass(frozen=True)
class Attempt:
    """One row of the design search: what was tried, how close Theorem 2 came, how long it took.

    ``max_eig`` is Theorem 2's phase-1 largest eigenvalue (trace(P_z) = N normalisation;
    negative means strictly feasible, the quantity the search maximises the margin of);
    ``eps_scale`` is the largest k for which k times the eps used is still feasible (the margin
    figure; measured for the chosen design and for the closest miss only).
    """

    slabs: int
    lemma1: str
    eps: str
    result: str
    max_eig: float | None = None
    eps_scale: float | None = None
    seconds: float = 0.0
    half_widths: tuple[float, ...] | None = None   # certified set along each axis (designed)
    box_scale: float = 1.0      # the spec's box scaled by this (a region fallback/search probe)

    def line(self) -> str:
        s = f"{self.slabs} slabs | Lemma 1: {self.lemma1} | eps: {self.eps} | {self.result}"
        if self.box_scale != 1.0:
            s = f"box x{self.box_scale:.4g} | " + s
        if self.max_eig is not None:
            s += f" | max eig {self.max_eig:.3g}"
        if self.eps_scale is not None:
            s += f" | eps margin k = {self.eps_scale:.3g}"
        if self.half_widths is not None:
            s += " | set " + ", ".join(f"{v:.3g}" for v in self.half_widths)
        return s

    def record(self) -> dict:
        """The deterministic part (no time): what design.json and report.md store."""
        out = {"slabs": self.slabs, "lemma1": self.lemma1, "eps": self.eps,
               "result": self.result, "max_eig": self.max_eig, "eps_scale": self.eps_scale,
               "half_widths": None if self.half_widths is None else list(self.half_widths)}
        if self.box_scale != 1.0:       # rows on the spec's own box carry no key
            out["box_scale"] = self.box_scale
        return out


@dataclass
class ClosestMiss:
    """The closest miss so far (for the diagnosis and the refinement)."""

    max_eig: float = float("inf")
    table: list | None = None
    o: Options | None = None
    eps: tuple | None = None
    Kz: list | None = None
    Dz: list | None = None
    lemma1_failed: bool = True
    k: float | None = None             # its eps margin in [0, 1] (when measured)
    k_hi: float | None = None          # ... and where Theorem 2 was found infeasible
    weighted: ClosestMiss | None = None  # the closest miss among the Young-weighted rows

    def offer(self, tp, table, o, eps, Kz, Dz) -> None:
        """Keep (tp, table, ...) when its largest eigenvalue tp is the smallest so far."""
        if tp < self.max_eig:
            self.max_eig, self.table, self.o, self.eps = tp, table, o, eps
            self.Kz, self.Dz, self.lemma1_failed = Kz, Dz, False
