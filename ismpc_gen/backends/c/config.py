"""Configuration of the C99 backend (templates in ``templates/c/``)."""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

from ..base import Backend, OutputFile, RenderJob, Target, symbol_prefix
from . import misra, targets
from .printer import CPrinter

#: C99 keywords, C++ keywords (the header is usable from C++) and names of the C library the
#: generated code relies on.
C_KEYWORDS = frozenset("""
auto break case char const continue default do double else enum extern float for goto if inline
int long register restrict return short signed sizeof static struct switch typedef union unsigned
void volatile while _Bool _Complex _Imaginary bool true false NULL main
alignas alignof and and_eq asm bitand bitor catch class compl constexpr const_cast decltype delete
dynamic_cast explicit export friend mutable namespace new noexcept not not_eq nullptr operator or
or_eq private protected public reinterpret_cast static_assert static_cast template this
thread_local throw try typeid typename using virtual wchar_t xor xor_eq
""".split())

FILES = (
    OutputFile("ismpc.h.j2", "c/{prefix}.h"),
    OutputFile("ismpc.c.j2", "c/{prefix}.c"),
    OutputFile("ismpc_test.c.j2", "c/{prefix}_test.c"),
    OutputFile("CMakeLists.txt.j2", "c/CMakeLists.txt", states_precision=False),
    OutputFile("vectors.h.j2", "vectors/{prefix}_vectors.h", context="vectors"),
)


#: IEEE 754 format of each precision, as ``<float.h>`` describes it (checked by ``#if``).
#: The last three: the integer of the same width, the exponent field's shift and mask.
FLOAT_FORMATS = {"double": ("DBL", 53, 1024, "binary64", "uint64_t", 52, "0x7FF"),
                 "single": ("FLT", 24, 128, "binary32", "uint32_t", 23, "0xFF")}


def library_context(job: RenderJob, common: dict) -> dict:
    """The C context: the common constants plus the scalar type and math functions."""
    p = CPrinter(job.precision)
    fmt = FLOAT_FORMATS[job.precision]
    return {**common,
            "float_macro": fmt[0], "mant_dig": fmt[1], "max_exp": fmt[2], "ieee_format": fmt[3],
            "bits_type": fmt[4], "exp_shift": fmt[5], "exp_mask": fmt[6],
            "misra_deviations": misra.deviation_table(common),
            "PREFIX": common["prefix"].upper(),
            "real": p.real,
            "precision": job.precision,
            "sqrt": "sqrt" + p.suffix,
            "fabs": "fabs" + p.suffix,
            "zero": p.lit(0.0),
            "one": p.lit(1.0),
            "origin_slab": job.constants.origin_slab,
            "tolerance": p.lit(job.tolerance[job.precision])}


def vectors_context(vec: dict, p: CPrinter, prefix: str) -> dict:
    """The segments of ``vec`` that fit ``p``'s precision, as C literals."""
    P = prefix.upper()
    nan, inf = f"{P}_VEC_NAN", f"{P}_VEC_INF"

    def lits(values):
        return [p.vec_lit(float(v), nan, inf) for v in values]

    def scales(values):
        return [p.lit(min(float(v), p.max)) for v in values]

    segs, steps = [], []
    for seg in vec["segments"]:
        if p.precision not in seg["precisions"]:
            continue
        segs.append({"label": seg["label"], "x0": lits(seg["x0"]), "u0": lits(seg["u0"]),
                     "init_status": seg["init_status"], "init_outside": seg["init_outside"],
                     "start": len(steps),
                     "count": len(seg["steps"])})
        for st in seg["steps"]:
            steps.append({"x": lits(st["x"]), "dt": lits([st["dt"]])[0], "u": lits(st["u"]),
                          "s": lits(st["s"]), "margin": lits([st["margin"]])[0],
                          "s_scale": scales(st["scale"]["s"]),
                          "u_scale": scales(st["scale"]["u"]),
                          "margin_scale": scales([st["scale"]["margin"]])[0],
                          "status": st["status"], "region": st["region"],
                          "outside": st["outside"]})
    return {"segments": segs, "steps": steps, "vec_nan": nan, "vec_inf": inf,
            "chain_length": vec["chain_length"], "rounding": p.lit(0.0)}


@dataclass(frozen=True)
class CBackend(Backend):
    """C99 library in the scalar type of the rendering's precision."""

    name: str = "c"
    label: str = "C"
    template_folder: str = "c"
    files: tuple[OutputFile, ...] = FILES
    code_suffixes: tuple[str, ...] = (".c", ".h")
    keywords: frozenset[str] = C_KEYWORDS
    targets: tuple[Target, ...] = field(default=(targets.HOST, targets.CORTEX_M4))
    precisions: tuple[str, ...] = tuple(FLOAT_FORMATS)

    def printer(self, precision: str) -> CPrinter:
        return CPrinter(precision)

    def rendered_precision(self, directory: Path, name: str) -> str | None:
        """The precision the header's preamble states (``Precision: single.``)."""
        header = Path(directory) / "c" / f"{symbol_prefix(name)}.h"
        try:
            text = header.read_text(encoding="ascii", errors="replace")
        except OSError:
            return None
        return "single" if "Precision: single." in text else "double"

    def contexts(self, job: RenderJob, common: dict) -> dict[str, dict]:
        main = library_context(job, common)
        vec = vectors_context(job.vectors, self.printer(job.precision),
                              symbol_prefix(job.design.name))
        return {"main": main, "vectors": {**main, **vec}}
