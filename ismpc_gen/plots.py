"""Figures like the paper's (states, input, s(t), phase portrait) and the Monte Carlo scatter.

Every figure is drawn on a private :class:`matplotlib.figure.Figure` with the Agg canvas (no
pyplot state), at a fixed size and dpi, and saved without the ``Software`` PNG tag, so the same
data gives the same bytes on the same matplotlib build.

The certified set of initial states, ``{xbar : xbar^T P xbar <= level}`` over ``xbar = [x; u]``
(design.json ``certificate.invariant_set``), is N-dimensional. On the (x1, x2) plane it is drawn
two ways, and the legend says which is which:

- the *slice* through the other coordinates of the start (for the pendulum: ``u = u(0)``), i.e.
  the starts that differ from the plotted one only in (x1, x2) and are certified;
- the *projection* (shadow): (x1, x2) for which *some* value of the other coordinates is
  certified.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

FIGSIZE = (6.4, 4.0)
DPI = 110
COLORS = {"converged": "#1a9850", "stayed": "#fdae61", "left": "#d73027", "failed": "#000000"}


def _figure(size=FIGSIZE):
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    fig = Figure(figsize=size, dpi=DPI)
    FigureCanvasAgg(fig)
    return fig


def _save(fig, path) -> Path:
    p = Path(path)
    fig.savefig(p, dpi=DPI, format="png", metadata={"Software": None})
    return p


def certified_set(design):
    """``(P, level)`` of the certified set, or None when the design has none."""
    inv = design.invariant_set
    if inv is None:
        return None
    return np.array(inv.P, dtype=float), inv.level


def ellipse_slice(P, level, plane, point):
    """Boundary of ``{xbar : xbar^T P xbar <= level}`` on a 2-D plane through ``point``.

    The coordinates ``plane = (a, b)`` vary, the others stay at ``point``'s values. Returns an
    array (K, 2) of boundary points, or None when the slice is empty.
    """
    P = np.asarray(P, float)
    N = P.shape[0]
    a = list(plane)
    r = [k for k in range(N) if k not in a]
    z = np.asarray(point, float)[r]
    Pyy = P[np.ix_(a, a)]
    Pyz = P[np.ix_(a, r)]
    Pzz = P[np.ix_(r, r)]
    if r:
        center = -np.linalg.solve(Pyy, Pyz @ z)
        lev = level - float(z @ Pzz @ z) + float(center @ Pyy @ center)
    else:
        center, lev = np.zeros(2), level
    if lev <= 0:
        return None
    return center + _ellipse(Pyy, lev)


def ellipse_projection(P, level, plane):
    """Boundary of the projection (shadow) of the ellipsoid onto ``plane``: (K, 2)."""
    Pinv = np.linalg.inv(np.asarray(P, float))
    a = list(plane)
    return _ellipse(np.linalg.inv(Pinv[np.ix_(a, a)]), level)


def _ellipse(E, level, k=241):
    """Points y with y^T E y = level (E 2x2 positive definite)."""
    w, V = np.linalg.eigh((E + E.T) / 2)
    ang = np.linspace(0.0, 2 * np.pi, k)
    circle = np.stack([np.cos(ang), np.sin(ang)], axis=1)
    return (circle * np.sqrt(level / w)) @ V.T


def _plane(design):
    """Indices over xbar and labels of the phase plane: (x1, x2), or (x1, u1) when n = 1."""
    names = design.states + design.inputs
    return (0, 1), (axis_label(design, names[0]), axis_label(design, names[1]))


def axis_label(design, name: str) -> str:
    """An axis label: the variable and its ``[units]`` entry, if the spec gives one."""
    unit = design.unit(name) if hasattr(design, "unit") else ""
    return f"{name} [{unit}]" if unit else name


def _decorate_plane(ax, design, point, *, label_sets=True):
    """Box X x U, slab boundaries and the certified set on the phase plane."""
    (a, b), (la, lb) = _plane(design)
    lo, hi = design.lower, design.upper
    ax.add_patch(_rect(lo[a], lo[b], hi[a] - lo[a], hi[b] - lo[b]))
    # Slab boundaries theta^T xbar = b_k with the other coordinates at ``point``; none when
    # theta does not involve the plane's axes (attitude_tanh's slabs along u on the (ang, w)
    # plane: the whole plane is one slab's)
    th = design.theta
    rest = float(sum(th[k] * point[k] for k in range(design.N) if k not in (a, b)))
    scale = max(abs(float(t)) for t in th)
    on_plane = max(abs(th[a]), abs(th[b])) > 1e-12 * scale
    for k, bp in enumerate(design.breakpoints[1:-1] if on_plane else ()):
        lab = "slab boundaries" if k == 0 else None
        if abs(th[b]) < 1e-12 * max(1.0, abs(th[a])):
            ax.axvline((bp - rest) / th[a], color="0.55", lw=0.8, ls=":", label=lab)
        else:
            xs = np.array([lo[a], hi[a]])
            ax.plot(xs, (bp - rest - th[a] * xs) / th[b], color="0.55", lw=0.8, ls=":", label=lab)
    for j, bj in getattr(design, "directions", ()):    # a partition into cells
        if j not in (a, b):
            continue
        for k, bp in enumerate(bj[1:-1]):
            lab = f"cell boundaries ({(design.states + design.inputs)[j]})" if k == 0 else None
            line = ax.axvline if j == a else ax.axhline
            line(float(bp), color="0.55", lw=0.8, ls="-.", label=lab)
    cs = certified_set(design)
    if cs is not None:
        P, level = cs
        names = design.states + design.inputs
        others = [k for k in range(design.N) if k not in (a, b)]
        sl = ellipse_slice(P, level, (a, b), point)
        fixed = ", ".join(f"{names[k]}={point[k]:.3g}" for k in others)
        if sl is not None:
            ax.plot(sl[:, 0], sl[:, 1], color="#2166ac", lw=1.4,
                    label=f"certified set, slice at {fixed}" if label_sets else None)
        pr = ellipse_projection(P, level, (a, b))
        ax.plot(pr[:, 0], pr[:, 1], color="#2166ac", lw=0.9, ls="--",
                label="certified set, projection" if label_sets else None)
    ax.set_xlim(lo[a] - 0.05 * (hi[a] - lo[a]), hi[a] + 0.05 * (hi[a] - lo[a]))
    ax.set_ylim(lo[b] - 0.05 * (hi[b] - lo[b]), hi[b] + 0.05 * (hi[b] - lo[b]))
    ax.set_xlabel(la)
    ax.set_ylabel(lb)


def _rect(x, y, w, h):
    from matplotlib.patches import Rectangle

    return Rectangle((x, y), w, h, fill=False, ec="k", lw=1.0, label="X x U")


def _events(ax, result):
    if result.left_region is not None:
        ax.axvline(result.left_region["time"], color=COLORS["left"], lw=0.9, ls="--",
                   label=f"left X x U ({result.left_region['bound']})")
    if result.sliding_time is not None:
        ax.axvline(result.sliding_time, color="#762a83", lw=0.8, ls=":", label="sliding reached")
    if result.converged_time is not None:
        ax.axvline(result.converged_time, color=COLORS["converged"], lw=0.8, ls=":",
                   label="converged")


def _title(result, what):
    mode = result.mode if result.sample_time is None else \
        f"{result.mode}, dt = {result.sample_time:.3g} s"
    return f"{what} ({mode})"


def _draw(ax, result, t, y, *, held: bool = False, **kw):
    """A line; in sampled mode the held input as steps (u_k was applied on (t_{k-1}, t_k])."""
    if held and result.mode == "sampled":
        ax.step(t, y, where="pre", **kw)
    else:
        ax.plot(t, y, **kw)


def _finish_time_plot(fig, ax, result, ylabel: str, title: str, path) -> Path:
    """Events, labels, grid and legend of a plot over time; save it."""
    _events(ax, result)
    ax.set_xlabel("t [s]")
    ax.set_ylabel(ylabel)
    ax.set_title(_title(result, title))
    ax.grid(True, lw=0.3)
    ax.legend(fontsize=7, loc="best")
    fig.tight_layout()
    return _save(fig, path)


def plot_states(result, design, path) -> Path:
    """The states x(t) with their bounds (the paper's Fig. ``ex:invet`` (a))."""
    fig = _figure()
    ax = fig.add_subplot(1, 1, 1)
    for k, name in enumerate(design.states):
        _draw(ax, result, result.t, result.x[:, k], lw=1.2, label=axis_label(design, name))
    return _finish_time_plot(fig, ax, result, "x", "states", path)


def plot_input(result, design, path) -> Path:
    """The input u(t) with the box U (the paper's Fig. ``ex:invet`` (b))."""
    fig = _figure()
    ax = fig.add_subplot(1, 1, 1)
    n = design.n
    for k, name in enumerate(design.inputs):
        _draw(ax, result, result.t, result.u[:, k], held=True, lw=1.2,
              label=axis_label(design, name))
        for lim in (design.lower[n + k], design.upper[n + k]):
            ax.axhline(lim, color="k", lw=0.6, ls="--")
    return _finish_time_plot(fig, ax, result, "u", "input (dashed: bounds of U)", path)


def plot_surface(result, design, path) -> Path:
    """The sliding variable s(t) of eq. ``resurf`` and its tolerance (Fig. ``ex:invet`` (c))."""
    fig = _figure()
    ax = fig.add_subplot(1, 1, 1)
    for k in range(design.m):
        _draw(ax, result, result.t, result.s[:, k], lw=1.2, label=f"s{k + 1}")
    tol = result.tolerances.get("s")
    peak = float(np.max(np.abs(result.s))) if result.s.size else 0.0
    if tol is not None and tol <= 10.0 * peak:
        ax.axhline(tol, color="0.4", lw=0.6, ls=":", label=f"|s| tolerance {tol:.3g}")
        ax.axhline(-tol, color="0.4", lw=0.6, ls=":")
    elif tol is not None:      # keep s readable: the tolerance is far above it
        ax.plot([], [], " ", label=f"|s| tolerance {tol:.3g} (off scale; max |s| {peak:.3g})")
    return _finish_time_plot(fig, ax, result, "s", "integral sliding variable s(t)", path)


def plot_phase(result, design, path) -> Path:
    """Phase portrait on (x1, x2) with X x U, slab boundaries and the certified set.

    The certified set is drawn as its slice through the start's other coordinates and as its
    projection (see the module docstring); the legend says which line is which.
    """
    fig = _figure((6.4, 4.8))
    ax = fig.add_subplot(1, 1, 1)
    (a, b), _ = _plane(design)
    xbar = np.hstack([result.x, result.u])
    start = np.concatenate([result.x0, result.u0])
    _decorate_plane(ax, design, start)
    ax.plot(xbar[:, a], xbar[:, b], color="#b2182b", lw=1.3, label="trajectory")
    ax.plot([start[a]], [start[b]], "o", color="#b2182b", ms=4, label="start")
    if result.left_region is not None:
        ax.plot([xbar[-1, a]], [xbar[-1, b]], "x", color="k", ms=7,
                label=f"left X x U at t = {result.left_region['time']:.3g} s")
    ax.set_title(_title(result, "phase portrait"))
    ax.grid(True, lw=0.3)
    ax.legend(fontsize=6, loc="best")
    fig.tight_layout()
    return _save(fig, path)


def plot_montecarlo(mc, design, path) -> Path:
    """Monte Carlo starts on (x1, x2), coloured by outcome; circles inside the certified set.

    The certified set is drawn as its slice at the other coordinates 0 and as its projection;
    starts inside it that fail are drawn large, with a black edge.
    """
    fig = _figure((6.4, 4.8))
    ax = fig.add_subplot(1, 1, 1)
    (a, b), _ = _plane(design)
    _decorate_plane(ax, design, np.zeros(design.N))
    starts = np.asarray(mc.starts, float)
    inside = np.asarray(mc.inside, bool)
    outcome = np.asarray(mc.outcomes)
    for key in ("converged", "stayed", "left", "failed"):
        for ins, marker in ((True, "o"), (False, "^")):
            sel = (outcome == key) & (inside == ins)
            if not sel.any():
                continue
            bad = ins and key != "converged"
            ax.scatter(starts[sel, a], starts[sel, b], s=30 if bad else 7, marker=marker,
                       c=COLORS[key], edgecolors="k" if bad else "none", linewidths=0.6,
                       label=f"{key}, {'inside' if ins else 'outside'} certified set "
                             f"({int(sel.sum())})")
    ax.set_title(f"Monte Carlo: {len(outcome)} starts, seed {mc.seed}")
    ax.grid(True, lw=0.3)
    ax.legend(fontsize=6, loc="best")
    fig.tight_layout()
    return _save(fig, path)
