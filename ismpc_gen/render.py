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
import importlib.resources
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
from .design import Design
from .errors import InputError

PRECISIONS = ("double", "single")
VECTOR_SCHEMA = "ismpc-gen/vectors/1"
TOLERANCE = {"double": 1e-12, "single": 1e-4}
"""Relative tolerance of the vector replay: ``|got - want| <= tol * max(|want|, 1)``."""
VECTOR_MIN_STEPS = 1000


# ----------------------------------------------------------------------------- templates

def _template_dir() -> Path:
    """Installed wheel: ``ismpc_gen/templates``; source checkout: ``<repo>/templates``."""
    try:
        packaged = importlib.resources.files("ismpc_gen") / "templates"
        if packaged.is_dir():
            return Path(str(packaged))
    except (ModuleNotFoundError, TypeError):  # pragma: no cover - odd loaders
        pass
    return Path(__file__).resolve().parent.parent / "templates"


TEMPLATE_DIR: Path = _template_dir()


def _environment() -> jinja2.Environment:
    return jinja2.Environment(
        loader=jinja2.FileSystemLoader(str(TEMPLATE_DIR)),
        undefined=jinja2.StrictUndefined,
        trim_blocks=True,
        lstrip_blocks=True,
        keep_trailing_newline=True,
        autoescape=False,
    )


# ----------------------------------------------------------------------------- literals

def double_literal(value: float) -> str:
    """A C/Python double literal with 17 significant digits that parses back to ``value``.

    Always carries a decimal point or an exponent, so C reads it as a double.
    """
    v = float(value)
    if not math.isfinite(v):
        raise InputError(f"cannot print the non-finite constant {v!r} as a literal",
                         field="design.json")
    text = f"{v:.17g}"
    if not any(ch in text for ch in ".eE"):
        text += ".0"
    return text


def float_literal(value: float) -> str:
    """A C float literal (``f`` suffix, 9 significant digits) of ``numpy.float32(value)``."""
    v = float(value)
    f = np.float32(v) if math.isfinite(v) and abs(v) <= float(np.finfo(np.float32).max) \
        else np.float32(np.inf)
    if not math.isfinite(float(f)):
        raise InputError(f"the constant {v!r} does not fit in single precision",
                         field="design.json",
                         hint="Consider --precision double")
    text = f"{float(f):.9g}"
    if not any(ch in text for ch in ".eE"):
        text += ".0"
    return text + "f"


@dataclass(frozen=True)
class CPrinter:
    """Literals and math functions of one C precision."""

    precision: str

    @property
    def real(self) -> str:
        return "double" if self.precision == "double" else "float"

    @property
    def suffix(self) -> str:
        return "" if self.precision == "double" else "f"

    def lit(self, value: float) -> str:
        return double_literal(value) if self.precision == "double" else float_literal(value)

    def vec_lit(self, value: float, nan: str, inf: str) -> str:
        """Like :meth:`lit`, but NaN/Inf become the given macro names (vectors only)."""
        v = float(value)
        if math.isnan(v):
            return nan
        if math.isinf(v):
            return inf if v > 0 else f"(-{inf})"
        return self.lit(v)


# ----------------------------------------------------------------------------- vectors

def _enc(v: float):
    """JSON form of one number: finite as is, non-finite as the strings "nan", "inf", "-inf"."""
    v = float(v)
    if math.isnan(v):
        return "nan"
    if math.isinf(v):
        return "inf" if v > 0 else "-inf"
    return 0.0 if v == 0.0 else v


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
        ctl = reference.Controller(self.c, x0, u0)
        seg = {"label": label, "precisions": list(precisions),
               "x0": [_enc(v) for v in np.ravel(x0)],
               "u0": [_enc(v) for v in np.ravel(u0)], "init_status": ctl.status, "steps": []}
        for k, x in enumerate(xs):
            x = x(ctl) if callable(x) else x
            step_dt = dt if dts is None else dts[k]
            s = ctl.surface(x)
            u = ctl.step(x, step_dt)
            seg["steps"].append({"x": [_enc(v) for v in x], "dt": _enc(step_dt),
                                 "u": [_enc(v) for v in u], "s": [_enc(v) for v in s],
                                 "status": ctl.status, "region": ctl.region})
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
    c = reference.constants(design)
    rng = np.random.default_rng(20240611)
    lo, hi = np.array(c.lower), np.array(c.upper)
    n, m = c.n, c.m
    xlo, xhi, ulo, uhi = lo[:n], hi[:n], lo[n:], hi[n:]
    dt_fast = min(float(c.sample_time), _round_down(0.2 / max(_stiffness(c), 1e-300)))
    dt_real = float(c.sample_time)
    # at the real sample time a stiff loop may amplify rounding by up to (1 + dt rate) a step:
    # keep those segments short enough that single precision stays comparable (<= 1e3 growth)
    growth = math.log1p(dt_real * _stiffness(c))
    real_steps = int(max(3, min(30, math.floor(math.log(1e3) / growth)))) if growth > 0 else 30
    bps = np.array(c.breakpoints)
    rec = _Recorder(c, [])
    mid_x = (xlo + xhi) / 2
    gap = 1e-4 * float(bps[-1] - bps[0])

    def away(sigma):
        """Keep a sweep point 1e-4 of the range off every breakpoint, so that the slab does not
        depend on rounding (the breakpoint segments test the boundaries exactly)."""
        for bp in bps:
            if abs(sigma - bp) < gap:
                return float(bp + (gap if sigma >= bp else -gap))
        return float(sigma)

    def inner(frac=0.5):
        return mid_x + frac * (rng.random(n) - 0.5) * (xhi - xlo)

    def uinner(frac=0.3):
        return (ulo + uhi) / 2 + frac * (rng.random(m) - 0.5) * (uhi - ulo)

    # 1. every slab: random points with sigma inside the slab
    for i in range(c.slab_count):
        a, b = bps[i], bps[i + 1]
        x0 = _x_at_sigma(c, inner(0.3), np.zeros(m), float((a + b) / 2))
        sig = a + (b - a) * (0.05 + 0.9 * rng.random(24))
        bases = [inner(0.3) for _ in range(24)]
        xs = [(lambda ctl, bb=bb, ss=ss: _x_at_sigma(c, bb, ctl.u, float(ss)))
              for bb, ss in zip(bases, sig)]
        rec.segment(f"slab {i}", x0, uinner(0.1), dt_fast, xs)

    # 2. sweeps across all breakpoints, both directions, and a slow one at the sample time
    for label, dt, frm, to, count in (("sweep up", dt_fast, bps[0], bps[-1], 40),
                                      ("sweep down", dt_fast, bps[-1], bps[0], 40),
                                      ("sweep up, sample time", dt_real, bps[0], bps[-1],
                                       real_steps)):
        base = inner(0.2)
        sig = [away(v) for v in np.linspace(frm, to, count)]
        xs = [(lambda ctl, ss=ss, bb=base: _x_at_sigma(c, bb, ctl.u, float(ss))) for ss in sig]
        rec.segment(label, _x_at_sigma(c, base, np.zeros(m), float(sig[0])), np.zeros(m), dt, xs)

    # 3. on and around every breakpoint (including the outer ones)
    for k, bp in enumerate(bps):
        d = 1e-6 * max(1.0, abs(float(bp)))
        base = inner(0.2)
        xs = [(lambda ctl, ss=ss, bb=base: _x_at_sigma(c, bb, ctl.u, float(ss)))
              for ss in (bp - d, bp, bp + d, bp, bp - 10 * d, bp + 10 * d)]
        rec.segment(f"breakpoint {k}", _x_at_sigma(c, base, np.zeros(m), float(bp)),
                    np.zeros(m), dt_fast, xs)

    # 4. outside the box on every side of every state, and huge values
    for j in range(n):
        for side, edge in (("below", xlo[j]), ("above", xhi[j])):
            width = xhi[j] - xlo[j]
            xs = []
            for f in (0.0, 0.01, 0.2, 1.0, 0.01, 0.0, -0.01):
                x = inner(0.2)
                x[j] = edge - f * width if side == "below" else edge + f * width
                xs.append(x)
            rec.segment(f"x{j} {side} the box", inner(0.2), np.zeros(m), dt_fast, xs)
    for j in range(m):
        for sign in (-1.0, 1.0):
            u0 = uinner(0.0)
            u0[j] = (uhi[j] if sign > 0 else ulo[j]) + sign * 0.05 * (uhi[j] - ulo[j])
            rec.segment(f"u{j} {'above' if sign > 0 else 'below'} the box", inner(0.2), u0,
                        dt_fast, [inner(0.2) for _ in range(6)])
    # huge values cancel catastrophically in s = S (xb - xb0) - I; in float that is far above
    # any relative tolerance, so these run in double only (out-of-box states are tested above)
    for label, mags in (("huge values", (1e6, -1e8, 1e10)),
                        ("overflow", (1e30, 1e150, -1e200, 1e300, 1.7e308))):
        huge = []
        for mag in mags:
            for j in range(n):
                x = inner(0.2)
                x[j] = mag
                huge += [x, inner(0.2)]
        rec.segment(label, inner(0.2), np.zeros(m), dt_fast, huge, precisions=("double",))

    # 5. non-finite inputs and bad dt, interleaved with good steps (the state must be kept)
    bad = []
    for j in range(n):
        for v in (math.nan, math.inf, -math.inf):
            x = inner(0.2)
            x[j] = v
            bad += [inner(0.2), x]
    rec.segment("non-finite x", inner(0.2), np.zeros(m), dt_fast, bad + [inner(0.2)])
    dts = [dt_fast, 0.0, dt_fast, -dt_fast, dt_fast, math.nan, dt_fast, math.inf, dt_fast]
    rec.segment("bad dt", inner(0.2), np.zeros(m), dt_fast,
                [inner(0.2) for _ in dts], dts)
    nan_x0 = inner(0.2)
    nan_x0[0] = math.nan
    rec.segment("non-finite init", nan_x0, np.zeros(m), dt_fast, [inner(0.2) for _ in range(5)])
    out_x0 = inner(0.2)
    out_x0[0] = xhi[0] + 0.1 * (xhi[0] - xlo[0])
    rec.segment("init outside the box", out_x0, np.zeros(m), dt_fast,
                [inner(0.2) for _ in range(5)])

    # 6. short runs at the sample time, then random segments up to the step budget
    for r in range(6):
        rec.segment(f"sample time {r}", inner(0.4), uinner(0.05), dt_real,
                    [inner(0.4) for _ in range(min(10, real_steps))])
    r = 0
    while rec.steps < VECTOR_MIN_STEPS + 200:
        rec.segment(f"random {r}", inner(0.8), uinner(0.2), dt_fast,
                    [inner(0.8) for _ in range(20)])
        r += 1
    return {
        "schema": VECTOR_SCHEMA,
        "name": c.name,
        "design_sha256": design.sha256,
        "n": n, "m": m,
        "tolerance": dict(TOLERANCE),
        "dt_fast": dt_fast,
        "flags": {name: bit for name, bit in reference.FLAG_NAMES},
        "segments": rec.segments,
    }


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


def _rows(p: CPrinter, mat) -> list[list[str]]:
    return [[p.lit(v) for v in row] for row in np.atleast_2d(mat)]


def _constants_context(design: Design, c: reference.Constants, p: CPrinter) -> dict:
    """What both backends print: dimensions, names and every constant as a literal."""
    L = c.slab_count
    return {
        "prefix": f"{design.name}_ismpc",
        "name": design.name,
        "n": c.n, "m": c.m, "N": c.N, "slab_count": L,
        "sample_time": p.lit(c.sample_time),
        "states": list(design.states), "inputs": list(design.inputs),
        "variables": list(design.states) + list(design.inputs),
        "theta": [p.lit(v) for v in c.theta],
        "breakpoints": [p.lit(v) for v in c.breakpoints],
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
        "coverage": _coverage(design),
    }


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


def _coverage(design: Design) -> list[str]:
    """What the certificate covers, as comment lines (which eps, which loop, which region)."""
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
           f"(form {form}); the smoothed sign, the sampling at SAMPLE_TIME and rounding are " \
           "not covered by the proof."
    if inv is not None and inv.max_abs is not None:
        hw = ", ".join(f"|{v}| <= {a:.4g}" for v, a in zip(names, inv.max_abs))
        text += (" Region: starts with xbar^T P xbar <= level inside X x U; certified "
                 f"half-widths along each axis: {hw}.")
    return textwrap.wrap(text, 88)


def _c_context(design: Design, c: reference.Constants, precision: str) -> dict:
    p = CPrinter(precision)
    ctx = _constants_context(design, c, p)
    ctx.update({
        "PREFIX": ctx["prefix"].upper(),
        "real": p.real,
        "precision": precision,
        "sqrt": "sqrt" + p.suffix,
        "fabs": "fabs" + p.suffix,
        "zero": p.lit(0.0),
        "one": p.lit(1.0),
        "origin_slab": c.origin_slab,
        "tolerance": p.lit(TOLERANCE[precision]),
    })
    return ctx


def _py_context(design: Design, c: reference.Constants) -> dict:
    # Python floats print like C doubles: 17 significant digits
    return _constants_context(design, c, CPrinter("double"))


def _vec_context(vec: dict, p: CPrinter, prefix: str) -> dict:
    P = prefix.upper()
    nan, inf = f"{P}_VEC_NAN", f"{P}_VEC_INF"

    def lits(values):
        return [p.vec_lit(_dec(v), nan, inf) for v in values]

    segs, steps = [], []
    for seg in vec["segments"]:
        if p.precision not in seg["precisions"]:
            continue
        segs.append({"label": seg["label"], "x0": lits(seg["x0"]), "u0": lits(seg["u0"]),
                     "init_status": seg["init_status"], "start": len(steps),
                     "count": len(seg["steps"])})
        for st in seg["steps"]:
            steps.append({"x": lits(st["x"]), "dt": lits([st["dt"]])[0], "u": lits(st["u"]),
                          "s": lits(st["s"]), "status": st["status"], "region": st["region"]})
    return {"segments": segs, "steps": steps, "vec_nan": nan, "vec_inf": inf}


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
        ``design.json``, ``c/<name>_ismpc.h``, ``c/<name>_ismpc.c``, ``c/<name>_ismpc_test.c``,
        ``c/CMakeLists.txt``, ``python/<name>_ismpc.py``, ``vectors/vectors.json`` and
        ``vectors/<name>_ismpc_vectors.h``; sorted by path.
    """
    if precision not in PRECISIONS:
        raise InputError(f"precision {precision!r} is not one of {', '.join(PRECISIONS)}",
                         field="--precision")
    if not re.fullmatch(r"[A-Za-z_][A-Za-z0-9_]*", design.name):
        raise InputError(f"system.name {design.name!r} is not an ASCII C identifier, so it "
                         "cannot prefix the generated symbols", field="design.json",
                         hint="Consider renaming the spec's [system] name to letters, digits "
                         "and underscores")
    design_bytes = design.to_json()
    sha = hashlib.sha256(design_bytes).hexdigest()
    c = reference.constants(design)
    env = _environment()
    prefix = f"{design.name}_ismpc"
    cctx = _c_context(design, c, precision)
    vec = vectors(design)
    files: dict[str, bytes] = {"design.json": design_bytes,
                               "vectors/vectors.json": vectors_json(vec)}
    for template, out, ctx in (
        ("c/ismpc.h.j2", f"c/{prefix}.h", cctx),
        ("c/ismpc.c.j2", f"c/{prefix}.c", cctx),
        ("c/ismpc_test.c.j2", f"c/{prefix}_test.c", cctx),
        ("c/CMakeLists.txt.j2", "c/CMakeLists.txt", cctx),
        ("c/vectors.h.j2", f"vectors/{prefix}_vectors.h",
         {**cctx, **_vec_context(vec, CPrinter(precision), prefix)}),
        ("python/ismpc.py.j2", f"python/{prefix}.py", _py_context(design, c)),
    ):
        prec = None if template.startswith("python/") else precision
        if template.endswith("CMakeLists.txt.j2"):
            prec = None
        ctx = {**ctx, "preamble": _preamble(template, sha, prec)}
        files[out] = _render(env, template, ctx)
    return dict(sorted(files.items()))


def rendered_precision(directory: Path, name: str) -> str:
    """The precision a rendered directory was made with (read from its header's preamble)."""
    header = Path(directory) / "c" / f"{name}_ismpc.h"
    try:
        text = header.read_text(encoding="ascii", errors="replace")
    except OSError:
        return "double"
    return "single" if "Precision: single." in text else "double"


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
