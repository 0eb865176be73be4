"""The renderer: literals, determinism, C (gcc) = generated Python = NumPy reference."""

from __future__ import annotations

import importlib.util
import json
import math
import os
import re
import shutil
import struct
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from ismpc_gen import reference, render
from ismpc_gen.errors import InputError

ROOT = Path(__file__).resolve().parent.parent
WARN = ["-std=c99", "-pedantic", "-Wall", "-Wextra", "-Werror", "-Wconversion", "-Wshadow",
        "-Wmissing-prototypes", "-Wdouble-promotion"]


def need(tool: str) -> str:
    path = shutil.which(tool)
    if path is None:
        msg = f"{tool} not found on PATH; apt-get install {tool.replace('++', '')}"
        if os.environ.get("CI") == "true":
            pytest.fail(f"CI=true and {msg}")
        pytest.skip(msg)
    return path


def write(files: dict[str, bytes], root: Path) -> Path:
    for rel, data in files.items():
        p = root / rel
        p.parent.mkdir(parents=True, exist_ok=True)
        p.write_bytes(data)
    return root


def compile_and_run(root: Path, name: str, cc: str = "gcc",
                    extra=()) -> subprocess.CompletedProcess:
    exe = root / f"{name}_test"
    cdir = root / "c"
    subprocess.run([need(cc), *WARN, "-O2", *extra, "-o", str(exe),
                    str(cdir / f"{name}_ismpc.c"), str(cdir / f"{name}_ismpc_test.c"), "-lm"],
                   check=True, capture_output=True, text=True)
    return subprocess.run([str(exe)], capture_output=True, text=True, timeout=60)


def load_python(root: Path, name: str):
    path = root / "python" / f"{name}_ismpc.py"
    spec = importlib.util.spec_from_file_location(f"{name}_ismpc_{id(root)}", path)
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


def rel_err(got: float, want: float) -> float:
    if math.isnan(want) or math.isnan(got):
        return 0.0 if (math.isnan(want) and math.isnan(got)) else math.inf
    if math.isinf(want) or math.isinf(got):
        return 0.0 if got == want else math.inf
    return abs(got - want) / max(abs(want), 1.0)


# ----------------------------------------------------------------------------- literals

def _doubles():
    rng = np.random.default_rng(7)
    vals = [0.0, -0.0, 1.0, -1.0, 0.1, 1 / 3, math.pi, 1e-300, 5e-324, 2.2250738585072014e-308,
            1.7976931348623157e308, 1e22, 123456789012345678.0, 0.001, 2.0 ** 60]
    vals += list(rng.normal(size=200) * 10.0 ** rng.integers(-30, 30, size=200))
    return vals


def test_double_literals_round_trip():
    for v in _doubles():
        text = render.double_literal(v)
        assert re.search(r"[.eE]", text), text
        assert float(text) == v and math.copysign(1, float(text)) == math.copysign(1, v)
        digits = text.lstrip("-").split("e")[0].replace(".", "").strip("0")
        assert len(digits) <= 17, text


def test_float_literals_round_trip_through_float32():
    for v in _doubles():
        if abs(v) > float(np.finfo(np.float32).max):
            with pytest.raises(InputError, match="does not fit in single precision"):
                render.float_literal(v)
            continue
        text = render.float_literal(v)
        assert text.endswith("f") and re.search(r"[.eE]", text), text
        assert np.float32(text[:-1]) == np.float32(v)
        # the literal is exactly a float32: it survives a float32 bit pattern round trip
        bits = struct.unpack("<I", struct.pack("<f", float(np.float32(text[:-1]))))[0]
        assert struct.unpack("<f", struct.pack("<I", bits))[0] == float(np.float32(v))


def test_literals_reject_nonfinite():
    with pytest.raises(InputError, match="non-finite constant"):
        render.double_literal(math.nan)


def test_c_literals_parse_back_in_c(tmp_path):
    """The C compiler reads every printed literal as the same double/float."""
    gcc = need("gcc")
    vals = [v for v in _doubles() if abs(v) <= float(np.finfo(np.float32).max)][:80]
    src = ["#include <stdio.h>", "#include <string.h>",
           "static const double d[] = {" + ", ".join(render.double_literal(v) for v in vals) + "};",
           "static const float f[] = {" + ", ".join(render.float_literal(v) for v in vals) + "};",
           "int main(void) { unsigned i; for (i = 0; i < sizeof d / sizeof d[0]; ++i) {",
           "  unsigned long long a; unsigned b; memcpy(&a, &d[i], 8); memcpy(&b, &f[i], 4);",
           "  printf(\"%016llx %08x\\n\", a, b); } return 0; }"]
    (tmp_path / "lit.c").write_text("\n".join(src) + "\n")
    subprocess.run([gcc, *WARN, "-o", str(tmp_path / "lit"), str(tmp_path / "lit.c")],
                   check=True, capture_output=True)
    out = subprocess.run([str(tmp_path / "lit")], capture_output=True, text=True, check=True)
    for v, line in zip(vals, out.stdout.split("\n")):
        a, b = line.split()
        assert int(a, 16) == struct.unpack("<Q", struct.pack("<d", v))[0]
        assert int(b, 16) == struct.unpack("<I", struct.pack("<f", np.float32(v)))[0]


# ----------------------------------------------------------------------------- files

def test_file_list_preambles_and_hygiene(fixture_design):
    d = fixture_design
    files = render.render(d)
    p = f"{d.name}_ismpc"
    assert sorted(files) == sorted([
        "design.json", f"c/{p}.h", f"c/{p}.c", f"c/{p}_test.c", "c/CMakeLists.txt",
        f"python/{p}.py", "vectors/vectors.json", f"vectors/{p}_vectors.h"])
    assert files["design.json"] == d.to_json()
    for rel, data in files.items():
        text = data.decode("ascii")
        assert "/work/" not in text and "/tmp/" not in text and "/home/" not in text, rel
        assert not re.search(r"20\d\d-\d\d-\d\d|\d\d:\d\d:\d\d", text), rel
        if rel.endswith(".json"):
            continue
        head = "\n".join(text.splitlines()[:6])
        assert d.sha256 in head and "Do not edit" in head and ".j2" in head, rel
    csrc = files[f"c/{p}.c"].decode()
    assert not re.search(r"\b(malloc|calloc|realloc|free)\s*\(", csrc)
    # every non-static function definition is one of the prefixed API functions
    defs = re.findall(r"^(?!static)\w[\w ]*?\b(\w+)\(", csrc, flags=re.M)
    assert defs and all(f.startswith(p + "_") for f in defs), defs
    assert "stdlib" not in csrc


def test_single_precision_uses_float_functions(pendulum_design):
    files = render.render(pendulum_design, precision="single")
    src = files["c/pendulum_ismpc.c"].decode()
    assert "typedef float pendulum_ismpc_real" in files["c/pendulum_ismpc.h"].decode()
    assert "sqrtf(" in src and not re.search(r"\bsqrt\(", src)
    consts = src.split("static int all_finite")[0]
    nums = re.findall(r"(?<![\w.])-?\d+\.\d*(?:e[-+]?\d+)?f?", consts)
    assert nums and all(n.endswith("f") for n in nums)


def test_bad_precision_is_diagnosed(pendulum_design):
    with pytest.raises(InputError, match="precision 'half' is not one of double, single"):
        render.render(pendulum_design, precision="half")


def test_non_ascii_name_is_diagnosed(pendulum_design):
    from ismpc_gen import design as design_mod

    data = json.loads(pendulum_design.to_json())
    data["system"]["name"] = "pendule_\u00e9"
    with pytest.raises(InputError, match="is not an ASCII C identifier"):
        render.render(design_mod.from_dict(data))


@pytest.mark.slow
def test_rendering_is_byte_identical_across_hash_seeds(tmp_path):
    paths = f"[{str(ROOT)!r}, {str(ROOT / 'tests')!r}]"
    script = (f"import hashlib, sys; sys.path[:0] = {paths}; import conftest; "
              "from ismpc_gen import render\n"
              "for k in sorted(conftest.FIXTURES):\n"
              "    for p in ('double', 'single'):\n"
              "        for rel, b in render.render(conftest.FIXTURES[k](), precision=p).items():\n"
              "            print(k, p, rel, hashlib.sha256(b).hexdigest())\n")
    outs = []
    for seed in ("0", "12345"):
        env = {**os.environ, "PYTHONHASHSEED": seed}
        outs.append(subprocess.run([sys.executable, "-c", script], env=env, check=True,
                                   capture_output=True, text=True, timeout=300).stdout)
    assert outs[0] == outs[1] and outs[0].count("\n") == 3 * 2 * 8


# ----------------------------------------------------------------------------- vectors

def test_vectors_cover_slabs_switches_box_and_nonfinite(fixture_design):
    vec = render.vectors(fixture_design)
    steps = [st for seg in vec["segments"] for st in seg["steps"]]
    assert len(steps) >= render.VECTOR_MIN_STEPS
    assert {st["region"] for st in steps} >= set(range(len(fixture_design.slabs)))
    switches = sum(1 for seg in vec["segments"] for a, b in zip(seg["steps"], seg["steps"][1:])
                   if a["region"] >= 0 and b["region"] >= 0 and a["region"] != b["region"])
    assert switches >= len(fixture_design.slabs) - 1
    statuses = {st["status"] for st in steps}
    for flag in (reference.OK, reference.OUTSIDE_REGION, reference.NONFINITE, reference.BAD_DT):
        assert any((s & flag) == flag for s in statuses), flag
    # an overflow of the new u: NONFINITE on a finite input (a slab was located)
    assert any(st["status"] & reference.NONFINITE and st["region"] >= 0 for st in steps)
    assert any(x in ("nan", "inf", "-inf") for st in steps for x in st["x"])
    assert {seg["init_status"] for seg in vec["segments"]} >= {0, 1, 2}


def test_vectors_json_is_the_reference(pendulum_design, tmp_path):
    files = render.render(pendulum_design)
    vec = render.load_vectors(write(files, tmp_path) / "vectors" / "vectors.json")
    assert vec["design_sha256"] == pendulum_design.sha256
    ctl = reference.Controller(pendulum_design, [0.0, 0.0])
    for seg in vec["segments"][:10]:
        assert ctl.init(render.decode(seg["x0"]), render.decode(seg["u0"])) == seg["init_status"]
        for st in seg["steps"]:
            u = ctl.step(render.decode(st["x"]), render.decode([st["dt"]])[0])
            assert list(u) == render.decode(st["u"])
            assert (ctl.status, ctl.region) == (st["status"], st["region"])


def test_generated_python_matches_the_reference(fixture_design, tmp_path):
    d = fixture_design
    mod = load_python(write(render.render(d), tmp_path), d.name)
    vec = render.vectors(d)
    worst, count = 0.0, 0
    for seg in vec["segments"]:
        ctl = mod.Controller(render.decode(seg["x0"]), render.decode(seg["u0"]))
        assert (ctl.status, ctl.outside) == (seg["init_status"], seg["init_outside"])
        for st in seg["steps"]:
            x = render.decode(st["x"])
            s = ctl.surface(x)
            margin = ctl.certified_margin(x)
            assert not math.isnan(margin)
            u = ctl.step(x, render.decode([st["dt"]])[0])
            assert isinstance(u, list)
            assert (ctl.status, ctl.region, ctl.outside) == (st["status"], st["region"],
                                                             st["outside"])
            for got, want in zip(s + u + [margin], render.decode(st["s"]) +
                                 render.decode(st["u"]) + render.decode([st["margin"]])):
                worst = max(worst, rel_err(got, want))
            count += 1
    assert count >= 1000 and worst <= 1e-12, worst
    assert mod.SAMPLE_TIME == d.sample_time and mod.NU == d.m


def test_generated_python_defaults_and_flags(pendulum_design, tmp_path):
    mod = load_python(write(render.render(pendulum_design), tmp_path), "pendulum")
    ref = reference.Controller(pendulum_design, [0.1, 0.0])
    ctl = mod.Controller([0.1, 0.0])
    assert ctl.u == [0.0] and ctl.region == -1 and ctl.status == mod.OK
    assert ctl.step([0.12, 0.0]) == list(ref.step([0.12, 0.0]))
    assert ctl.step([math.nan, 0.0]) == list(ref.u) and ctl.status == mod.NONFINITE
    ctl.step([3.0, 0.0])
    assert ctl.status == mod.OUTSIDE_REGION and ctl.region == 4
    assert ctl.step([0.0, 0.0], -1.0) == ctl.u and ctl.status == mod.BAD_DT
    with pytest.raises(ValueError, match="x must have 2 entries"):
        ctl.step([0.0])


# ----------------------------------------------------------------------------- C

@pytest.mark.toolchain
@pytest.mark.parametrize("precision", ["double", "single"])
def test_c_replays_the_vectors(fixture_design, precision, tmp_path):
    d = fixture_design
    root = write(render.render(d, precision=precision), tmp_path)
    run = compile_and_run(root, d.name)
    assert run.returncode == 0, run.stdout[-3000:]
    m = re.search(r"(\d+) steps in \d+ segments, (\w+) precision, worst relative error (\S+) "
                  r"\(tolerance (\S+), rounding (\S+) x scale\), (\S+) of the allowed: PASS",
                  run.stdout)
    assert m, run.stdout
    assert int(m[1]) >= 1000 and m[2] == precision
    assert float(m[3]) <= render.TOLERANCE[precision]
    assert float(m[5]) == 0.0 and float(m[6]) <= 1.0   # no rounding allowance (IEEE build)


@pytest.mark.toolchain
def test_c_single_precision_with_very_stiff_gains(tmp_path):
    """|G| ~ 1e4, |K| ~ 3e6 (stiffer than the paper's printed gains): the per-segment dt keeps
    single precision within 1e-4 of the double reference."""
    import conftest

    d = conftest._from_spec("pendulum", r=1e-13, gamma=5.0, delta=0.005, eps=(2.0, 1.0, 2.0))
    assert abs(d.slabs[d.origin_slab].K[0, -1]) > 5e3
    root = write(render.render(d, precision="single"), tmp_path)
    run = compile_and_run(root, d.name)
    assert run.returncode == 0 and "PASS" in run.stdout, run.stdout[-3000:]


@pytest.mark.toolchain
def test_c_test_program_fails_on_a_wrong_vector(pendulum_design, tmp_path):
    root = write(render.render(pendulum_design), tmp_path)
    path = root / "vectors" / "pendulum_ismpc_vectors.h"
    text = path.read_text()
    head, tail = text.split("pendulum_ismpc_vec_u[")
    tail = re.sub(r"\{ (-?\d)", lambda mm: "{ " + str((int(mm[1]) + 3) % 10), tail, count=1)
    path.write_text(head + "pendulum_ismpc_vec_u[" + tail)
    run = compile_and_run(root, "pendulum")
    assert run.returncode == 1 and "FAIL" in run.stdout and "u[0]" in run.stdout


@pytest.mark.toolchain
def test_c_builds_with_clang_and_as_cpp(mimo_design, tmp_path):
    root = write(render.render(mimo_design, precision="single"), tmp_path)
    run = compile_and_run(root, "duo", cc="clang")
    assert run.returncode == 0, run.stdout[-2000:]
    for cxx in ("g++", "clang++"):
        subprocess.run([need(cxx), "-x", "c++", "-Wall", "-Wextra", "-Werror", "-fsyntax-only",
                        str(root / "c" / "duo_ismpc.c"), str(root / "c" / "duo_ismpc_test.c")],
                       check=True, capture_output=True)


@pytest.mark.toolchain
def test_c_exports_only_prefixed_symbols(pendulum_design, tmp_path):
    root = write(render.render(pendulum_design), tmp_path)
    obj = tmp_path / "lib.o"
    subprocess.run([need("gcc"), *WARN, "-c", "-o", str(obj), str(root / "c" / "pendulum_ismpc.c")],
                   check=True, capture_output=True)
    out = subprocess.run([need("nm"), "-g", "--defined-only", str(obj)], check=True,
                         capture_output=True, text=True).stdout
    names = sorted(line.split()[-1] for line in out.splitlines() if line.strip())
    assert names == sorted(f"pendulum_ismpc_{f}" for f in
                           ("init", "step", "surface", "region", "get_u", "certified_margin"))


# IEEE 754 patterns: (bits, finite, "small" = |v| <= 1 so no overflow can follow)
_PATTERNS = {
    "double": [(0x0000000000000000, True, True), (0x8000000000000000, True, True),
               (0x0000000000000001, True, True), (0x000FFFFFFFFFFFFF, True, True),
               (0x0010000000000000, True, True), (0x3FF0000000000000, True, True),
               (0xBFF0000000000000, True, True), (0x7FEFFFFFFFFFFFFF, True, False),
               (0xFFEFFFFFFFFFFFFF, True, False), (0x7FF0000000000000, False, False),
               (0xFFF0000000000000, False, False), (0x7FF8000000000000, False, False),
               (0xFFF8000000000000, False, False), (0x7FF0000000000001, False, False),
               (0x7FFFFFFFFFFFFFFF, False, False), (0xFFF4000000000123, False, False)],
    "single": [(0x00000000, True, True), (0x80000000, True, True), (0x00000001, True, True),
               (0x007FFFFF, True, True), (0x00800000, True, True), (0x3F800000, True, True),
               (0xBF800000, True, True), (0x7F7FFFFF, True, False), (0xFF7FFFFF, True, False),
               (0x7F800000, False, False), (0xFF800000, False, False),
               (0x7FC00000, False, False), (0xFFC00000, False, False),
               (0x7F800001, False, False), (0x7FFFFFFF, False, False),
               (0xFFA00123, False, False)],
}


def _fast_math_probe(p: str, precision: str, nx: int, nxbar: int) -> str:
    """A C program (IEEE-compiled) feeding every pattern of :data:`_PATTERNS` to init, step (as
    a component of x, and as dt) and region of the library; one line per call."""
    bits = "uint64_t" if precision == "double" else "uint32_t"
    pats = ", ".join(f"{b:#x}u" for b, _, _ in _PATTERNS[precision])
    return f"""#include <stdint.h>
#include <stdio.h>
#include <string.h>
#include "{p}.h"
typedef {p}_real real_t;
static const {bits} pats[] = {{ {pats} }};
/* the state a rejected call must keep: xbar0, I and u, bit for bit */
static int kept(const {p}_state *a, const {p}_state *b, const real_t *u)
{{
    return memcmp(a->xbar0, b->xbar0, sizeof a->xbar0) == 0
        && memcmp(a->integral, b->integral, sizeof a->integral) == 0
        && memcmp(a->u, b->u, sizeof a->u) == 0 && memcmp(a->u, u, sizeof a->u) == 0;
}}
int main(void)
{{
    const real_t base[{nx}] = {{ 0 }};
    real_t x[{nx}], xb[{nxbar}], u[{nxbar}];
    {p}_state st, before;
    int i, j, s;
    for (i = 0; i < (int)(sizeof pats / sizeof pats[0]); ++i) {{
        real_t v;
        memcpy(&v, &pats[i], sizeof v);
        for (j = 0; j < {nx}; ++j) {{
            memcpy(x, base, sizeof x);
            x[j] = v;
            {p}_init(&st, base, NULL);
            {p}_step(&st, base, ({p}_real){p.upper()}_SAMPLE_TIME, u);
            before = st;
            s = {p}_step(&st, x, ({p}_real){p.upper()}_SAMPLE_TIME, u);
            printf("x %d %d %d %d %d\\n", i, j, s, st.region, kept(&before, &st, u));
            printf("init %d %d %d\\n", i, j, {p}_init(&st, x, NULL));
        }}
        {p}_init(&st, base, NULL);
        {p}_step(&st, base, ({p}_real){p.upper()}_SAMPLE_TIME, u);
        before = st;
        s = {p}_step(&st, base, v, u);
        printf("dt %d 0 %d %d %d\\n", i, s, st.region, kept(&before, &st, u));
        for (j = 0; j < {nxbar}; ++j) {{
            memset(xb, 0, sizeof xb);
            xb[j] = v;
            printf("region %d %d %d\\n", i, j, {p}_region(xb));
        }}
    }}
    return 0;
}}
"""


@pytest.mark.slow
@pytest.mark.toolchain
@pytest.mark.parametrize("cc", ["gcc", "clang"])
@pytest.mark.parametrize("precision", ["double", "single"])
def test_c_flags_nonfinite_under_fast_math(pendulum_design, precision, cc, tmp_path):
    """The library compiled with -O2 -ffast-math (where isfinite() folds to 1) still flags every
    NaN/Inf bit pattern (quiet, signalling, negative, payloads) as NONFINITE or BAD_DT, keeps
    the state, and region() gives -1; finite patterns (zeros, denormals) are not flagged."""
    d = pendulum_design
    p = f"{d.name}_ismpc"
    root = write(render.render(d, precision=precision), tmp_path)
    cdir = root / "c"
    assert not d.lower[:d.n].max() > 0 and not d.upper[:d.n].min() < 0   # x = 0 is in the box
    (cdir / "probe.c").write_text(_fast_math_probe(p, precision, d.n, d.N))
    lib = tmp_path / "lib.o"
    subprocess.run([need(cc), *WARN, "-O2", "-ffast-math", "-c", str(cdir / f"{p}.c"), "-o",
                    str(lib)], check=True, capture_output=True, text=True)
    exe = tmp_path / "probe"
    # the probe is IEEE-compiled and linked without crtfastmath (no flush-to-zero): only the
    # library's compile-time folding is under test
    subprocess.run([need(cc), "-std=c99", "-O2", "-I", str(cdir), str(cdir / "probe.c"),
                    str(lib), "-o", str(exe), "-lm"], check=True, capture_output=True, text=True)
    out = subprocess.run([str(exe)], capture_output=True, text=True, check=True, timeout=60)
    mod = load_python(root, d.name)
    rows = [line.split() for line in out.stdout.splitlines()]
    pats = _PATTERNS[precision]
    assert len(rows) == len(pats) * (2 * d.n + 1 + d.N)
    for kind, i, _j, *vals in rows:
        _, finite, small = pats[int(i)]
        value = struct.unpack("<d" if precision == "double" else "<f",
                              pats[int(i)][0].to_bytes(8 if precision == "double" else 4,
                                                       "little"))[0]
        assert math.isfinite(value) == finite
        what = f"{kind} pattern {pats[int(i)][0]:#x}: {vals}"
        if kind == "x":
            status, region, kept = map(int, vals)
            assert status & ~(mod.OUTSIDE_REGION | mod.NONFINITE | mod.BAD_DT) == 0, what
            if not finite:
                assert status == mod.NONFINITE and region == -1 and kept == 1, what
            elif small:
                assert status == mod.OK and region >= 0, what
            if status & mod.NONFINITE:
                assert kept == 1, what
        elif kind == "init":
            status = int(vals[0])
            assert bool(status & mod.NONFINITE) == (not finite), what
        elif kind == "dt":
            status, region, kept = map(int, vals)
            if not (finite and value > 0):
                assert status == mod.BAD_DT and region == -1 and kept == 1, what
            else:
                assert not status & mod.BAD_DT, what
            if status & mod.NONFINITE:
                assert kept == 1, what
        else:
            region = int(vals[0])
            if not finite:
                assert region == -1, what
            elif small:
                assert region >= 0, what


def test_c_tests_finiteness_on_the_bit_pattern(fixture_design):
    """No isfinite()/isnan()/isinf() in the controller: -ffast-math folds them. Every check
    goes through the bit-pattern helper, in both precisions."""
    for precision in ("double", "single"):
        src = render.render(fixture_design, precision=precision)[
            f"c/{fixture_design.name}_ismpc.c"].decode()
        code = re.sub(r"/\*.*?\*/", " ", src, flags=re.S)
        assert not re.search(r"\b(isfinite|isnan|isinf|fpclassify|__builtin_is\w+)\b", code)
        assert re.search(r"static int finite_real\(real_t v\)", code)
        # dt, and through all_finite: x0/u0 in init, x, the new u and I in step, region
        assert "finite_real(dt)" in code
        assert code.count("all_finite(") == 1 + 5   # definition, init, x, u and I, region
        region = code[code.index(f"int {fixture_design.name}_ismpc_region("):]
        assert "all_finite(xbar, NXBAR)" in region.split("\n}\n")[0]


def _region_points(d):
    c = reference.constants(d)
    k = int(np.argmax(np.abs(c.theta)))
    mid = (c.lower + c.upper) / 2
    pts = []
    for bp in c.breakpoints:
        for v in (bp, np.nextafter(bp, -np.inf), np.nextafter(bp, np.inf), bp - 1e-9, bp + 1e-9,
                  bp - 1e-3, bp + 1e-3):
            x = mid.copy()
            x[k] = v / c.theta[k]
            pts.append(x)
    for j in range(c.N):
        for v in (c.lower[j], c.upper[j], np.nextafter(c.lower[j], -np.inf),
                  np.nextafter(c.upper[j], np.inf), math.nan, math.inf, -math.inf):
            x = mid.copy()
            x[j] = v
            pts.append(x)
    return c, pts


@pytest.mark.toolchain
@pytest.mark.parametrize("which", ["pendulum", "duo"])
def test_region_binary_search_matches_locate(which, tmp_path):
    import conftest

    d = conftest.FIXTURES[which]()
    c, pts = _region_points(d)
    root = write(render.render(d), tmp_path)
    p = f"{d.name}_ismpc"

    def lit(v):
        if math.isnan(v):
            return "NAN"
        if math.isinf(v):
            return "HUGE_VAL" if v > 0 else "-HUGE_VAL"
        return render.double_literal(v)

    rows = ",\n".join("{" + ", ".join(lit(v) for v in x) + "}" for x in pts)
    src = (f'#include <math.h>\n#include <stdio.h>\n#include "{p}.h"\n'
           f"static const double pts[{len(pts)}][{c.N}] = {{\n{rows}\n}};\n"
           f"int main(void) {{ int i; for (i = 0; i < {len(pts)}; ++i) "
           f'printf("%d\\n", {p}_region(pts[i])); return 0; }}\n')
    (root / "c" / "regions.c").write_text(src)
    exe = tmp_path / "regions"
    subprocess.run([need("gcc"), "-std=c99", "-Wall", "-Werror", "-o", str(exe),
                    str(root / "c" / "regions.c"), str(root / "c" / f"{p}.c"), "-lm"],
                   check=True, capture_output=True)
    got = [int(v) for v in subprocess.run([str(exe)], capture_output=True, text=True,
                                          check=True).stdout.split()]
    mod = load_python(root, d.name)
    want = []
    for x in pts:
        i, outside = reference.locate(c, x)
        want.append(-1 if outside else i)
    assert got == want
    assert [mod.region_of(x) for x in pts] == want
    assert set(want) >= set(range(c.slab_count)) | {-1}


@pytest.mark.toolchain
def test_cmake_builds_the_static_library(mimo_design, tmp_path):
    cmake = need("cmake")
    need("gcc")
    root = write(render.render(mimo_design), tmp_path / "duo")
    (tmp_path / "CMakeLists.txt").write_text(
        "cmake_minimum_required(VERSION 3.10)\nproject(fw C)\nset(DUO_ISMPC_BUILD_TEST ON)\n"
        "add_subdirectory(duo/c)\n")
    build = tmp_path / "build"
    subprocess.run([cmake, "-S", str(tmp_path), "-B", str(build)], check=True,
                   capture_output=True)
    subprocess.run([cmake, "--build", str(build)], check=True, capture_output=True)
    assert list(build.rglob("libduo_ismpc.a"))
    exe = next(build.rglob("duo_ismpc_test"))
    assert subprocess.run([str(exe)], capture_output=True).returncode == 0
    assert "CMAKE_C_FLAGS" not in (root / "c" / "CMakeLists.txt").read_text()


# ----------------------------------------------------------------------------- check

def test_check_reports_differences(pendulum_design, tmp_path):
    root = write(render.render(pendulum_design), tmp_path / "pendulum")
    (root / "report.md").write_text("not rendered: ignored\n")
    assert render.check(root) == []
    hdr = root / "c" / "pendulum_ismpc.h"
    hdr.write_text(hdr.read_text().replace("PENDULUM_ISMPC_NX 2", "PENDULUM_ISMPC_NX 3"))
    (root / "python" / "stray.py").write_text("x = 1\n")
    (root / "vectors" / "vectors.json").unlink()
    chunks = render.check(root)
    assert len(chunks) == 3
    joined = "\n".join(chunks)
    assert "-#define PENDULUM_ISMPC_NX 3" in joined and "+#define PENDULUM_ISMPC_NX 2" in joined
    assert "python/stray.py" in joined and "extra file" in joined
    assert "+++ vectors/vectors.json" in joined


def test_check_keeps_the_committed_precision(pendulum_design, tmp_path):
    root = write(render.render(pendulum_design, precision="single"), tmp_path / "p")
    assert render.rendered_precision(root, "pendulum") == "single"
    assert render.check(root) == []


def test_template_dir_is_found():
    assert (render.TEMPLATE_DIR / "c" / "ismpc.c.j2").is_file()
    assert (render.TEMPLATE_DIR / "python" / "ismpc.py.j2").is_file()


def _header_macros(h: str, family: str) -> dict[str, float]:
    return {m.group(1): float(m.group(2)) for m in
            re.finditer(rf"#define CHUA_ISMPC_{family}_(\w+) (\S+)", h)}


def test_header_extent_bounds_the_certified_set_and_is_attained():
    """EXTENT_k bounds |xbar_k| on {V <= level} and is approached by samples of the set;
    AXIS_INTERCEPT_k (in the set) is not a bound: chua's set reaches past it."""
    from ismpc_gen import design as design_mod

    d = design_mod.load(Path(__file__).resolve().parent.parent / "generated" / "chua"
                        / "design.json")
    h = render.render(d)["c/chua_ismpc.h"].decode()
    names = ["X1", "X2", "X3", "U"]
    ext = _header_macros(h, "EXTENT")
    cut = _header_macros(h, "AXIS_INTERCEPT")
    assert list(ext) == list(cut) == names
    P, level = np.asarray(d.invariant_set.P), d.invariant_set.level
    L = np.linalg.cholesky(P)                       # V(xbar) = ||L^T xbar||^2
    rng = np.random.default_rng(7)
    w = rng.standard_normal((20000, 4))
    w /= np.linalg.norm(w, axis=1, keepdims=True)
    w *= rng.uniform(0.0, 1.0, (w.shape[0], 1)) ** 0.25
    pts = np.linalg.solve(L.T, np.sqrt(level) * w.T).T      # uniform in {V <= level}
    assert np.all(np.einsum("ki,ij,kj->k", pts, P, pts) <= level * (1 + 1e-12))
    reach = np.max(np.abs(pts), axis=0)
    Pinv = np.linalg.inv(P)
    for k, name in enumerate(names):
        assert reach[k] <= ext[name] * (1 + 1e-12)
        assert reach[k] >= 0.9 * ext[name]                  # approached by samples
        # attained: the state of the set where xbar_k is largest
        top = np.sqrt(level / Pinv[k, k]) * Pinv[:, k]
        assert top @ P @ top == pytest.approx(level, rel=1e-12)
        assert top[k] == pytest.approx(ext[name], rel=1e-12)
        e_k = np.zeros(4)
        e_k[k] = cut[name]
        assert e_k @ P @ e_k == pytest.approx(level, rel=1e-12)   # on the boundary
        assert cut[name] <= ext[name] * (1 + 1e-12)
    # chua's set is not axis-aligned: for x1 the intercept understates the reach
    assert reach[0] > cut["X1"] * 1.01


def test_generated_python_certified_set_constants(tmp_path, pendulum_design):
    from ismpc_gen import design as design_mod

    d = design_mod.load(Path(__file__).resolve().parent.parent / "generated" / "chua"
                        / "design.json")
    files = render.render(d)
    mod = load_python(write(files, tmp_path / "chua"), "chua")
    inv = d.invariant_set
    assert mod.HAS_CERTIFIED_SET and mod.CERTIFIED_LEVEL == inv.level
    P, level = np.asarray(inv.P), inv.level
    intercepts = np.sqrt(level / np.diag(P))
    extent = np.sqrt(level * np.diag(np.linalg.inv(P)))
    assert list(mod.AXIS_INTERCEPT) == list(mod.EXTENT) == ["x1", "x2", "x3", "u"]
    np.testing.assert_allclose(list(mod.AXIS_INTERCEPT.values()), intercepts, rtol=1e-12)
    np.testing.assert_allclose(list(mod.EXTENT.values()), extent, rtol=1e-12)
    assert not hasattr(mod, "HALF_WIDTH")
    ref = reference.Controller(d, [0.3, 0.1, -0.2])
    ctl = mod.Controller([0.3, 0.1, -0.2])
    for x in ([0.3, 0.1, -0.2], [4.0, 1.0, 4.0], [math.nan, 0.0, 0.0]):
        assert ctl.certified_margin(x) == ref.certified_margin(x)
    h = files["c/chua_ismpc.h"].decode()
    assert f"#define CHUA_ISMPC_CERTIFIED_LEVEL {render.double_literal(inv.level)}" in h
    c = reference.constants(d)
    np.testing.assert_allclose(c.axis_intercepts, intercepts, rtol=1e-12)
    np.testing.assert_allclose(c.extent, extent, rtol=1e-12)
    for name, a, e in zip(("X1", "X2", "X3", "U"), c.axis_intercepts, c.extent):
        assert f"#define CHUA_ISMPC_AXIS_INTERCEPT_{name} {render.double_literal(a)}" in h
        assert f"#define CHUA_ISMPC_EXTENT_{name} {render.double_literal(e)}" in h
    assert "HALF_WIDTH" not in h and "half-width" not in h
    assert "#define CHUA_ISMPC_HAS_CERTIFIED_SET 1" in h and "int outside;" in h
    nos = render.render(pendulum_design)
    assert "#define PENDULUM_ISMPC_HAS_CERTIFIED_SET 0" in nos["c/pendulum_ismpc.h"].decode()
    assert "#define PENDULUM_ISMPC_CERTIFIED_LEVEL" not in nos["c/pendulum_ismpc.h"].decode()
    pmod = load_python(write(nos, tmp_path / "p"), "pendulum")
    assert pmod.Controller([0.0, 0.0]).certified_margin([0.0, 0.0]) == pmod.MARGIN_INVALID
