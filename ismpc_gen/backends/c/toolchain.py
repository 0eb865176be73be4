"""The C toolchain of the checks: the compiler flag sets, the renderings a check builds
(:class:`Rendering`, :func:`open_rendering`, :func:`loosened`), what the generated header
declares (flags, names, precision) and the ``nm``, ``size`` and stack-usage readers; the MISRA
table and its checker are :mod:`.misra`'s.

The C backend's checks (:mod:`.host`, :mod:`.m4`) build on these; :mod:`ismpc_gen.verify`
runs the checks (and re-exports these names for its callers). A leaf of the backends: it
imports no stage (what needs one, rendering another precision and the rounding bound
``gamma_k``, comes in through :class:`~ismpc_gen.backends.base.RunOptions`).
"""

from __future__ import annotations

import re
import shutil
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from ...errors import InputError, ToolchainError
from .. import process
from ..base import symbol_prefix, template_root

#: Strict C flags every generated C file must compile under (issue 4, DEVELOPERS.md).
STRICT_C = ("-std=c99", "-pedantic", "-Wall", "-Wextra", "-Werror", "-Wconversion", "-Wshadow",
            "-Wmissing-prototypes", "-Wdouble-promotion")
#: Optimisation levels the library is compiled at (host, C).
OPT_LEVELS = ("-O0", "-O2", "-O3", "-Os")
#: The same set for C++ (``-Wmissing-prototypes`` is C-only in g++: ``-Wmissing-declarations``).
STRICT_CXX = ("-x", "c++", "-std=c++11", "-pedantic", "-Wall", "-Wextra", "-Werror",
              "-Wconversion", "-Wshadow", "-Wmissing-declarations", "-Wdouble-promotion")
#: Sanitizers for the fuzz run; ``float-cast-overflow`` is not part of gcc's ``undefined``.
SANITIZE = ("-fsanitize=address,undefined,float-cast-overflow", "-fno-sanitize-recover=all",
            "-fno-omit-frame-pointer", "-g", "-O1")
#: Cortex-M4F code generation (hard-float ABI, single-precision FPU).
M4_FLAGS = ("-mcpu=cortex-m4", "-mthumb", "-mfpu=fpv4-sp-d16", "-mfloat-abi=hard")
#: Flags of the fast-math library build (common in Cortex-M firmware): ``-ffinite-math-only``
#: lets compilers fold ``isfinite()`` away, so the generated code tests the bit pattern.
FASTMATH = ("-O2", "-ffast-math")
#: Unit roundoff of each precision (IEEE 754 binary64, binary32, round to nearest).
UNIT_ROUNDOFF = {"double": 2.0 ** -53, "single": 2.0 ** -24}
#: Roundings counted per chain: the fast-math library's and the reference's.
FASTMATH_ROUNDINGS = 2


def templates_dir() -> Path:
    """The ``templates/`` folder (:func:`ismpc_gen.backends.base.template_root`), checked to
    hold the verification harness."""
    root = template_root()
    if (root / "verify").is_dir():
        return root
    raise ToolchainError("cannot find the verification templates (templates/verify)",
                         hint="Consider reinstalling ismpc-gen")


@dataclass(frozen=True)
class StackUse:
    """Worst stack use of one entry point of the library (``-fstack-usage`` + call graph)."""

    function: str
    frame: int                 # bytes of the function's own frame
    worst: int                 # bytes along the deepest call chain inside the library
    chain: tuple[str, ...]     # that chain, entry first
    external: tuple[str, ...]  # callees outside the library (libm...), not in ``worst``
    bounded: bool              # every frame on the chain is static or bounded
    image_worst: int | None = None        # deepest chain in the linked image, libm included
    image_chain: tuple[str, ...] = ()     # (from the disassembly, see :func:`image_stack`)


@dataclass(frozen=True)
class Rendering:
    """Paths of one rendering of a design (``c/``, ``vectors/`` files) and its names."""

    root: Path
    name: str
    precision: str

    @property
    def prefix(self) -> str:
        return symbol_prefix(self.name)

    @property
    def macro(self) -> str:
        return self.prefix.upper()

    @property
    def header(self) -> Path:
        return self.root / "c" / f"{self.prefix}.h"

    @property
    def source(self) -> Path:
        return self.root / "c" / f"{self.prefix}.c"

    @property
    def test_program(self) -> Path:
        return self.root / "c" / f"{self.prefix}_test.c"

    @property
    def includes(self) -> tuple[str, ...]:
        return ("-I", str(self.root / "c"), "-I", str(self.root / "vectors"))

    def missing(self) -> list[str]:
        need = [self.header, self.source, self.test_program]
        return [str(p.relative_to(self.root)) for p in need if not p.is_file()]


def loosened(r: Rendering, root: Path, tolerance: float | None = None, *,
             rounding: float | None = None) -> Rendering:
    """Copy ``r``'s ``c/`` and ``vectors/`` into ``root`` with the vectors' relative tolerance
    (``<PREFIX>_VEC_TOLERANCE``) set to ``tolerance`` and/or the coefficient of their rounding
    scales (``<PREFIX>_VEC_ROUNDING``) set to ``rounding`` (:func:`fastmath_rounding`); for
    replays that may differ from the reference in the last bits (fast-math). Everything else
    is byte for byte the same; ``root == r.root`` edits the header in place."""
    if Path(root).resolve() != Path(r.root).resolve():
        for sub in ("c", "vectors"):
            if (root / sub).exists():
                shutil.rmtree(root / sub)
            shutil.copytree(r.root / sub, root / sub)
    vec = root / "vectors" / f"{r.prefix}_vectors.h"
    text = vec.read_text(encoding="utf-8")
    for macro, value in (("VEC_TOLERANCE", tolerance), ("VEC_ROUNDING", rounding)):
        if value is None:
            continue
        lit = repr(float(value)) + ("f" if r.precision == "single" else "")
        text, count = re.subn(rf"^(#define {re.escape(r.macro)}_{macro} )\S+",
                              lambda m, lit=lit: m[1] + lit, text, count=1, flags=re.M)
        if count != 1:
            raise InputError(f"{vec.name} defines no {r.macro}_{macro}", field="verify",
                             hint="Consider re-rendering the design with `ismpc-gen render`")
    vec.write_text(text, encoding="utf-8")
    return Rendering(root, r.name, r.precision)


def open_rendering(root: Path, name: str, precision: str | None = None) -> Rendering:
    """The C rendering of the design ``name`` in ``root``, checked to be one.

    Parameters
    ----------
    root : Path
        A rendered directory (``c/``, ``vectors/``, ``design.json``).
    name : str
        The design's name (the files are ``c/<name>_ismpc.*``).
    precision : str, optional
        The precision it was rendered in; None: read from its header
        (:func:`header_precision`).

    Returns
    -------
    Rendering

    Raises
    ------
    InputError
        A file of the library or its test program is missing.
    """
    r = Rendering(root, name, precision or "double")
    missing = r.missing()
    if missing:
        raise InputError(f"{root} is not a rendered design: missing {', '.join(missing)}",
                         field="verify",
                         hint=f"Consider `ismpc-gen render {root / 'design.json'} "
                              f"-o {root}`")
    return r if precision is not None else Rendering(root, name, header_precision(r))


def render_other(options: Any, design: Any, root: Path, precision: str) -> Rendering:
    """Render ``design`` in ``precision`` into ``root`` through the runner's
    ``options.render_into`` (:class:`~ismpc_gen.backends.base.RunOptions`) and open it."""
    return open_rendering(options.render_into(design, root, precision), design.name, precision)


def fastmath_rounding(precision: str, n: int, m: int,
                      gamma: Callable[[int, int, float], float]) -> float:
    """The coefficient of the vectors' rounding scale in a fast-math replay.

    Parameters
    ----------
    precision : {"double", "single"}
        The rendering's precision (its unit roundoff, :data:`UNIT_ROUNDOFF`).
    n, m : int
        States and inputs of the design.
    gamma : callable
        ``gamma(n, m, unit_roundoff) -> gamma_k``, the bound of a chain of roundings
        (:func:`ismpc_gen.reference.rounding_gamma`, lent by the runner).

    Returns
    -------
    float
        ``FASTMATH_ROUNDINGS * gamma_k`` (see :mod:`ismpc_gen.verify`).
    """
    return FASTMATH_ROUNDINGS * gamma(n, m, UNIT_ROUNDOFF[precision])


def header_precision(r: Rendering) -> str:
    """``"single"`` when the header's ``<prefix>_real`` is ``float``, else ``"double"``."""
    text = r.header.read_text(encoding="utf-8", errors="replace")
    m = re.search(rf"typedef\s+(float|double)\s+{re.escape(r.prefix)}_real\s*;", text)
    return "single" if m and m[1] == "float" else "double"


def header_flags(header: Path, macro: str) -> dict[str, int]:
    """Status flags declared in the generated header: ``{"NONFINITE": 2, ...}`` (``#define
    <MACRO>_<FLAG> <bit> /* status flag */``, or the enum of older renderings)."""
    text = header.read_text(encoding="utf-8", errors="replace")
    pat = re.compile(rf"\b{re.escape(macro)}_([A-Z_]+)\s*=\s*(\d+)")
    found = {k: int(v) for k, v in pat.findall(text)}
    pat = re.compile(rf"^#define\s+{re.escape(macro)}_([A-Z_]+)\s+(\d+)\s*/\*\s*status flag",
                     re.M)
    found.update({k: int(v) for k, v in pat.findall(text)})
    return found


def exported_symbols(obj: Path, nm: str = "nm") -> list[str]:
    """Global symbols an object file defines (``nm -g --defined-only``), sorted."""
    res = process.run([nm, "-g", "--defined-only", "-P", str(obj)], timeout=60)
    if res.returncode != 0:
        raise ToolchainError(f"nm failed on {obj.name}: {process.tail(res.stderr, 3)}",
                             field="verify")
    names = set()
    for line in res.stdout.splitlines():
        parts = line.split()
        if len(parts) >= 2 and not parts[0].endswith(":"):
            names.add(parts[0])
    return sorted(names)


_DEFINE = re.compile(r"^\s*#\s*define\s+(\w+)", re.M)
_TYPEDEF_SIMPLE = re.compile(r"\btypedef\s+[^;{}]*?\b(\w+)\s*;")
_TYPEDEF_BRACED = re.compile(r"\}\s*(\w+)\s*;")
_ENUM_BODY = re.compile(r"\benum\s*\w*\s*\{([^}]*)\}", re.S)
_COMMENTS = re.compile(r"/\*.*?\*/|//[^\n]*", re.S)


def header_names(header_text: str) -> list[str]:
    """Names a generated header puts in the caller's namespace: macros, typedef names, enum
    constants (comments stripped), sorted."""
    text = _COMMENTS.sub(" ", header_text)
    names = set(_DEFINE.findall(text))
    names |= set(_TYPEDEF_SIMPLE.findall(text)) | set(_TYPEDEF_BRACED.findall(text))
    for body in _ENUM_BODY.findall(text):
        for item in body.split(","):
            m = re.match(r"\s*(\w+)", item)
            if m:
                names.add(m[1])
    return sorted(names)


def foreign_symbols(symbols: Sequence[str], prefix: str) -> list[str]:
    """Symbols that do not carry ``prefix`` (the rule: every export is ``<name>_ismpc_*``)."""
    return [s for s in symbols if not s.startswith(prefix + "_")]


# ----------------------------------------------------------------------------- stack usage

_SU_LINE = re.compile(r"^(?P<loc>.*):(?P<func>[^:\s]+)\s+(?P<bytes>\d+)\s+(?P<kind>\S+)\s*$")
_CI_NODE = re.compile(r'node:\s*\{\s*title:\s*"(?P<name>[^"]+)"\s*label:\s*"(?P<label>[^"]*)"')
_CI_EDGE = re.compile(r'edge:\s*\{\s*sourcename:\s*"(?P<src>[^"]+)"\s*'
                      r'targetname:\s*"(?P<dst>[^"]+)"')


def parse_stack_usage(su_text: str) -> dict[str, tuple[int, str]]:
    """``.su`` file -> ``{function: (bytes, "static"|"dynamic"|"dynamic,bounded")}``."""
    out: dict[str, tuple[int, str]] = {}
    for line in su_text.splitlines():
        m = _SU_LINE.match(line.strip())
        if m:
            out[m["func"]] = (int(m["bytes"]), m["kind"])
    return out


def parse_call_graph(ci_text: str) -> dict[str, tuple[str, ...]]:
    """``-fcallgraph-info`` (VCG) -> ``{caller: sorted callees}`` (names as in ``.su``)."""
    def bare(title: str) -> str:
        return title.rsplit(":", 1)[-1]     # static functions are titled "file.c:name"

    edges: dict[str, set[str]] = {}
    for m in _CI_NODE.finditer(ci_text):
        edges.setdefault(bare(m["name"]), set())
    for m in _CI_EDGE.finditer(ci_text):
        edges.setdefault(bare(m["src"]), set()).add(bare(m["dst"]))
    return {k: tuple(sorted(v)) for k, v in sorted(edges.items())}


def worst_stack(frames: dict[str, tuple[int, str]], calls: dict[str, tuple[str, ...]],
                entries: Sequence[str]) -> tuple[StackUse, ...]:
    """Worst stack per entry point: the deepest frame sum along the call graph.

    Callees without a frame (outside the library, e.g. ``sqrtf``) are listed in ``external``;
    a recursive chain is reported with the cycle cut (and ``bounded=False``).
    """
    def walk(fn: str, seen: tuple[str, ...]) -> tuple[int, tuple[str, ...], set[str], bool]:
        size, kind = frames[fn]
        best, chain, ext, bounded = -1, (), set(), kind in ("static", "dynamic,bounded")
        for callee in calls.get(fn, ()):
            if callee in seen:
                bounded = False
                continue
            if callee not in frames:
                ext.add(callee)
                continue
            w, c, e, b = walk(callee, seen + (callee,))
            ext |= e
            bounded = bounded and b
            if w > best:
                best, chain = w, c
        return size + max(best, 0), (fn,) + chain, ext, bounded

    out = []
    for fn in sorted(entries):
        if fn not in frames:
            continue
        w, chain, ext, bounded = walk(fn, (fn,))
        out.append(StackUse(fn, frames[fn][0], w, chain, tuple(sorted(ext)), bounded))
    return tuple(out)


_FN_HEAD = re.compile(r"^([0-9a-f]+) <([^>]+)>:$")
_INSN = re.compile(r"^\s*[0-9a-f]+:\s+(\S+)\s*(.*)$")
#: A branch's symbolic target ``<name>`` or ``<name+0x12>``. objdump also "disassembles" the
#: constant tables linked into the image (the test vectors) as text, where a row of bytes can
#: read ``B .<.$&<..``: without the closing ``>`` it is no branch.
_TARGET = re.compile(r"<([^<>\s]+)>")
_REG_RANGE = re.compile(r"([rsd])(\d+)-[rsd]?(\d+)")


def _reg_bytes(reglist: str) -> int:
    """Bytes pushed by a register list such as ``{r4, r5, lr}`` or ``{d8-d9}``."""
    total = 0
    for item in reglist.strip("{} ").split(","):
        item = item.strip()
        if not item:
            continue
        m = _REG_RANGE.fullmatch(item)
        if m:
            count = int(m[3]) - int(m[2]) + 1
            total += count * (8 if m[1] == "d" else 4)
        else:
            total += 8 if item.startswith("d") else 4
    return total


def parse_disassembly(text: str) -> dict[str, tuple[int, tuple[str, ...], tuple[str, ...], bool]]:
    """``objdump -d`` of an Arm Thumb image -> per function ``(frame, calls, tail_calls,
    dynamic)``.

    ``frame`` sums the function's ``push``/``stmdb sp!``/``vpush`` register lists and
    ``sub sp, #N`` adjustments (every one, so a function with two prologue paths is
    over-estimated, never under-estimated); ``calls`` are ``bl``/``blx`` targets; ``tail_calls``
    are branches to another function's first instruction; ``dynamic`` flags an indirect call
    or a register-sized stack adjustment.
    """
    funcs: dict[str, list] = {}
    current = None
    for line in text.splitlines():
        head = _FN_HEAD.match(line.strip())
        if head:
            current = head[2]
            funcs[current] = [0, set(), set(), False]
            continue
        if current is None:
            continue
        ins = _INSN.match(line)
        if not ins:
            continue
        op, args = ins[1].lower(), ins[2].split("@")[0].strip()
        rec = funcs[current]
        if op in ("push", "push.w", "vpush") or (
                op.startswith(("stmdb", "stmfd", "vstmdb")) and args.startswith("sp!")):
            rec[0] += _reg_bytes(args[args.index("{"):] if "{" in args else "")
        elif op.startswith("sub") and re.match(r"^sp,\s*(sp,\s*)?#", args):
            rec[0] += int(re.search(r"#(\d+)", args)[1])
        elif op.startswith("sub") and re.match(r"^sp,\s*(sp,\s*)?r", args):
            rec[3] = True
        elif op.startswith("str") and re.search(r"\[sp, #-(\d+)\]!", args):
            rec[0] += int(re.search(r"\[sp, #-(\d+)\]!", args)[1])
        elif op in ("bl", "blx") and _TARGET.search(args):
            target = _TARGET.search(args)[1]
            if "+" not in target:
                rec[1].add(target)
        elif op in ("blx",) or (op == "bx" and args != "lr"):
            rec[3] = True
        elif op.split(".")[0] == "b" and _TARGET.search(args):
            target = _TARGET.search(args)[1]
            if "+" not in target and target != current:
                rec[2].add(target)
    return {k: (v[0], tuple(sorted(v[1])), tuple(sorted(v[2])), v[3])
            for k, v in sorted(funcs.items())}


def image_stack(funcs: dict[str, tuple[int, tuple[str, ...], tuple[str, ...], bool]],
                entry: str) -> tuple[int, tuple[str, ...], bool]:
    """Worst stack from ``entry`` through a linked image (see :func:`parse_disassembly`):
    ``(bytes, chain, bounded)``. A tail call reuses the caller's frame; recursion or an
    indirect call makes the figure unbounded (``bounded=False``, the cycle cut)."""
    memo: dict[str, tuple[int, tuple[str, ...], bool]] = {}

    def walk(fn: str, seen: frozenset[str]) -> tuple[int, tuple[str, ...], bool]:
        if fn in memo:
            return memo[fn]
        if fn not in funcs:
            return 0, (fn,), False
        frame, calls, tails, dynamic = funcs[fn]
        best, chain, bounded = frame, (fn,), not dynamic
        for callee, tail in [(c, False) for c in calls] + [(c, True) for c in tails]:
            if callee in seen:
                bounded = False
                continue
            w, c, b = walk(callee, seen | {callee})
            bounded = bounded and b
            total = w if tail else frame + w
            if total > best or (total == best and len(chain) == 1):
                best, chain = total, (fn,) + c
        memo[fn] = (best, chain, bounded)
        return memo[fn]

    return walk(entry, frozenset({entry}))


def size_of(obj: Path, tool: str = "arm-none-eabi-size") -> tuple[int, int, int]:
    """``(.text, .data, .bss)`` in bytes (Berkeley format of ``size``)."""
    res = process.run([tool, "-B", str(obj)], timeout=60)
    if res.returncode != 0:
        raise ToolchainError(f"{tool} failed on {obj.name}: {process.tail(res.stderr, 3)}",
                             field="verify")
    row = res.stdout.strip().splitlines()[-1].split()
    return int(row[0]), int(row[1]), int(row[2])


# ----------------------------------------------------------------------------- builders

def build(cc: str, flags: Sequence[str], sources: Sequence[Path], out: Path, *, link: bool,
          includes: Sequence[str] = (), libs: Sequence[str] = ()) -> process.Result:
    """Compile (``link=False``: ``-c``) or compile and link ``sources`` into ``out``."""
    cmd = [cc, *flags, *includes]
    if not link:
        cmd += ["-c"]
    cmd += [str(s) for s in sources] + ["-o", str(out)]
    if link:
        cmd += list(libs)
    return process.run(cmd, cwd=out.parent, timeout=300)


def fuzz_config(design: Any, flags: dict[str, int], *, steps: int, seed: int,
                single: bool) -> str:
    """The ``fuzz_config.h`` the fuzz driver includes: box, slabs, flag values (``design``:
    a :class:`~ismpc_gen.design.Design`)."""
    def arr(v) -> str:
        return ", ".join(repr(float(x)) for x in v)

    nonfinite = flags.get("NONFINITE", 2)
    dt_flag = flags.get("BAD_DT", nonfinite)
    mask = 0
    for v in flags.values():
        if v > 0 and (v & (v - 1)) == 0:
            mask |= v
    return (
        "/* written by ismpc_gen.verify for the fuzz driver; do not edit */\n"
        f"#define FUZZ_STEPS {int(steps)}L\n"
        f"#define FUZZ_SEED {int(seed)}ull\n"
        f"#define FUZZ_SINGLE {1 if single else 0}\n"
        f"#define FUZZ_NSLABS {len(design.slabs)}\n"
        f"#define FUZZ_SAMPLE_TIME {design.sample_time!r}\n"
        f"#define FUZZ_NONFINITE {nonfinite}\n"
        f"#define FUZZ_DT_FLAG {dt_flag}\n"
        f"#define FUZZ_BAD_DT {1 if 'BAD_DT' in flags else 0}\n"
        f"#define FUZZ_FLAG_MASK {mask}\n"
        f"static const double FUZZ_LO[{design.N}] = {{{arr(design.lower)}}};\n"
        f"static const double FUZZ_HI[{design.N}] = {{{arr(design.upper)}}};\n"
    )


def harness_macros(r: Rendering) -> list[str]:
    """The ``-D`` flags that point the verification harness at a rendering's names."""
    return [f'-DFUZZ_HEADER="{r.prefix}.h"', f"-DFUZZ_P={r.prefix}_", f"-DFUZZ_U={r.macro}_"]
