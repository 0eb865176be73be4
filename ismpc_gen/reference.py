"""The NumPy reference step: the one definition of the sampled ISMPC law.

Every backend (the generated C, the generated pure Python, the simulator's sampled mode) must
match :class:`Controller` on shared test vectors. The law is Theorem 1 (eq. ``cont``, with the
switching gains of eq. ``errd``) on the integral sliding surface of eq. ``resurf`` (the paper's
eq. ``surf`` written with ``Sbar``), with ``sgn(s)`` smoothed to ``s / (||s|| + delta)``.

``init(x0, u0)``: ``xb0 = [x0; u0]``, ``I = 0``, ``u = u0``. ``step(x, dt)``:

1. ``xb = [x; u]``; ``i`` = slab of ``theta^T xb`` (outside the box X x U: the nearest slab and
   the :data:`OUTSIDE_REGION` flag; a non-finite input: :data:`NONFINITE`, state unchanged, the
   last ``u`` returned; a non-finite or non-positive ``dt``: :data:`BAD_DT`, likewise);
2. ``s = S (xb - xb0) - I``;
3. ``udot = K_i xb + D_i - (gamma + alpha_i + upsilon_coeff_i ||xb||) S_u^-1 s / (||s|| + delta)``
   with the step's gains ``K_i = H_i Kbar_i``, ``D_i = H_i D_i`` (``H_i`` the record's
   ``gains.input_hold``, ``phi(G_i dt)``: the input's own loop integrated exactly over one
   sample of the design's ``dt``; the identity in a record without it, forward Euler);
4. ``I <- I + dt (M_i xb + c_i)`` with ``M_i = S [Abar_i; K_i] + dM_i``, ``c_i = S [C_i; D_i]
   + dc_i`` (the integrand of eq. ``resurf``, the nominal closed loop of eq. ``nomi``; ``dM_i``,
   ``dc_i`` the record's ``gains.integrand_dM``/``dc``: the drift of ``s`` per unit time over
   one sample of the design's ``dt`` on the slab's PALM, so that on it ``s`` does not drift;
   zero in a record without them, the plain rectangle rule);
5. ``u <- u + dt udot``; if the new ``u`` or ``I`` is not finite, :data:`NONFINITE` is flagged
   and the state is kept.

``outside`` (:func:`first_outside`): the index in ``xb = [x; u]`` of the first component outside
the box X x U at the last ``init``/``step`` (-1 if none, and -1 when the call was rejected as
:data:`NONFINITE`/:data:`BAD_DT`); it is >= 0 exactly when :data:`OUTSIDE_REGION` is flagged.

:func:`certified_margin`: ``V / level`` with ``V = xb^T P xb`` (``P``, ``level`` of design.json
``certificate.invariant_set``), summed as ``sum_i xb_i (sum_j P_ij xb_j)`` left to right; <= 1
inside the certified set of initial states. A non-finite ``xb``, a design without a certified
set, a non-finite ``V`` (overflow) or ``V / level >= MARGIN_INVALID`` give :data:`MARGIN_INVALID`
(> 1, never NaN).

Region lookup (:func:`locate`): ``sigma = theta^T xb``; the slab is the number of interior
breakpoints ``b_1 .. b_l`` with ``b_k <= sigma``. A point on a breakpoint belongs to the slab above
it (as :meth:`ismpc_gen.model.Palm.slab_of`); ``sigma`` below/above every breakpoint gives the
first/last slab; a NaN ``sigma`` gives slab 0 (every comparison is false), exactly what the
generated binary search does. A partition into cells (``directions``) searches each added
direction's breakpoints the same way on its coordinate and combines the indices row-major,
theta's slab first: ``cell = (k_theta * M_1 + k_1) * M_2 + k_2 ...``.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from .design import Design

OK = 0
"""Status: the step used a slab of the partition and updated the state."""
OUTSIDE_REGION = 1
"""Status flag: ``xbar = [x; u]`` is outside the box X x U; the nearest slab was used."""
NONFINITE = 2
"""Status flag: a non-finite input, or the new ``u``/integral overflowed; the state was kept."""
BAD_DT = 4
"""Status flag: ``dt`` is not finite or not positive; the state was kept."""

FLAG_NAMES = (("OUTSIDE_REGION", OUTSIDE_REGION), ("NONFINITE", NONFINITE), ("BAD_DT", BAD_DT))

MARGIN_INVALID = 1e30
""":func:`certified_margin` for a non-finite point, no certified set or an overflowed ``V``:
greater than 1 (so ``margin > 1`` stops a loop), representable in single precision."""


def dot(a, b) -> float:
    """``sum_k a_k b_k`` summed left to right in double, exactly as the generated C and Python.

    Machine-independent (no BLAS kernel choice), so rendered constants and vectors are
    byte-identical on every machine.
    """
    acc = 0.0
    for ak, bk in zip(np.asarray(a, dtype=float).tolist(), np.asarray(b, dtype=float).tolist()):
        acc += ak * bk
    return acc


def _sum(a) -> float:
    """``sum_k a_k`` left to right (not numpy's pairwise sum, not Python 3.12's compensated
    ``sum``): the same bits on every machine and version."""
    acc = 0.0
    for v in np.asarray(a, dtype=float).reshape(-1).tolist():
        acc += v
    return acc


def matvec(A, x) -> np.ndarray:
    """``A x`` with every row summed left to right (see :func:`dot`)."""
    xs = np.asarray(x, dtype=float).tolist()
    out = []
    for row in np.asarray(A, dtype=float).tolist():
        acc = 0.0
        for ak, xk in zip(row, xs):
            acc += ak * xk
        out.append(acc)
    return np.array(out)


def matmul(A, B) -> np.ndarray:
    """``A B`` with every entry summed left to right (see :func:`dot`)."""
    A = np.asarray(A, dtype=float)
    B = np.asarray(B, dtype=float)
    acc = np.zeros((A.shape[0], B.shape[1]))
    for k in range(A.shape[1]):
        acc = acc + np.outer(A[:, k], B[k, :])
    return acc


def step_gains(H, K, D) -> tuple[np.ndarray, np.ndarray]:
    """``(H K, H D)``, every entry summed left to right in double (the same bits on every
    machine): the gains of the step's ``u <- u + dt (H (K xbar + D) - switching)``, ``H`` the
    record's ``gains.input_hold`` (:func:`ismpc_gen.implemented.input_hold`; the products as
    :func:`matmul`); None: forward Euler, ``(K, D)`` themselves."""
    K, D = np.asarray(K, dtype=float), np.asarray(D, dtype=float)
    if H is None:
        return K, D
    H = np.asarray(H, dtype=float)
    Ks, Ds = np.zeros((H.shape[0], K.shape[1])), np.zeros(H.shape[0])
    for k in range(H.shape[1]):
        Ks, Ds = Ks + np.outer(H[:, k], K[k, :]), Ds + H[:, k] * D[k]
    return Ks, Ds


def inverse(A) -> np.ndarray:
    """Gauss-Jordan inverse with partial pivoting in Python floats (for the small ``S_u``)."""
    a = [list(map(float, row)) for row in np.asarray(A, dtype=float)]
    m = len(a)
    inv = [[1.0 if i == j else 0.0 for j in range(m)] for i in range(m)]
    for col in range(m):
        piv = max(range(col, m), key=lambda r: (abs(a[r][col]), -r))
        if a[piv][col] == 0.0:
            raise np.linalg.LinAlgError("S_u is singular")
        a[col], a[piv] = a[piv], a[col]
        inv[col], inv[piv] = inv[piv], inv[col]
        p = a[col][col]
        a[col] = [v / p for v in a[col]]
        inv[col] = [v / p for v in inv[col]]
        for r in range(m):
            if r != col and a[r][col] != 0.0:
                f = a[r][col]
                a[r] = [v - f * w for v, w in zip(a[r], a[col])]
                inv[r] = [v - f * w for v, w in zip(inv[r], inv[col])]
    return np.array(inv)


def _frozen(a) -> np.ndarray:
    arr = np.array(a, dtype=float)
    arr.setflags(write=False)
    return arr


@dataclass(frozen=True, eq=False)
class Constants:
    """Everything the step needs, precomputed once from a :class:`~ismpc_gen.design.Design`.

    Per slab ``i`` (stacked along axis 0): ``K[i]`` (m, N) = ``H_i Kbar_i`` with ``Kbar_i =
    [F_i, G_i]``, ``D[i]`` = ``H_i D_i`` (m,) (:func:`step_gains`; ``H_i`` the
    record's ``gains.input_hold``, the identity without it), ``M[i] = S [Abar_i; Kbar_i]``
    (m, N) and ``c[i] = S [C_i; D_i]`` (m,) (the integrand of
    eq. ``resurf``), ``alpha[i]`` and ``upsilon_coeff[i]`` (eq. ``errd``: ``upsilon_i =
    upsilon_coeff_i ||xbar||``). ``Su_inv`` is ``S_u^-1`` (m, m). The renderer prints these
    very numbers, so every backend uses the same constants.
    """

    name: str
    n: int
    m: int
    sample_time: float
    theta: np.ndarray          # (N,)
    breakpoints: np.ndarray    # (L+1,) for L slabs
    lower: np.ndarray          # (N,) box over xbar
    upper: np.ndarray          # (N,)
    S: np.ndarray              # (m, N)
    Su_inv: np.ndarray         # (m, m)
    gamma: float
    delta: float
    K: np.ndarray              # (L, m, N)
    D: np.ndarray              # (L, m)
    M: np.ndarray              # (L, m, N)
    c: np.ndarray              # (L, m)
    alpha: np.ndarray          # (L,)
    upsilon_coeff: np.ndarray  # (L,)
    origin_slab: int
    P: np.ndarray | None = None             # (N, N) certified set xbar^T P xbar <= level
    level: float | None = None
    #: (N,) where the certified set meets each axis, the other variables 0: sqrt(level / P_kk)
    axis_intercepts: np.ndarray | None = None
    #: (N,) the certified set's extent along each variable, the others free:
    #: sqrt(level (P^-1)_kk); every point of the set has |xbar_k| <= extent[k] (attained)
    extent: np.ndarray | None = None
    #: (N,) the physical equilibrium [x_eq; u_eq] of a design written in physical
    #: coordinates (design.json ``system.equilibrium``); None: the model is in deviations.
    #: Everything above is in deviations from it; :class:`PhysicalController` converts.
    xbar_eq: np.ndarray | None = None
    #: a partition into cells: per added direction (xbar index, breakpoints); () for slabs
    directions: tuple[tuple[int, np.ndarray], ...] = ()

    @property
    def N(self) -> int:
        return self.n + self.m

    @property
    def has_equilibrium(self) -> bool:
        return self.xbar_eq is not None

    @property
    def has_certified_set(self) -> bool:
        return self.P is not None and self.level is not None

    @property
    def slab_count(self) -> int:
        return int(self.K.shape[0])


def constants(design: Design, step: bool = True) -> Constants:
    """Precompute the step's constants from a design (``M_i``, ``c_i``, ``S_u^-1``, ...).

    Parameters
    ----------
    design : Design
        A validated design (see :func:`ismpc_gen.design.from_dict`).
    step : bool
        True (default): the sampled step's constants, what the generated code prints (the
        input hold ``H_i`` and the drift ``dM_i``, ``dc_i`` of the record applied). False:
        the continuous-time law of eqs. ``cont`` and ``resurf`` itself (``K_i``, ``D_i``,
        ``M_i = S [Abar_i; K_i]``, ``c_i = S [C_i; D_i]``), which the continuous simulation
        integrates: ``H_i`` and ``dM_i`` are corrections for one sample of the design's dt.

    Returns
    -------
    Constants
        Read-only arrays; ``M_i = S [A_i B_i; K_i] + dM_i`` and ``c_i = S [C_i; D_i] + dc_i``
        (eq. ``resurf``; ``dM_i``, ``dc_i`` the record's ``gains.integrand_dM``/``dc``, the
        one-sample drift of ``s`` on slab ``i``'s PALM, 0 in a record without them).
    """
    n, m = design.n, design.m
    S = np.array(design.S, dtype=float)
    gains = [step_gains(sl.H if step else None, sl.K, sl.D) for sl in design.slabs]
    M, c = [], []
    for sl in design.slabs:
        top = np.hstack([sl.A, sl.B])                # Abar_i (n, N)
        Mi = matmul(S, np.vstack([top, sl.K]))
        ci = matvec(S, np.concatenate([sl.C, sl.D]))
        if step and sl.dM is not None:   # the one-sample drift of s taken out (integrand_dM)
            Mi, ci = Mi + sl.dM, ci + sl.dc
        M.append(Mi)
        c.append(ci)
    return Constants(
        name=design.name, n=n, m=m, sample_time=float(design.sample_time),
        theta=_frozen(design.theta), breakpoints=_frozen(design.breakpoints),
        lower=_frozen(design.lower), upper=_frozen(design.upper),
        S=_frozen(S), Su_inv=_frozen(inverse(S[:, n:])),
        gamma=float(design.gamma), delta=float(design.delta),
        K=_frozen([kd[0] for kd in gains]), D=_frozen([kd[1] for kd in gains]),
        M=_frozen(M), c=_frozen(c),
        alpha=_frozen([sl.alpha for sl in design.slabs]),
        upsilon_coeff=_frozen([sl.upsilon_coeff for sl in design.slabs]),
        origin_slab=int(design.origin_slab),
        **_certified_set(design),
        **({"xbar_eq": _frozen(design.xbar_eq)} if getattr(design, "equilibrium", ()) else {}),
        **({"directions": tuple((int(j), _frozen(b)) for j, b in design.directions)}
           if getattr(design, "directions", ()) else {}),
    )


def axis_intercepts(P, level: float) -> np.ndarray:
    """Per variable, where ``{xbar : xbar^T P xbar <= level}`` meets its axis (the other
    variables 0): ``sqrt(level / P_kk)``. Not a bound on the set: see :func:`extents`."""
    d = np.diag(np.asarray(P, dtype=float))
    return np.sqrt(max(float(level), 0.0) / d)


def extents(P, level: float) -> np.ndarray:
    """Per variable, the extent of ``{xbar : xbar^T P xbar <= level}`` (the others free):
    ``sqrt(level (P^-1)_kk)``. Every point of the set has ``|xbar_k| <= extent[k]``, with
    equality at ``xbar = +-extent[k] P^-1 e_k / (P^-1)_kk``; at least the axis intercept."""
    d = np.diag(np.linalg.inv(np.asarray(P, dtype=float)))
    return np.sqrt(max(float(level), 0.0) * d)


def set_widths(inv) -> tuple[np.ndarray, np.ndarray]:
    """``(axis_intercepts, extent)`` of a certified set (``design.InvariantSet``): the
    record's lists, each derived from ``P`` and ``level`` when the record has none (a
    record written before they were stored)."""
    ai = axis_intercepts(inv.P, inv.level) if inv.axis_intercepts is None else inv.axis_intercepts
    ex = extents(inv.P, inv.level) if inv.extent is None else inv.extent
    return _frozen(ai), _frozen(ex)


def _certified_set(design: Design) -> dict:
    inv = design.invariant_set
    if inv is None:
        return {}
    ai, ex = set_widths(inv)
    return {"P": _frozen(inv.P), "level": float(inv.level), "axis_intercepts": ai, "extent": ex}


def first_outside(c: Constants, xbar) -> int:
    """Index of the first component of ``xbar`` outside ``[lower, upper]`` (a NaN counts as
    outside), -1 if none."""
    xb = np.asarray(xbar, dtype=float)
    out = np.flatnonzero(~((xb >= c.lower) & (xb <= c.upper)))
    return int(out[0]) if out.size else -1


def certified_margin(c: Constants, xbar) -> float:
    """``V / level`` with ``V = xbar^T P xbar`` (see the module docstring), or
    :data:`MARGIN_INVALID`."""
    xb = np.asarray(xbar, dtype=float)
    if not c.has_certified_set or not _all_finite(xb):
        return MARGIN_INVALID
    with np.errstate(all="ignore"):
        v = dot(xb, matvec(c.P, xb)) / c.level
    return v if math.isfinite(v) and v < MARGIN_INVALID else MARGIN_INVALID


def locate(c: Constants, xbar) -> tuple[int, bool]:
    """Slab of ``theta^T xbar`` and whether ``xbar`` lies outside the box X x U.

    Parameters
    ----------
    c : Constants
    xbar : array_like, shape (N,)

    Returns
    -------
    (int, bool)
        The slab index (the nearest slab when ``theta^T xbar`` is beyond the outer breakpoints;
        0 when it is NaN) and ``True`` when some component is outside ``[lower, upper]`` or is
        not finite.
    """
    xb = np.asarray(xbar, dtype=float)
    sigma = dot(c.theta, xb)
    index = int(np.count_nonzero(c.breakpoints[1:-1] <= sigma))
    for j, b in c.directions:       # a cell: one more search per added direction, row-major
        index = index * (len(b) - 1) + int(np.count_nonzero(b[1:-1] <= xb[j]))
    inside = bool(np.all((xb >= c.lower) & (xb <= c.upper)))
    return index, not inside


def norm(v) -> float:
    """Euclidean norm as ``sqrt(sum v_k^2)`` (no rescaling, so it overflows like the C code)."""
    return math.sqrt(dot(v, v))


def udot(c: Constants, i: int, xbar, s) -> np.ndarray:
    """The control law, Theorem 1 eq. ``cont`` with ``sgn(s) ~ s / (||s|| + delta)``.

    ``udot = K_i xb + D_i - (gamma + alpha_i + upsilon_coeff_i ||xb||) S_u^-1 s / (||s|| + delta)``

    Parameters
    ----------
    c : Constants
    i : int
        Slab index.
    xbar : array_like, shape (N,)
    s : array_like, shape (m,)
        The sliding variable of eq. ``resurf``.
    """
    xb = np.asarray(xbar, dtype=float)
    sv = np.asarray(s, dtype=float)
    gain = (c.gamma + c.alpha[i] + c.upsilon_coeff[i] * norm(xb)) / (norm(sv) + c.delta)
    return (matvec(c.K[i], xb) + c.D[i]) - gain * matvec(c.Su_inv, sv)


def surface_rate(c: Constants, i: int, xbar) -> np.ndarray:
    """The integrand of eq. ``resurf``: ``S [(R1 Abar_i + R2 Kbar_i) xb + Cbar_i]``.

    Equal to ``M_i xb + c_i`` with the precomputed :class:`Constants`.
    """
    return matvec(c.M[i], xbar) + c.c[i]


def _all_finite(*arrays) -> bool:
    return all(bool(np.all(np.isfinite(a))) for a in arrays)


class Controller:
    """The sampled controller, exactly what the generated C and Python do.

    Parameters
    ----------
    design : Design or Constants
    x0 : array_like, shape (n,)
    u0 : array_like, shape (m,), optional
        Defaults to zeros (the paper's ``u(0) = 0``).

    Attributes
    ----------
    u : numpy.ndarray
        The current input (the controller state, eq. ``cont`` integrates ``udot``).
    integral : numpy.ndarray
        ``I``, the integral term of eq. ``resurf``.
    xbar0 : numpy.ndarray
        ``[x0; u0]``.
    region : int
        Slab used by the last step (-1 before the first step or after a non-finite input).
    outside : int
        Index in ``[x; u]`` of the first variable outside X x U at the last ``init``/``step``
        (-1 if none or if the call was rejected as :data:`NONFINITE`/:data:`BAD_DT`).
    status : int
        Flags of the last call (:data:`OUTSIDE_REGION`, :data:`NONFINITE`, :data:`BAD_DT`).
    """

    def __init__(self, design: Design | Constants, x0, u0=None):
        self.constants = design if isinstance(design, Constants) else constants(design)
        self.init(x0, u0)

    def init(self, x0, u0=None) -> int:
        """(Re)start: ``xb0 = [x0; u0]``, ``I = 0``, ``u = u0``; returns the status.

        A non-finite ``x0`` or ``u0`` gives :data:`NONFINITE` and the zero state; a start outside
        the box gives :data:`OUTSIDE_REGION` (the state is set all the same).
        """
        c = self.constants
        x = np.array(x0, dtype=float).reshape(c.n)
        u = np.zeros(c.m) if u0 is None else np.array(u0, dtype=float).reshape(c.m)
        self.x_err: np.ndarray | None = None     # see PhysicalController
        self.x0_err: np.ndarray | None = None
        self.region = -1
        self.outside = -1
        self.integral = np.zeros(c.m)
        self.rounding = Rounding(np.zeros(c.m), np.zeros(c.m))
        if not _all_finite(x, u):
            self.xbar0 = np.zeros(c.N)
            self.u = np.zeros(c.m)
            self.status = NONFINITE
            return self.status
        self.xbar0 = np.concatenate([x, u])
        self.u = u
        self.outside = first_outside(c, self.xbar0)
        self.status = OUTSIDE_REGION if self.outside >= 0 else OK
        return self.status

    def surface_scale(self, x) -> np.ndarray:
        """The rounding scale of :meth:`surface` (:func:`surface_scale`)."""
        c = self.constants
        xb = np.concatenate([np.asarray(x, dtype=float).reshape(c.n), self.u])
        return surface_scale(c, xb, self.xbar0, self.integral, self.rounding,
                             getattr(self, "x_err", None), getattr(self, "x0_err", None))

    def margin_scale(self, x) -> float:
        """The rounding scale of :meth:`certified_margin` (:func:`margin_scale`)."""
        c = self.constants
        xb = np.concatenate([np.asarray(x, dtype=float).reshape(c.n), self.u])
        return margin_scale(c, xb, self.rounding.u_err)

    def certified_margin(self, x) -> float:
        """``V / level`` at ``xb = [x; u]`` with the current ``u`` (:func:`certified_margin`)."""
        c = self.constants
        return certified_margin(c, np.concatenate([np.asarray(x, dtype=float).reshape(c.n),
                                                   self.u]))

    def surface(self, x) -> np.ndarray:
        """``s = S (xb - xb0) - I`` with ``xb = [x; u]`` (eq. ``resurf``)."""
        c = self.constants
        xb = np.concatenate([np.asarray(x, dtype=float).reshape(c.n), self.u])
        with np.errstate(all="ignore"):
            return matvec(c.S, xb - self.xbar0) - self.integral

    def step(self, x, dt=None) -> np.ndarray:
        """One sample of the law (steps 1-5 of the module docstring); returns a copy of ``u``."""
        c = self.constants
        dt = c.sample_time if dt is None else float(dt)
        x = np.asarray(x, dtype=float).reshape(c.n)
        status = 0
        if not _all_finite(x):
            status |= NONFINITE
        if not (np.isfinite(dt) and dt > 0.0):
            status |= BAD_DT
        s_scale = self.surface_scale(x)
        if status:
            self.status, self.region, self.outside = status, -1, -1
            self.rounding = self.rounding.kept(s_scale)
            return self.u.copy()
        xb = np.concatenate([x, self.u])
        i = locate(c, xb)[0]
        self.outside = first_outside(c, xb)
        status = OUTSIDE_REGION if self.outside >= 0 else OK
        with np.errstate(all="ignore"):      # overflow is flagged below, as in C
            s = matvec(c.S, xb - self.xbar0) - self.integral
            new_integral = self.integral + dt * surface_rate(c, i, xb)
            new_u = self.u + dt * udot(c, i, xb, s)
            rounding = self.rounding.step(c, i, xb, self.integral, s, s_scale, dt,
                                          getattr(self, "x_err", None))
        if not _all_finite(new_u, new_integral):
            status |= NONFINITE
            self.rounding = self.rounding.kept(s_scale)
        else:
            self.u, self.integral = new_u, new_integral
            self.rounding = rounding
        self.status, self.region = status, i
        return self.u.copy()


class PhysicalController:
    """The step of a design written in physical coordinates, as the generated code runs it:
    the physical measurement in, the physical input out, the state in deviations.

    ``init(x0, u0)``: the core :class:`Controller` starts from ``x0 - x_eq`` and
    ``u0 - u_eq`` (``u0`` None: the equilibrium input, deviation 0); ``step(x, dt)`` steps it
    at ``x - x_eq`` and returns ``u_eq +`` its input; ``surface(x)`` and
    ``certified_margin(x)`` at ``x - x_eq``. Each difference is one double subtraction, in
    this order, exactly what the generated C and Python do. ``u`` is the physical input,
    ``du`` the deviation the core integrates; ``core`` is the deviation controller.

    The rounding scales (:attr:`rounding`) add the conversion: a measurement rounded to the
    step's precision and shifted carries an error of at most ``gamma_k (|x| + |x_eq|)``, and
    the output sum ``du + u_eq`` one of ``gamma_k (|du| + |u_eq|)``.
    """

    def __init__(self, design: Design | Constants, x0, u0=None):
        self.constants = design if isinstance(design, Constants) else constants(design)
        if not self.constants.has_equilibrium:
            raise ValueError("the design has no equilibrium: use Controller")
        c = self.constants
        self.core = Controller(c, np.zeros(c.n))
        self.init(x0, u0)

    @property
    def x_eq(self) -> np.ndarray:
        return self.constants.xbar_eq[:self.constants.n]

    @property
    def u_eq(self) -> np.ndarray:
        return self.constants.xbar_eq[self.constants.n:]

    def _dx(self, x) -> np.ndarray:
        return np.asarray(x, dtype=float).reshape(self.constants.n) - self.x_eq

    def _errors(self, x) -> None:
        ax = np.abs(np.asarray(x, dtype=float).reshape(self.constants.n))
        with np.errstate(all="ignore"):
            err = np.concatenate([ax + np.abs(self.x_eq), np.zeros(self.constants.m)])
        self.core.x_err = np.where(np.isfinite(err), err, 0.0)

    def init(self, x0, u0=None) -> int:
        c, core = self.constants, self.core
        x = np.asarray(x0, dtype=float).reshape(c.n)
        u = None if u0 is None else np.asarray(u0, dtype=float).reshape(c.m)
        with np.errstate(all="ignore"):
            status = core.init(x - self.x_eq, None if u is None else u - self.u_eq)
        zero = np.zeros(c.m)
        if status & NONFINITE:          # the zero state: exact
            core.x0_err = np.zeros(c.N)
            core.rounding = Rounding(zero.copy(), zero.copy())
        else:
            eu = zero if u is None else np.abs(u) + np.abs(self.u_eq)
            core.x0_err = np.concatenate([np.abs(x) + np.abs(self.x_eq), eu])
            core.rounding = Rounding(eu.copy(), zero.copy())
        core.x_err = np.zeros(c.N)
        return status

    @property
    def status(self) -> int:
        return self.core.status

    @property
    def region(self) -> int:
        return self.core.region

    @property
    def outside(self) -> int:
        return self.core.outside

    @property
    def integral(self) -> np.ndarray:
        return self.core.integral

    @property
    def du(self) -> np.ndarray:
        return self.core.u

    @property
    def u(self) -> np.ndarray:
        with np.errstate(all="ignore"):
            return self.core.u + self.u_eq

    @property
    def rounding(self) -> Rounding:
        r = self.core.rounding
        u_scale = r.u_scale if r.u_scale.size == 0 else r.u_scale + np.abs(self.u_eq)
        return Rounding(r.u_err, r.integral_err, r.s_scale, u_scale)

    def surface(self, x) -> np.ndarray:
        with np.errstate(all="ignore"):
            return self.core.surface(self._dx(x))

    def surface_scale(self, x) -> np.ndarray:
        self._errors(x)
        with np.errstate(all="ignore"):
            return self.core.surface_scale(self._dx(x))

    def certified_margin(self, x) -> float:
        with np.errstate(all="ignore"):
            return self.core.certified_margin(self._dx(x))

    def margin_scale(self, x) -> float:
        c = self.constants
        with np.errstate(all="ignore"):
            dx = self._dx(x)
            base = self.core.margin_scale(dx)
            if base == 0.0:
                return 0.0
            xb = np.concatenate([dx, self.core.u])
            ex = np.abs(np.asarray(x, dtype=float)) + np.abs(self.x_eq)
            return base + 2.0 * dot(np.abs(matvec(c.P, xb))[:c.n], ex) / c.level

    def step(self, x, dt=None) -> np.ndarray:
        """One sample at the physical ``x``; returns the physical input."""
        self._errors(x)
        with np.errstate(all="ignore"):
            du = self.core.step(self._dx(x), dt)
            return du + self.u_eq


def controller(design: Design | Constants, x0, u0=None):
    """The reference step with the generated code's interface: :class:`PhysicalController`
    (physical measurement and input) for a design with an equilibrium, else
    :class:`Controller`."""
    c = design if isinstance(design, Constants) else constants(design)
    return PhysicalController(c, x0, u0) if c.has_equilibrium else Controller(c, x0, u0)


# ----------------------------------------------------------------------------- rounding scales

def chain_length(n: int, m: int) -> int:
    """The longest chain of dependent floating-point operations in one step, ``N + m + 9``
    with ``N = n + m`` (covers ``certified_margin``'s ``2 N + 2`` too, see
    :func:`rounding_gamma`).

    ``s``: ``N`` differences, products and sums, minus ``I`` (``N + 2``); ``||s|| + delta``
    (``m + 2`` more); the gain's division (1); ``S_u^-1 s`` (``m``) is shorter; ``gain * sw``
    (1); ``(K xb + D) - gain sw`` (2); ``dt *`` and ``u +`` (2): ``N + m + 9`` in all; the
    numerator ``gamma + alpha + upsilon ||xb||`` (``N + 3``) and ``I + dt (M xb + c)``
    (``N + 3``) are shorter.
    """
    N = n + m
    return max(N + m + 9, 2 * N + 2)


def rounding_gamma(n: int, m: int, unit_roundoff: float) -> float:
    """``gamma_k = k u / (1 - k u)`` for ``k = chain_length(n, m)`` (Higham, Accuracy and
    Stability of Numerical Algorithms, Lemma 3.1): any evaluation order of a chain of ``k``
    roundings (reassociated, contracted into FMAs or not) has a relative error at most
    ``gamma_k`` in each term of the chain's expanded sum."""
    k = chain_length(n, m)
    return k * unit_roundoff / (1.0 - k * unit_roundoff)


@dataclass(frozen=True)
class Rounding:
    """A first-order running error analysis of the step, in units of ``gamma_k``
    (:func:`rounding_gamma`): an evaluation of the step whose chains are at most
    :func:`chain_length` roundings long, in any order, differs from the exact value of each
    output by at most ``gamma_k`` times its scale (to first order in ``gamma_k``).

    ``u_err``/``integral_err`` are the scales of the errors the state (``u``, ``I``) carries
    from earlier steps (0 after ``init``: ``u0`` and ``I = 0`` are exact); ``s_scale`` and
    ``u_scale`` those of the last step's outputs (see :func:`surface_scale` and
    :meth:`step`).
    """

    u_err: np.ndarray
    integral_err: np.ndarray
    s_scale: np.ndarray = field(default_factory=lambda: np.zeros(0))
    u_scale: np.ndarray = field(default_factory=lambda: np.zeros(0))

    def kept(self, s_scale) -> Rounding:
        """A step that kept the state: the output ``u`` is the state's."""
        return Rounding(self.u_err, self.integral_err, s_scale, self.u_err.copy())

    def step(self, c: Constants, i: int, xb, integral, s, s_scale, dt: float,
             x_err=None) -> Rounding:
        """The scales after one accepted step, at the reference's values.

        ``udot_r = (K xb + D)_r - g sw_r`` with ``g = num / den``, ``num = gamma + alpha_i +
        upsilon_i ||xb||``, ``den = ||s|| + delta``, ``sw = S_u^-1 s``:
        ``u_scale = u_err + |u| + dt (|K| |xb| + |D| + |g sw| + g |S_u^-1| s_scale
        + |sw| (g sum s_scale + upsilon sum u_err) / den + |K_u| u_err)`` (its own terms, the
        error of ``s`` through ``sw`` and through ``||s||`` in ``den``, and the error of the
        state's ``u`` through ``K_u`` and ``||xb||``), and
        ``I_err' = I_err + |I| + dt (|M| |xb| + |c| + |M_u| u_err)``. ``x_err`` (N,), when
        given, is the error scale ``xb`` itself carries (a physical measurement converted to
        deviations, :class:`PhysicalController`): it enters through ``K``, ``||xb||`` and ``M``.
        """
        n = c.n
        ax, ai = np.abs(xb), np.abs(integral)
        eu, ei = self.u_err, self.integral_err
        num = c.gamma + c.alpha[i] + c.upsilon_coeff[i] * norm(xb)
        den = norm(s) + c.delta
        g = num / den
        sw = np.abs(matvec(c.Su_inv, s))
        aK, aM = np.abs(c.K[i]), np.abs(c.M[i])
        rate = (matvec(aK, ax) + np.abs(c.D[i]) + g * sw + g * matvec(np.abs(c.Su_inv), s_scale)
                + sw * (g * _sum(s_scale) + c.upsilon_coeff[i] * _sum(eu))
                / den + matvec(aK[:, n:], eu))
        if x_err is not None:
            rate = rate + matvec(aK, x_err) + sw * (c.upsilon_coeff[i] * _sum(x_err)) / den
        u_scale = eu + ax[n:] + abs(dt) * rate
        i_err = ei + ai + abs(dt) * (matvec(aM, ax) + np.abs(c.c[i]) + matvec(aM[:, n:], eu))
        if x_err is not None:
            i_err = i_err + abs(dt) * matvec(aM, x_err)
        return Rounding(u_scale.copy(), i_err, np.asarray(s_scale), u_scale)


def surface_scale(c: Constants, xbar, xbar0, integral, rounding: Rounding, x_err=None,
                  x0_err=None) -> np.ndarray:
    """The rounding scale of ``s = S (xb - xb0) - I`` (units of ``gamma_k``):
    ``|S| (|xb| + |xb0|) + |I| + |S_u| u_err + I_err`` (its terms, and the errors the state
    carries), plus ``|S| (x_err + x0_err)`` for the errors ``xb`` and ``xb0`` carry from a
    physical measurement (:class:`PhysicalController`)."""
    aS = np.abs(c.S)
    ax, ax0 = np.abs(np.asarray(xbar, dtype=float)), np.abs(np.asarray(xbar0, dtype=float))
    with np.errstate(all="ignore"):
        out = (matvec(aS, ax + ax0) + np.abs(integral) + matvec(aS[:, c.n:], rounding.u_err)
               + rounding.integral_err)
        if x_err is not None:
            out = out + matvec(aS, x_err + x0_err)
        return out


def margin_scale(c: Constants, xbar, u_err) -> float:
    """The rounding scale of :func:`certified_margin` (units of ``gamma_k``):
    ``(sum_i |xb_i| sum_j |P_ij| |xb_j| + 2 sum_k |(P xb)_n+k| u_err_k) / level`` (the terms
    of ``V`` and the error the state's ``u`` carries); 0 without a certified set or when the
    margin is :data:`MARGIN_INVALID`."""
    if not c.has_certified_set or certified_margin(c, xbar) == MARGIN_INVALID:
        return 0.0
    ax = np.abs(np.asarray(xbar, dtype=float))
    aP = np.abs(c.P)
    v = dot(ax, matvec(aP, ax)) + 2.0 * dot(np.abs(matvec(c.P, xbar))[c.n:], u_err)
    return v / c.level


def flag_names(status: int) -> str:
    """``"OK"`` or the OR-ed flags by name, e.g. ``"OUTSIDE_REGION|NONFINITE"``."""
    names = [n for n, bit in FLAG_NAMES if status & bit]
    return "|".join(names) if names else "OK"
