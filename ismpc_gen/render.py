"""Render a design into C99 and pure-Python controllers, test vectors and a test program.

The semantics are those of :mod:`ismpc_gen.reference` (Theorem 1 eq. ``cont`` with the switching
gains of eq. ``errd``, on the integral surface of eq. ``resurf``). Every constant the generated
code uses is taken from :func:`ismpc_gen.reference.constants` (``M_i = S [Abar_i; K_i]``,
``c_i = S [C_i; D_i]``, ``S_u^-1``, ``gamma + alpha_i``), printed here as literals that round-trip
(17 significant digits for double, 9 with an ``f`` suffix for float). Templates only loop over
the typed data built here; they hold no mathematics and no precision branches.

Output (:func:`render`) is byte-identical on every run: sorted iteration, no dates, no paths.
"""

from __future__ import annotations

import difflib
import hashlib
import json
import math
import re
from collections.abc import Iterable, Sequence
from dataclasses import dataclass
from pathlib import Path

import jinja2
import numpy as np

from . import design as design_mod
from . import reference
from .backends import registry
from .backends.base import Backend, Printer, RenderJob, symbol_prefix, template_root
from .backends.c.printer import CPrinter, double_literal, float_literal
from .cells import cell_cuts
from .design import Design
from .errors import InputError

__all__ = ["render", "check", "vectors", "vectors_json", "load_vectors", "decode",
           "rendered_precision", "coverage_lines", "double_literal", "float_literal", "CPrinter",
           "PRECISIONS", "TOLERANCE", "TEMPLATE_DIR"]

#: Every precision a backend renders in (``render --precision``): the registry's.
PRECISIONS = registry.LiveTuple(registry.precisions)
VECTOR_SCHEMA = "ismpc-gen/vectors/1"
TOLERANCE = {"double": 1e-12, "single": 1e-4}
"""Relative tolerance of the vector replay: ``|got - want| <= tol * max(|want|, 1)``."""
VECTOR_MIN_STEPS = 1000


# ----------------------------------------------------------------------------- templates

#: The top-level ``templates/`` folder (:func:`ismpc_gen.backends.base.template_root`).
TEMPLATE_DIR: Path = template_root()


def _environment() -> jinja2.Environment:
    return jinja2.Environment(
        loader=jinja2.FileSystemLoader(str(TEMPLATE_DIR)),
        undefined=jinja2.StrictUndefined,
        trim_blocks=True,
        lstrip_blocks=True,
        keep_trailing_newline=True,
        autoescape=False,
    )


# ----------------------------------------------------------------------------- vectors

def _enc(v: float):
    """JSON form of one number: finite as is, non-finite as the strings "nan", "inf", "-inf"."""
    v = float(v)
    if math.isnan(v):
        return "nan"
    if math.isinf(v):
        return "inf" if v > 0 else "-inf"
    return 0.0 if v == 0.0 else v


def _scale(v: float) -> float:
    """A rounding scale (:class:`ismpc_gen.reference.Rounding`) as stored: finite values as
    they are, NaN (a NaN input, whose output is compared as NaN) as 0, an overflow as the
    largest double (the bound is void there; statuses are still exact)."""
    v = float(v)
    if math.isnan(v):
        return 0.0
    return min(v, float(np.finfo(np.float64).max))


def _dec(v) -> float:
    return float(v)   # float("nan"), float("inf"), float("-inf") parse as wanted


def _frobenius(a) -> float:
    v = np.ravel(np.asarray(a, dtype=float))
    return math.sqrt(reference.dot(v, v))


def _stiffness(c: reference.Constants) -> float:
    """A bound on the rate (1/s) of the input loop: ``||G_i||`` plus the smoothed switching
    slope ``(gamma + alpha_i + upsilon_i |box|) / delta ||S_u|| ||S_u^-1||`` (Frobenius norms:
    upper bounds, machine-independent)."""
    corner = np.maximum(np.abs(c.lower), np.abs(c.upper))
    box = math.sqrt(reference.dot(corner, corner))
    su = _frobenius(c.S[:, c.n:]) * _frobenius(c.Su_inv)
    rate = 0.0
    for i in range(c.slab_count):
        sw = (c.gamma + c.alpha[i] + c.upsilon_coeff[i] * box) / c.delta * su
        rate = max(rate, _frobenius(c.K[i][:, c.n:]) + sw)
    return rate


def _round_down(v: float) -> float:
    """``v`` rounded down to two significant digits (a dt that prints short and stable)."""
    e = math.floor(math.log10(v))
    return float(f"{math.floor(v / 10.0 ** (e - 1)) / 10.0:.1f}e{e}")


@dataclass
class _Recorder:
    c: reference.Constants
    segments: list

    def segment(self, label: str, x0, u0, dt: float, xs: Iterable, dts: Sequence | None = None,
                precisions: Sequence[str] = PRECISIONS):
        """One segment from the deviation start ``(x0, u0)`` and points ``xs`` (deviations,
        or functions of the deviation controller); a design with an equilibrium records
        (and replays) them as physical values (:class:`reference.PhysicalController`)."""
        c = self.c
        if c.has_equilibrium:
            n = c.n
            with np.errstate(all="ignore"):
                x0 = np.ravel(np.asarray(x0, float)) + c.xbar_eq[:n]
                u0 = np.ravel(np.asarray(u0, float)) + c.xbar_eq[n:]
            ctl = reference.PhysicalController(c, x0, u0)
            core = ctl.core
        else:
            ctl = core = reference.Controller(c, x0, u0)
        seg = {"label": label, "precisions": list(precisions),
               "x0": [_enc(v) for v in np.ravel(x0)],
               "u0": [_enc(v) for v in np.ravel(u0)], "init_status": ctl.status,
               "init_outside": ctl.outside, "steps": []}
        for k, x in enumerate(xs):
            x = x(core) if callable(x) else x
            if c.has_equilibrium:
                with np.errstate(all="ignore"):
                    x = np.asarray(x, float) + c.xbar_eq[:c.n]
            step_dt = dt if dts is None else dts[k]
            s = ctl.surface(x)
            margin = ctl.certified_margin(x)
            margin_scale = ctl.margin_scale(x)
            u = ctl.step(x, step_dt)
            seg["steps"].append({"x": [_enc(v) for v in x], "dt": _enc(step_dt),
                                 "u": [_enc(v) for v in u], "s": [_enc(v) for v in s],
                                 "margin": _enc(margin),
                                 "scale": {"s": [_scale(v) for v in ctl.rounding.s_scale],
                                           "u": [_scale(v) for v in ctl.rounding.u_scale],
                                           "margin": _scale(margin_scale)},
                                 "status": ctl.status, "region": ctl.region,
                                 "outside": ctl.outside})
        self.segments.append(seg)

    @property
    def steps(self) -> int:
        return sum(len(s["steps"]) for s in self.segments)


def _x_at_sigma(c: reference.Constants, base: np.ndarray, u: np.ndarray, sigma: float):
    """Move ``base`` along the largest theta_x component so that theta^T [x; u] = sigma."""
    tx = c.theta[: c.n]
    k = int(np.argmax(np.abs(tx)))
    x = np.array(base, dtype=float)
    if tx[k] == 0.0:
        return x
    rest = reference.dot(c.theta, np.concatenate([x, u])) - tx[k] * x[k]
    x[k] = (sigma - rest) / tx[k]
    return x


def vectors(design: Design) -> dict:
    """Test vectors from the NumPy reference :class:`~ismpc_gen.reference.Controller`.

    Deterministic segments, each starting with ``init`` (so rounding differences cannot grow
    over long recurrences): every slab, sweeps across every breakpoint (region switches), points
    exactly on and 1e-6 around each breakpoint, states outside the box on every side, huge
    values, NaN/Inf inputs, bad ``dt``, overflow of the new ``u`` (double only: a segment lists
    the precisions whose arithmetic it fits in ``"precisions"``), a non-finite and an
    out-of-box ``init``, and short runs at the design's sample time. Most segments use ``dt``
    below ``0.2 / rate`` where ``rate`` bounds the input loop (``||G_i||`` plus the smoothed
    switching slope), so the comparison between precisions stays meaningful. At least
    ``VECTOR_MIN_STEPS`` steps in all.
    """
    g = _VectorGen.of(design)
    for family in (_slab_segments, _sweep_segments, _breakpoint_segments, _cut_segments,
                   _box_segments, _huge_segments, _bad_input_segments, _sample_time_segments):
        family(g)
    c = g.c
    physical = {"equilibrium": [float(v) for v in c.xbar_eq]} if c.has_equilibrium else {}
    return {
        **physical,
        "schema": VECTOR_SCHEMA,
        "name": c.name,
        "design_sha256": design.sha256,
        "n": c.n, "m": c.m,
        "tolerance": dict(TOLERANCE),
        "chain_length": reference.chain_length(c.n, c.m),
        "dt_fast": g.dt_fast,
        "flags": {name: bit for name, bit in reference.FLAG_NAMES},
        "segments": g.rec.segments,
    }


@dataclass
class _VectorGen:
    """The box, step sizes, generator and recorder the vector segments share."""

    c: reference.Constants
    rng: np.random.Generator
    rec: _Recorder
    dt_fast: float
    dt_real: float
    real_steps: int

    @classmethod
    def of(cls, design: Design) -> _VectorGen:
        c = reference.constants(design)
        dt_fast = min(float(c.sample_time), _round_down(0.2 / max(_stiffness(c), 1e-300)))
        dt_real = float(c.sample_time)
        # at the real sample time a stiff loop may amplify rounding by up to (1 + dt rate) a
        # step: keep those segments short enough that single precision stays comparable
        # (<= 1e3 growth)
        growth = math.log1p(dt_real * _stiffness(c))
        real_steps = int(max(3, min(30, math.floor(math.log(1e3) / growth)))) \
            if growth > 0 else 30
        return cls(c, np.random.default_rng(20240611), _Recorder(c, []), dt_fast, dt_real,
                   real_steps)

    @property
    def n(self) -> int:
        return self.c.n

    @property
    def exact_points(self) -> tuple[str, ...]:
        """The precisions of segments whose points sit exactly on a breakpoint or a face."""
        return ("double",) if self.c.has_equilibrium else PRECISIONS

    @property
    def m(self) -> int:
        return self.c.m

    @property
    def lo(self) -> np.ndarray:
        return np.array(self.c.lower)

    @property
    def hi(self) -> np.ndarray:
        return np.array(self.c.upper)

    @property
    def bps(self) -> np.ndarray:
        return np.array(self.c.breakpoints)

    def away(self, sigma: float) -> float:
        """Keep a sweep point 1e-4 of the range off every breakpoint, so that the slab does not
        depend on rounding (the breakpoint segments test the boundaries exactly)."""
        bps = self.bps
        gap = 1e-4 * float(bps[-1] - bps[0])
        for bp in bps:
            if abs(sigma - bp) < gap:
                return float(bp + (gap if sigma >= bp else -gap))
        return float(sigma)

    def inner(self, frac: float = 0.5) -> np.ndarray:
        xlo, xhi = self.lo[:self.n], self.hi[:self.n]
        return (xlo + xhi) / 2 + frac * (self.rng.random(self.n) - 0.5) * (xhi - xlo)

    def uinner(self, frac: float = 0.3) -> np.ndarray:
        ulo, uhi = self.lo[self.n:], self.hi[self.n:]
        return (ulo + uhi) / 2 + frac * (self.rng.random(self.m) - 0.5) * (uhi - ulo)

    def on_sigma(self, base, sigmas) -> list:
        """Steps that move ``base`` onto each ``sigma`` given the controller's current u."""
        return [(lambda ctl, ss=ss, bb=base: _x_at_sigma(self.c, bb, ctl.u, float(ss)))
                for ss in sigmas]


def _slab_segments(g: _VectorGen) -> None:
    """1. every slab: random points with sigma inside the slab (for a cell, also each added
    state coordinate inside its interval)."""
    c, bps, m = g.c, g.bps, g.m
    for i in range(c.slab_count):
        k, cuts = cell_cuts(c.directions, i)
        a, b = bps[k], bps[k + 1]
        x0 = _x_at_sigma(c, _in_cuts(g, g.inner(0.3), cuts), np.zeros(m), float((a + b) / 2))
        sig = a + (b - a) * (0.05 + 0.9 * g.rng.random(24))
        bases = [g.inner(0.3) for _ in range(24)]
        if cuts:
            bases = [_in_cuts(g, bb, cuts) for bb in bases]
        xs = [(lambda ctl, bb=bb, ss=ss: _x_at_sigma(c, bb, ctl.u, float(ss)))
              for bb, ss in zip(bases, sig)]
        g.rec.segment(f"slab {i}", x0, g.uinner(0.1), g.dt_fast, xs)


def _in_cuts(g: _VectorGen, base: np.ndarray, cuts: list) -> np.ndarray:
    """``base`` with each added state coordinate at a seeded point inside its interval (an
    added input coordinate is the controller's own u: left as it comes)."""
    x = np.array(base, dtype=float)
    for j, a, b in cuts:
        if j < g.n:
            x[j] = a + (b - a) * (0.05 + 0.9 * float(g.rng.random()))
    return x


def _cut_segments(g: _VectorGen) -> None:
    """3b. on and around every inner breakpoint of an added state direction (cells)."""
    for j, b in g.c.directions:
        if j >= g.n:
            continue
        for k, bp in enumerate(b[1:-1], start=1):
            d = 1e-6 * max(1.0, abs(float(bp)))
            base = g.inner(0.2)
            pts = []
            for v in (bp - d, bp, bp + d, bp, bp - 10 * d, bp + 10 * d):
                x = np.array(base, dtype=float)
                x[j] = v
                pts.append(x)
            g.rec.segment(f"cut {j} breakpoint {k}", pts[1], np.zeros(g.m), g.dt_fast, pts,
                          precisions=g.exact_points)


def _sweep_segments(g: _VectorGen) -> None:
    """2. sweeps across all breakpoints, both directions, and a slow one at the sample time."""
    bps, m = g.bps, g.m
    for label, dt, frm, to, count in (("sweep up", g.dt_fast, bps[0], bps[-1], 40),
                                      ("sweep down", g.dt_fast, bps[-1], bps[0], 40),
                                      ("sweep up, sample time", g.dt_real, bps[0], bps[-1],
                                       g.real_steps)):
        base = g.inner(0.2)
        sig = [g.away(v) for v in np.linspace(frm, to, count)]
        g.rec.segment(label, _x_at_sigma(g.c, base, np.zeros(m), float(sig[0])), np.zeros(m),
                      dt, g.on_sigma(base, sig))


def _breakpoint_segments(g: _VectorGen) -> None:
    """3. on and around every breakpoint (including the outer ones). With an equilibrium the
    points are physical and their deviations rounded in the step's precision, so which side
    of a breakpoint they land on is decided in double only."""
    m = g.m
    for k, bp in enumerate(g.bps):
        d = 1e-6 * max(1.0, abs(float(bp)))
        base = g.inner(0.2)
        xs = g.on_sigma(base, (bp - d, bp, bp + d, bp, bp - 10 * d, bp + 10 * d))
        g.rec.segment(f"breakpoint {k}", _x_at_sigma(g.c, base, np.zeros(m), float(bp)),
                      np.zeros(m), g.dt_fast, xs, precisions=g.exact_points)


def _box_segments(g: _VectorGen) -> None:
    """4. outside the box on every side of every state and input."""
    n, m = g.n, g.m
    xlo, xhi, ulo, uhi = g.lo[:n], g.hi[:n], g.lo[n:], g.hi[n:]
    on_face = ((0.0, 0.01, 0.2, 1.0, 0.01, 0.0, -0.01),)
    if g.c.has_equilibrium:      # a point on a face: decided in double only (see above)
        on_face = ((0.001, 0.01, 0.2, 1.0, 0.01, 0.001, -0.01), (0.0, 0.01, 0.0, -0.01))
    for j in range(n):
        for side, edge in (("below", xlo[j]), ("above", xhi[j])):
            width = xhi[j] - xlo[j]
            for v, fs in enumerate(on_face):
                xs = []
                for f in fs:
                    x = g.inner(0.2)
                    x[j] = edge - f * width if side == "below" else edge + f * width
                    xs.append(x)
                g.rec.segment(f"x{j} {side} the box" + (", on its face" if v else ""),
                              g.inner(0.2), np.zeros(m), g.dt_fast, xs,
                              precisions=g.exact_points if v else PRECISIONS)
    for j in range(m):
        for sign in (-1.0, 1.0):
            u0 = g.uinner(0.0)
            u0[j] = (uhi[j] if sign > 0 else ulo[j]) + sign * 0.05 * (uhi[j] - ulo[j])
            g.rec.segment(f"u{j} {'above' if sign > 0 else 'below'} the box", g.inner(0.2), u0,
                          g.dt_fast, [g.inner(0.2) for _ in range(6)])


def _huge_segments(g: _VectorGen) -> None:
    """4b. huge values: they cancel catastrophically in s = S (xb - xb0) - I; in float that is
    far above any relative tolerance, so these run in double only (out-of-box states are
    tested above)."""
    for label, mags in (("huge values", (1e6, -1e8, 1e10)),
                        ("overflow", (1e30, 1e150, -1e200, 1e300, 1.7e308))):
        huge = []
        for mag in mags:
            for j in range(g.n):
                x = g.inner(0.2)
                x[j] = mag
                huge += [x, g.inner(0.2)]
        g.rec.segment(label, g.inner(0.2), np.zeros(g.m), g.dt_fast, huge,
                      precisions=("double",))


def _bad_input_segments(g: _VectorGen) -> None:
    """5. non-finite inputs and bad dt, interleaved with good steps (the state must be kept),
    a non-finite and an out-of-box init."""
    m, dt_fast = g.m, g.dt_fast
    bad = []
    for j in range(g.n):
        for v in (math.nan, math.inf, -math.inf):
            x = g.inner(0.2)
            x[j] = v
            bad += [g.inner(0.2), x]
    g.rec.segment("non-finite x", g.inner(0.2), np.zeros(m), dt_fast, bad + [g.inner(0.2)])
    dts = [dt_fast, 0.0, dt_fast, -dt_fast, dt_fast, math.nan, dt_fast, math.inf, dt_fast]
    g.rec.segment("bad dt", g.inner(0.2), np.zeros(m), dt_fast,
                  [g.inner(0.2) for _ in dts], dts)
    nan_x0 = g.inner(0.2)
    nan_x0[0] = math.nan
    g.rec.segment("non-finite init", nan_x0, np.zeros(m), dt_fast,
                  [g.inner(0.2) for _ in range(5)])
    out_x0 = g.inner(0.2)
    xlo, xhi = g.lo[:g.n], g.hi[:g.n]
    out_x0[0] = xhi[0] + 0.1 * (xhi[0] - xlo[0])
    g.rec.segment("init outside the box", out_x0, np.zeros(m), dt_fast,
                  [g.inner(0.2) for _ in range(5)])


def _sample_time_segments(g: _VectorGen) -> None:
    """6. short runs at the sample time, then random segments up to the step budget."""
    for r in range(6):
        g.rec.segment(f"sample time {r}", g.inner(0.4), g.uinner(0.05), g.dt_real,
                      [g.inner(0.4) for _ in range(min(10, g.real_steps))])
    r = 0
    while g.rec.steps < VECTOR_MIN_STEPS + 200:
        g.rec.segment(f"random {r}", g.inner(0.8), g.uinner(0.2), g.dt_fast,
                      [g.inner(0.8) for _ in range(20)])
        r += 1


def vectors_json(vec: dict) -> bytes:
    """Canonical bytes: sorted keys, one step per line (diffable), trailing newline."""
    def dump(obj) -> str:
        return json.dumps(obj, sort_keys=True, separators=(", ", ": "), allow_nan=False)

    head = {k: v for k, v in vec.items() if k != "segments"}
    lines = ["{"]
    for key in sorted(head):
        lines.append(f" {json.dumps(key)}: {dump(head[key])},")
    lines.append(' "segments": [')
    for si, seg in enumerate(vec["segments"]):
        lines.append("  {")
        for key in sorted(k for k in seg if k != "steps"):
            lines.append(f"   {json.dumps(key)}: {dump(seg[key])},")
        lines.append('   "steps": [')
        steps = seg["steps"]
        for k, st in enumerate(steps):
            lines.append("    " + dump(st) + ("," if k + 1 < len(steps) else ""))
        lines.append("   ]")
        lines.append("  }" + ("," if si + 1 < len(vec["segments"]) else ""))
    lines.append(" ]")
    lines.append("}")
    return ("\n".join(lines) + "\n").encode("ascii")


def load_vectors(path: Path) -> dict:
    """Read a ``vectors.json``; numbers stay as stored ("nan"/"inf" strings included)."""
    return json.loads(Path(path).read_text(encoding="ascii"))


def decode(values) -> list[float]:
    """A stored list of numbers (with "nan"/"inf"/"-inf") as floats."""
    return [_dec(v) for v in values]


# ----------------------------------------------------------------------------- contexts

def _preamble(template: str, sha: str, precision: str | None) -> list[str]:
    lines = [f"Generated by ismpc-gen from design.json (sha256 {sha})",
             f"with the template {template}. Do not edit: re-render instead."]
    if precision is not None:
        lines.append(f"Precision: {precision}.")
    return lines


def _rows(p: Printer, mat) -> list[list[str]]:
    return [[p.lit(v) for v in row] for row in np.atleast_2d(mat)]


def _with_unit(design: Design, name: str) -> str:
    unit = design.unit(name)
    return f"{name} [{unit}]" if unit else name


def _constants_context(design: Design, c: reference.Constants, p: Printer) -> dict:
    """What every backend prints: dimensions, names and every constant as a literal."""
    L = c.slab_count
    return {
        "prefix": symbol_prefix(design.name),
        "name": design.name,
        "n": c.n, "m": c.m, "N": c.N, "slab_count": L,
        "sample_time": p.lit(c.sample_time),
        "states": list(design.states), "inputs": list(design.inputs),
        "variables": list(design.states) + list(design.inputs),
        # names with their [units] entry, for comments: "x1 [rad]"
        "state_labels": [_with_unit(design, v) for v in design.states],
        "input_labels": [_with_unit(design, v) for v in design.inputs],
        "theta": [p.lit(v) for v in c.theta],
        "breakpoints": [p.lit(v) for v in c.breakpoints],
        # a partition into cells: theta's slab count and, per added direction, its
        # coordinate, interval count and breakpoints (empty for the paper's slabs)
        "theta_slabs": len(c.breakpoints) - 1,
        # "17 slabs of theta^T xbar" or "51 cells: 17 slabs of theta^T xbar times 3 along x2"
        "partition_words": f"{L} slabs of theta^T xbar" if not c.directions else (
            f"{L} cells: {len(c.breakpoints) - 1} slabs of theta^T xbar times " + " times ".join(
                f"{len(b) - 1} along {(list(design.states) + list(design.inputs))[j]}"
                for j, b in c.directions)),
        "directions": [{"index": int(j), "name": (list(design.states) + list(design.inputs))[j],
                        "count": len(b) - 1, "breakpoints": [p.lit(v) for v in b]}
                       for j, b in c.directions],
        "lower": [p.lit(v) for v in c.lower],
        "upper": [p.lit(v) for v in c.upper],
        "S": _rows(p, c.S),
        "Su_inv": _rows(p, c.Su_inv),
        "delta": p.lit(c.delta),
        "K": [_rows(p, c.K[i]) for i in range(L)],
        "D": [[p.lit(v) for v in c.D[i]] for i in range(L)],
        "M": [_rows(p, c.M[i]) for i in range(L)],
        "c": [[p.lit(v) for v in c.c[i]] for i in range(L)],
        "gain0": [p.lit(c.gamma + c.alpha[i]) for i in range(L)],
        "upsilon": [p.lit(v) for v in c.upsilon_coeff],
        "flags": [(name, bit) for name, bit in reference.FLAG_NAMES],
        "verdict": _verdict(design),
        "verdict_line": _verdict_line(design),
        "coverage": coverage_lines(design),
        "certified_set": c.has_certified_set,
        "P": _rows(p, c.P) if c.has_certified_set else [],
        "level": p.lit(c.level) if c.has_certified_set else None,
        # per variable: where the certified set meets its axis (the others 0), and the set's
        # extent along it (the others free: every state of the set has |xbar_k| <= it)
        "axis_intercepts": [] if c.axis_intercepts is None else
        [(v, p.lit(w)) for v, w in zip(list(design.states) + list(design.inputs),
                                        c.axis_intercepts)],
        "extent": [] if c.extent is None else
        [(v, p.lit(w)) for v, w in zip(list(design.states) + list(design.inputs), c.extent)],
        "margin_invalid": p.lit(reference.MARGIN_INVALID),
        **_equilibrium_context(design, c, p),
    }


def _equilibrium_context(design: Design, c: reference.Constants, p: Printer) -> dict:
    """A design written in physical coordinates: the equilibrium per state and input (name,
    literal, unit) and the one paragraph every backend prints about the coordinates."""
    if not c.has_equilibrium:
        return {"equilibrium": False}
    n = c.n
    eq = [(v, p.lit(float(w)), design.unit(v)) for v, w in
          zip(list(design.states) + list(design.inputs), c.xbar_eq)]
    return {"equilibrium": True, "x_eq": eq[:n], "u_eq": eq[n:],
            "equilibrium_lines": equilibrium_text(design)}


def equilibrium_text(design: Design, width: int = 88) -> list[str]:
    """The coordinates paragraph of a design with an equilibrium (comment lines)."""
    import textwrap

    def at(v, w):
        unit = design.unit(v)
        return f"{v} = {w:.9g}" + (f" {unit}" if unit else "")

    pts = ", ".join(at(v, w) for v, w in design.equilibrium)
    text = (f"Physical coordinates: the spec names its operating point in [equilibrium] "
            f"({pts}). The step takes the measured state x and returns the input u to apply, "
            "both physical; inside, it subtracts X_EQ from x (and U_EQ from u0) and adds U_EQ "
            "to the input it integrates, so the state (xbar0, u, the integral) holds "
            "deviations from the equilibrium. The box X x U, the breakpoints, the certified set "
            "and every bound below are in those deviations.")
    return textwrap.wrap(text, width, break_on_hyphens=False)


def _verdict_line(design: Design) -> str:
    """The one verdict line (the value and which loop it covers) for the header comment and the
    Python docstring."""
    from . import verdict

    return verdict.headline(design.data, _verdict(design))


def _verdict(design: Design) -> str:
    """The verdict design.json records (older records: derived from the eps mode)."""
    from . import verdict

    cert = design.certificate
    v = None if cert is None or cert.verdict is None else cert.verdict.value
    if v:
        return v
    if cert is None:
        return verdict.NOT_CERTIFIED      # an uncertified record (e.g. a test fixture)
    return verdict.at_design(str(design.bounds.mode)).value


def coverage_lines(design: Design) -> list[str]:
    """What the certificate covers, as the comment lines of the generated files' preamble.

    Parameters
    ----------
    design : Design
        The record rendered.

    Returns
    -------
    list of str
        Which eps (proved, sampled or explicit), which loop (the ideal sliding motion and the
        implemented one), which box and which region of initial states, wrapped at 88
        characters.
    """
    import textwrap

    from . import options as opt

    cert = design.certificate
    mode = str(design.bounds.mode)
    if cert is None:
        return ["This record carries no certificate: nothing is certified."]
    eps = {opt.CERTIFIED: "eps proved by interval arithmetic (true bounds of the PALM error)",
           opt.EXPLICIT: "the spec's explicit eps (NOT proved bounds of the plant's error)",
           opt.SAMPLED: "sampled eps (the paper's vertex sampling; NOT bounds)"}.get(mode, mode)
    form = opt.PAPER_FORM if cert.form is None else cert.form
    inv = cert.invariant_set
    names = list(design.states) + list(design.inputs)
    text = f"Eps: {eps}. Loop: the ideal sliding motion (s = 0, eq. eqslm) of Theorem 2 " \
           f"(form {form})."
    from .spec_text import scaled_region

    scaled = scaled_region(design.data)
    if scaled is not None:
        text += (f" Box: X x U below is the spec's box scaled by {scaled[0]:g} about the "
                 f"origin ({scaled[1]}), NOT the spec's own box.")
    if inv is not None:
        ai, ex = reference.set_widths(inv)
        bound = ", ".join(f"|{v}| <= {a:.4g}" for v, a in zip(names, ex))
        axes = ", ".join(f"{v} {a:.4g}" for v, a in zip(names, ai))
        text += (" Region: starts with xbar^T P xbar <= level inside X x U; every such state "
                 f"has {bound} (the set's extent, attained); it meets each axis (the other "
                 f"variables 0) at {axes}.")
    text += " " + implemented_text(design)
    return textwrap.wrap(text, 88, break_on_hyphens=False)   # "single-precision" stays whole


def implemented_text(design: Design) -> str:
    """One sentence on the loop the generated code closes (``certificate.implemented``)."""
    imp = None if design.certificate is None else design.certificate.implemented
    if imp is None:
        return ("The implemented loop (smoothed sign, steps at SAMPLE_TIME, zero-order hold, "
                "rounding) is not covered.")
    dt = design.sample_time
    unit = getattr(design, "time", "s")          # the spec's time unit ([units] time)
    top = imp.max_sample_time or 0.0
    cont = imp.continuous
    if imp.holds and imp.sampled is not None:
        form = ("xbar^T P_d xbar (P_d: design.json certificate.sampled_lyapunov.P)"
                if imp.lyapunov == "sampled" else "xbar^T P xbar")
        head = (f"Implemented loop (smoothed sign, held input loop, zero-order hold): certified at "
                f"SAMPLE_TIME = {dt:g} {unit} for {form} <= {imp.sampled.level:.6g}")
    else:
        head = (f"Implemented loop (smoothed sign, held input loop, zero-order hold): NOT "
                f"certified at SAMPLE_TIME = {dt:g} {unit}")
        if top > 0:
            head += f" (only for sample times <= {top:.3g} {unit})"
        elif cont is not None and cont.holds:
            head += " (only in the continuous-time limit)"
    from .implemented import rounding_text

    return head + "; " + rounding_text(design.data["certificate"]["implemented"],
                                       cells=bool(design.directions)) + "."


# ----------------------------------------------------------------------------- render

def _render(env: jinja2.Environment, template: str, ctx: dict) -> bytes:
    text = env.get_template(template).render(**ctx)
    return text.encode("ascii")


def render(design: Design, *, precision: str = "double") -> dict[str, bytes]:
    """Every generated file of a design, as relative path -> bytes.

    Parameters
    ----------
    design : Design
    precision : {"double", "single"}
        The C scalar type (``double`` or ``float`` with ``sqrtf``...). The Python module always
        computes in double; ``vectors/vectors.json`` is the same for both.

    Returns
    -------
    dict[str, bytes]
        ``design.json``, ``vectors/vectors.json`` and the files of every registered backend
        (:mod:`ismpc_gen.backends.registry`): ``c/<name>_ismpc.h``, ``c/<name>_ismpc.c``,
        ``c/<name>_ismpc_test.c``, ``c/CMakeLists.txt``, ``vectors/<name>_ismpc_vectors.h``,
        ``python/<name>_ismpc.py``; sorted by path.
    """
    _check_renderable(design, precision)
    design_bytes = design.to_json()
    sha = hashlib.sha256(design_bytes).hexdigest()
    c = reference.constants(design)
    env = _environment()
    vec = vectors(design)
    job = RenderJob(design, c, precision, vec, dict(TOLERANCE))
    files: dict[str, bytes] = {"design.json": design_bytes,
                               "vectors/vectors.json": vectors_json(vec)}
    for backend in registry.backends():
        files.update(_render_backend(env, backend, job, sha))
    return dict(sorted(files.items()))


def _check_renderable(design: Design, precision: str) -> None:
    """Raise :class:`InputError` for an unknown precision or a name that cannot prefix C."""
    if precision not in PRECISIONS:
        raise InputError(f"precision {precision!r} is not one of {', '.join(PRECISIONS)}",
                         field="--precision")
    if not re.fullmatch(r"[A-Za-z_][A-Za-z0-9_]*", design.name):
        raise InputError(f"system.name {design.name!r} is not an ASCII C identifier, so it "
                         "cannot prefix the generated symbols", field="design.json",
                         hint="Consider renaming the spec's [system] name to letters, digits "
                         "and underscores")


def _render_backend(env: jinja2.Environment, backend: Backend, job: RenderJob,
                    sha: str) -> dict[str, bytes]:
    """The files of one backend: each template with its context and preamble."""
    common = _constants_context(job.design, job.constants, backend.printer(job.precision))
    contexts = backend.contexts(job, common)
    out: dict[str, bytes] = {}
    for f in backend.files:
        template = f"{backend.template_folder}/{f.template}"
        prec = job.precision if f.states_precision else None
        ctx = {**contexts[f.context], "preamble": _preamble(template, sha, prec)}
        out[f.path(job.design.name)] = _render(env, template, ctx)
    return out


def rendered_precision(directory: Path, name: str) -> str:
    """The precision a rendered directory was made with, as its files state it (the C
    header's preamble; :func:`ismpc_gen.backends.registry.rendered_precision`)."""
    return registry.rendered_precision(directory, name)


def check(directory: Path) -> list[str]:
    """Re-render ``directory/design.json`` and diff against the files in ``directory``.

    Returns one unified-diff text chunk per differing, missing or extra rendered file (an empty
    list when everything is up to date). Files the renderer does not produce (report.md,
    plots/, summary.json...) are ignored; "extra" means a file in ``c/``, ``python/`` or
    ``vectors/`` that a rendering would not contain. The precision is the one the committed
    header says.
    """
    directory = Path(directory)
    d = design_mod.load(directory / "design.json")
    want = render(d, precision=rendered_precision(directory, d.name))
    chunks: list[str] = []
    owned_dirs = sorted({rel.split("/", 1)[0] for rel in want if "/" in rel})
    present = set()
    for sub in owned_dirs:
        root = directory / sub
        if root.is_dir():
            present |= {p.relative_to(directory).as_posix() for p in root.rglob("*")
                        if p.is_file() and "__pycache__" not in p.parts}
    for rel in sorted(set(want) | present):
        path = directory / rel
        if rel not in want:
            chunks.append(f"--- {rel}\n+++ /dev/null\n@@ extra file: not rendered from "
                          f"design.json @@\n")
            continue
        new = want[rel].decode("ascii").splitlines(keepends=True)
        if not path.is_file():
            chunks.append("".join(difflib.unified_diff([], new, "/dev/null", rel)))
            continue
        old_bytes = path.read_bytes()
        if old_bytes == want[rel]:
            continue
        old = old_bytes.decode("utf-8", errors="replace").splitlines(keepends=True)
        diff = "".join(difflib.unified_diff(old, new, f"{rel} (committed)",
                                            f"{rel} (rendered)"))
        chunks.append(diff or f"--- {rel}\n+++ {rel}\n@@ bytes differ (line endings) @@\n")
    return chunks
