"""Tests of ismpc_gen.verify: the host and Cortex-M4 checks must pass on a good rendering and
fail on a broken one (corrupted vectors, a foreign exported symbol, a warning).

Toolchain tests skip with a reason when a tool is missing, except under ``CI=true`` where a
missing tool is a failure (the CI image installs them all).
"""

from __future__ import annotations

import os
import re
import shutil
import subprocess
from pathlib import Path

import pytest

from ismpc_gen import verify
from ismpc_gen.errors import InputError, ToolchainError

ROOT = Path(__file__).resolve().parent.parent
HOST = ("gcc", "g++", "clang", "clang++", "nm", "valgrind")
M4 = ("arm-none-eabi-gcc", "arm-none-eabi-size", "qemu-system-arm")


def need(*tools: str) -> None:
    """Skip (fail under CI=true) unless every tool is on PATH."""
    missing = [t for t in tools if shutil.which(t) is None]
    if missing:
        pkgs = sorted({verify.APT_PACKAGES.get(t, t) for t in missing})
        msg = f"missing {', '.join(missing)}; apt-get install {' '.join(pkgs)}"
        if os.environ.get("CI") == "true":
            pytest.fail(f"CI=true and {msg}")
        pytest.skip(msg)


def render_to(design, root: Path, precision: str = "double") -> Path:
    """Render ``design`` into ``root`` as a generated/<name>/ directory."""
    try:
        from ismpc_gen import render
        files = render.render(design, precision=precision)
    except (ImportError, NotImplementedError) as exc:  # pragma: no cover - renderer missing
        if os.environ.get("CI") == "true":
            raise
        pytest.skip(f"renderer not available: {exc}")
    for rel, data in files.items():
        p = root / rel
        p.parent.mkdir(parents=True, exist_ok=True)
        p.write_bytes(data)
    (root / "design.json").write_bytes(design.to_json())
    return root


def corrupt_vectors(root: Path, prefix: str) -> int:
    """Change every long literal in the vectors header (a wrong digit); returns the count."""
    path = root / "vectors" / f"{prefix}_vectors.h"
    text = path.read_text(encoding="utf-8")
    pat = re.compile(r"(?<![\w.])(\d)\.(\d)(\d{5,})")
    count = 0

    def bump(m: re.Match) -> str:
        nonlocal count
        count += 1
        return f"{m[1]}.{(int(m[2]) + 5) % 10}{m[3]}"

    path.write_text(pat.sub(bump, text), encoding="utf-8")
    return count


def inject_isfinite(src: Path) -> None:
    """Put back the finiteness test the generated C had before the fast-math fix: isfinite(),
    which gcc and clang fold to 1 under -ffast-math (-ffinite-math-only)."""
    text, count = re.subn(r"(static int finite_real\(real_t v\)\n\{\n).*?\n\}\n",
                          r"\1    return isfinite(v);\n}\n", src.read_text(encoding="utf-8"),
                          count=1, flags=re.S)
    assert count == 1
    src.write_text(text, encoding="utf-8")


def step(report: verify.VerifyReport, name: str) -> verify.VerifyStep:
    rows = [s for s in report.steps if s.name == name]
    assert rows, f"no step {name!r} in {[s.name for s in report.steps]}"
    return rows[0]


# ----------------------------------------------------------------------------- pure helpers

SU = """\
ctl.c:10:5:ctl_ismpc_region\t8\tstatic
ctl.c:20:13:slab_of\t16\tstatic
ctl.c:30:6:ctl_ismpc_surface\t20\tstatic
ctl.c:40:5:ctl_ismpc_step\t72\tstatic
ctl.c:50:5:ctl_ismpc_walk\t32\tdynamic
"""
CI = """\
graph: { title: "ctl.c"
node: { title: "ctl_ismpc_region" label: "ctl_ismpc_region\\nctl.c:10:5\\n8 bytes (static)" }
node: { title: "slab_of" label: "slab_of\\nctl.c:20:13\\n16 bytes (static)" }
node: { title: "ctl_ismpc_surface" label: "x" }
node: { title: "ctl_ismpc_step" label: "x" }
node: { title: "ctl_ismpc_walk" label: "x" }
edge: { sourcename: "ctl_ismpc_region" targetname: "slab_of" label: "ctl.c:11:3" }
edge: { sourcename: "ctl_ismpc_step" targetname: "ctl_ismpc_surface" label: "ctl.c:41:3" }
edge: { sourcename: "ctl_ismpc_step" targetname: "ctl_ismpc_region" label: "ctl.c:42:3" }
node: { title: "sqrtf" label: "sqrtf" shape : ellipse }
edge: { sourcename: "ctl_ismpc_step" targetname: "sqrtf" label: "ctl.c:43:3" }
edge: { sourcename: "ctl_ismpc_walk" targetname: "ctl_ismpc_walk" label: "ctl.c:51:3" }
}
"""


def test_worst_stack_follows_the_deepest_chain():
    frames = verify.parse_stack_usage(SU)
    assert frames["ctl_ismpc_step"] == (72, "static")
    assert frames["ctl_ismpc_walk"] == (32, "dynamic")
    calls = verify.parse_call_graph(CI)
    assert calls["ctl_ismpc_step"] == ("ctl_ismpc_region", "ctl_ismpc_surface", "sqrtf")
    uses = {u.function: u for u in verify.worst_stack(
        frames, calls, [f for f in frames if f.startswith("ctl_ismpc_")])}
    # step -> region -> slab_of is 72 + 8 + 16 = 96 bytes; step -> surface only 72 + 20 = 92
    step_use = uses["ctl_ismpc_step"]
    assert step_use.worst == 96
    assert step_use.chain == ("ctl_ismpc_step", "ctl_ismpc_region", "slab_of")
    assert step_use.external == ("sqrtf",)
    assert step_use.bounded
    assert uses["ctl_ismpc_region"].worst == 24
    assert uses["ctl_ismpc_region"].chain == ("ctl_ismpc_region", "slab_of")
    # a recursive, dynamic frame is reported, not hidden
    assert uses["ctl_ismpc_walk"].worst == 32 and not uses["ctl_ismpc_walk"].bounded
    assert "slab_of" not in uses


def test_worst_stack_prefers_larger_sum_over_larger_frame():
    frames = {"p_a": (10, "static"), "big": (50, "static"), "small": (5, "static"),
              "deep": (60, "static")}
    calls = {"p_a": ("big", "small"), "small": ("deep",)}
    (use,) = verify.worst_stack(frames, calls, ["p_a"])
    assert use.worst == 10 + 5 + 60
    assert use.chain == ("p_a", "small", "deep")


DISASM = """\
00000100 <ctl_ismpc_step>:
     100:\tpush\t{r4, r5, r6, lr}
     102:\tvpush\t{d8-d9}
     106:\tsub\tsp, #24
     108:\tbl\t200 <sqrtf>
     10c:\tbl\t180 <helper+0x4>
     110:\tb.n\t120 <ctl_ismpc_step+0x20>
     112:\tadd\tsp, #24
     114:\tpop\t{r4, r5, r6, pc}

00000180 <helper>:
     180:\tstmdb\tsp!, {r4, r5, r6, r7, r8, lr}
     184:\tb.w\t200 <sqrtf>

00000200 <sqrtf>:
     200:\tpush\t{r3, lr}
     202:\tbl\t300 <__ieee754_sqrtf>
     206:\tpop\t{r3, pc}

00000300 <__ieee754_sqrtf>:
     300:\tvsqrt.f32\ts0, s0
     304:\tbx\tlr

00000400 <ctl_ismpc_region>:
     400:\tpush\t{lr}
     402:\tblx\tr3
     404:\tpop\t{pc}

00000500 <ctl_ismpc_vec_s_scale>:
     500:\tB .<.$&<..T<...<
     510:\tbl.<.. <a.<
"""


def test_image_stack_from_disassembly():
    funcs = verify.parse_disassembly(DISASM)
    # 4 registers + two d registers + 24 = 16 + 16 + 24
    assert funcs["ctl_ismpc_step"][0] == 56
    assert funcs["ctl_ismpc_step"][1] == ("sqrtf",)        # "helper+0x4" is not an entry
    assert funcs["ctl_ismpc_step"][2] == ()                # a branch inside itself
    assert funcs["helper"] == (24, (), ("sqrtf",), False)
    assert funcs["__ieee754_sqrtf"] == (0, (), (), False)
    assert verify.image_stack(funcs, "ctl_ismpc_step") == (
        64, ("ctl_ismpc_step", "sqrtf", "__ieee754_sqrtf"), True)
    # a tail call reuses the caller's frame: max(24, 8), not 24 + 8
    assert verify.image_stack(funcs, "helper")[0] == 24
    # an indirect call cannot be bounded
    assert funcs["ctl_ismpc_region"][3] is True
    assert verify.image_stack(funcs, "ctl_ismpc_region")[2] is False
    # a constant table objdump prints as bytes-as-text: rows that read like a branch but name
    # no target are neither calls nor tail calls (a chua vector table once read "B .<.$&<")
    assert funcs["ctl_ismpc_vec_s_scale"] == (0, (), (), False)


def test_foreign_symbols_need_the_full_prefix():
    syms = ["pendulum_ismpc_step", "pendulum_ismpc_init", "pendulum_helper", "main",
            "pendulum_ismpcx"]
    assert verify.foreign_symbols(syms, "pendulum_ismpc") == [
        "pendulum_helper", "main", "pendulum_ismpcx"]


def test_header_names_cover_macros_typedefs_and_enums():
    text = """/* #define NOT_A_MACRO 1 */
#ifndef P_ISMPC_H
#define P_ISMPC_H
#define P_ISMPC_NX 2
typedef double p_ismpc_real;
typedef struct { p_ismpc_real u[1]; int region; } p_ismpc_state;
enum { P_ISMPC_OK = 0, P_ISMPC_NONFINITE = 2, LEAKED = 4 };
typedef unsigned long helper_t;
int p_ismpc_step(p_ismpc_state *st);
#endif
"""
    names = verify.header_names(text)
    assert names == sorted(["P_ISMPC_H", "P_ISMPC_NX", "p_ismpc_real", "p_ismpc_state",
                            "P_ISMPC_OK", "P_ISMPC_NONFINITE", "LEAKED", "helper_t"])


def test_fuzz_config_carries_box_flags_and_steps(pendulum_design):
    flags = {"OK": 0, "OUTSIDE_REGION": 1, "NONFINITE": 2, "BAD_DT": 4}
    text = verify.fuzz_config(pendulum_design, flags, steps=123456, seed=7, single=True)
    assert "#define FUZZ_STEPS 123456L" in text
    assert "#define FUZZ_FLAG_MASK 7" in text
    assert "#define FUZZ_DT_FLAG 4" in text
    assert "#define FUZZ_SINGLE 1" in text
    assert f"#define FUZZ_NSLABS {len(pendulum_design.slabs)}" in text
    lo = re.search(r"FUZZ_LO\[3\] = \{([^}]*)\}", text)[1]
    assert [float(v) for v in lo.split(",")] == list(pendulum_design.lower)
    # without a BAD_DT flag a bad dt must raise NONFINITE
    text = verify.fuzz_config(pendulum_design, {"NONFINITE": 2, "OUTSIDE_REGION": 1},
                              steps=1, seed=1, single=False)
    assert "#define FUZZ_DT_FLAG 2" in text and "#define FUZZ_BAD_DT 0" in text


@pytest.mark.parametrize("precision", ["double", "single"])
def test_loosened_copy_changes_only_the_tolerance(tmp_path, pendulum_design, precision):
    root = render_to(pendulum_design, tmp_path / "p", precision=precision)
    r = verify.Rendering(root, "pendulum", precision)
    loose = verify.loosened(r, tmp_path / "loose", 1e-9)
    assert loose.root == tmp_path / "loose" and loose.precision == precision
    for rel in ("c/pendulum_ismpc.c", "c/pendulum_ismpc.h", "c/pendulum_ismpc_test.c"):
        assert (loose.root / rel).read_bytes() == (root / rel).read_bytes()
    old = (root / "vectors" / "pendulum_ismpc_vectors.h").read_text().splitlines()
    new = (loose.root / "vectors" / "pendulum_ismpc_vectors.h").read_text().splitlines()
    diff = [(a, b) for a, b in zip(old, new) if a != b]
    assert len(old) == len(new) and len(diff) == 1
    m = re.match(r"#define PENDULUM_ISMPC_VEC_TOLERANCE (\S+?)(f?)\s+/\*", diff[0][1])
    assert m and float(m[1]) == 1e-9 and (m[2] == "f") == (precision == "single")
    # a loosened copy of a loosened copy replaces the old tree
    again = verify.loosened(loose, tmp_path / "loose", 1e-6)
    assert "VEC_TOLERANCE 1e-06" in (again.root / "vectors" / "pendulum_ismpc_vectors.h"
                                     ).read_text()
    vec = root / "vectors" / "pendulum_ismpc_vectors.h"
    vec.write_text(vec.read_text().replace("PENDULUM_ISMPC_VEC_TOLERANCE", "OTHER_NAME"))
    with pytest.raises(InputError, match=r"defines no PENDULUM_ISMPC_VEC_TOLERANCE"):
        verify.loosened(r, tmp_path / "broken", 1e-9)


def test_report_table_lists_every_step():
    rep = verify.VerifyReport("pendulum", "host", "d", (
        verify.VerifyStep("gcc C99 strict", True, "fine", 0.5),
        verify.VerifyStep("nm prefix", False, "exported symbols without the prefix\ngcc: rogue",
                          0.1)))
    assert not rep.ok
    text = "\n".join(rep.lines())
    assert "FAIL (1/2 steps)" in text
    assert re.search(r"nm prefix\s+FAIL", text) and "gcc: rogue" in text
    assert rep.to_dict()["steps"][1]["ok"] is False
    assert not verify.VerifyReport("x", "host", "d", ()).ok    # no steps is not a pass


# ----------------------------------------------------------------------------- input errors

def test_missing_compiler_names_the_apt_package(tmp_path, monkeypatch, pendulum_design):
    render_to(pendulum_design, tmp_path)
    empty = tmp_path / "empty-bin"
    empty.mkdir()
    monkeypatch.setenv("PATH", str(empty))
    with pytest.raises(ToolchainError, match=r"`gcc` is not installed.*apt-get install gcc`"):
        verify.verify(tmp_path, target="host")
    with pytest.raises(ToolchainError,
                       match=r"`arm-none-eabi-gcc` is not installed.*gcc-arm-none-eabi"):
        verify.verify(tmp_path, target="cortex-m4")


def test_unknown_target_is_an_input_error(tmp_path):
    with pytest.raises(InputError, match=r"unknown target 'avr'"):
        verify.verify(tmp_path, target="avr")


def test_unknown_check_is_an_input_error(tmp_path):
    need(*HOST)
    with pytest.raises(InputError, match=r"unknown check 'lint', expected some of compile"):
        verify.verify(tmp_path, target="host", checks=["lint"])


def test_directory_without_rendering_is_diagnosed(tmp_path, pendulum_design):
    need("gcc", "g++", "clang", "clang++", "nm", "valgrind")
    (tmp_path / "design.json").write_bytes(pendulum_design.to_json())
    with pytest.raises(InputError, match=r"missing c/pendulum_ismpc.h.*ismpc-gen render"):
        verify.verify(tmp_path, target="host")


def test_nm_sees_every_exported_symbol(tmp_path):
    need("gcc", "nm")
    src = tmp_path / "lib.c"
    src.write_text("static int hidden(int v) { return v + 1; }\n"
                   "int demo_ismpc_api(int v) { return hidden(v); }\n"
                   "int rogue_global = 3;\n"
                   "const double demo_ismpc_table[2] = {1.0, 2.0};\n", encoding="utf-8")
    obj = tmp_path / "lib.o"
    subprocess.run(["gcc", "-O2", "-c", str(src), "-o", str(obj)], check=True)
    syms = verify.exported_symbols(obj)
    assert syms == ["demo_ismpc_api", "demo_ismpc_table", "rogue_global"]
    assert verify.foreign_symbols(syms, "demo_ismpc") == ["rogue_global"]


# ----------------------------------------------------------------------------- host

@pytest.mark.slow
@pytest.mark.toolchain
@pytest.mark.parametrize("which", ["pendulum", "duo"])
def test_host_verification_passes(tmp_path, which, pendulum_design, mimo_design):
    need(*HOST)
    design = {"pendulum": pendulum_design, "duo": mimo_design}[which]
    root = render_to(design, tmp_path / design.name)
    before = sorted(p.relative_to(root) for p in root.rglob("*"))
    rep = verify.verify(root, target="host")
    assert rep.ok, "\n".join(rep.lines())
    names = [s.name for s in rep.steps]
    for expected in ("gcc C99 strict", "clang C99 strict", "g++ C++ strict",
                     "clang++ C++ strict", "vectors double (gcc)", "vectors double (clang)",
                     "vectors single (gcc)", "asan+ubsan fuzz double (clang)",
                     "asan+ubsan fuzz single (clang)", "valgrind memcheck", "nm prefix"):
        assert expected in names
    assert rep.fuzz_steps >= 100_000
    fuzz = step(rep, "asan+ubsan fuzz double (gcc)").detail
    m = re.search(r"fuzz: (\d+) step calls \((\d+) ok, (\d+) rejected, (\d+) outside the "
                  r"box\), \d+ checks, 0 violations", fuzz)
    assert m, fuzz
    calls, clean, rejected, outside = (int(v) for v in m.groups())
    assert calls >= 100_000
    assert clean > 0.05 * calls                      # the nominal path was exercised too
    assert 0.1 * calls < rejected < 0.9 * calls      # the edge cases really were exercised
    assert outside > 0.05 * calls
    # verification never writes into the directory it checks
    assert sorted(p.relative_to(root) for p in root.rglob("*")) == before


@pytest.mark.slow
@pytest.mark.toolchain
def test_host_verifies_a_single_precision_rendering(tmp_path, mimo_design):
    """A directory rendered with --precision single: its own vectors in single, the double
    rendering re-rendered."""
    need(*HOST)
    root = render_to(mimo_design, tmp_path / "duo", precision="single")
    rep = verify.verify(root, target="host", checks=["vectors"])
    assert [s.name for s in rep.steps] == [
        "vectors single (gcc)", "vectors single (clang)", "render double",
        "vectors double (gcc)", "vectors double (clang)"]
    assert rep.ok, "\n".join(rep.lines())
    assert "single precision" in step(rep, "vectors single (gcc)").detail


@pytest.mark.toolchain
def test_host_detects_corrupted_vectors(tmp_path, pendulum_design):
    need(*HOST)
    root = render_to(pendulum_design, tmp_path / "pendulum")
    assert corrupt_vectors(root, "pendulum_ismpc") > 100
    rep = verify.verify(root, target="host", checks=["vectors", "nm"])
    assert not rep.ok
    for cc in ("gcc", "clang"):
        bad = step(rep, f"vectors double ({cc})")
        assert not bad.ok and "reported mismatches" in bad.detail
    # the single rendering is re-rendered from design.json, so it still passes; so does nm
    assert step(rep, "vectors single (gcc)").ok
    assert step(rep, "nm prefix").ok


@pytest.mark.slow
@pytest.mark.toolchain
def test_host_detects_foreign_symbol(tmp_path, pendulum_design):
    need(*HOST)
    root = render_to(pendulum_design, tmp_path / "pendulum")
    src = root / "c" / "pendulum_ismpc.c"
    src.write_text(src.read_text(encoding="utf-8")
                   + "\nint rogue_helper(int v);\nint rogue_helper(int v) { return v + 1; }\n",
                   encoding="utf-8")
    hdr = root / "c" / "pendulum_ismpc.h"
    hdr.write_text(hdr.read_text(encoding="utf-8").replace(
        "#endif /* PENDULUM_ISMPC_H */", "#define ROGUE_MACRO 1\n#endif /* PENDULUM_ISMPC_H */"),
        encoding="utf-8")
    rep = verify.verify(root, target="host", checks=["nm", "vectors"])
    nm = step(rep, "nm prefix")
    assert not nm.ok
    assert "gcc: rogue_helper" in nm.detail and "clang: rogue_helper" in nm.detail
    assert "header: ROGUE_MACRO" in nm.detail
    assert step(rep, "gcc C99 strict").ok      # it is valid C: only the nm check objects
    assert step(rep, "vectors double (gcc)").ok


@pytest.mark.toolchain
def test_host_detects_a_strict_warning(tmp_path, pendulum_design):
    need(*HOST)
    root = render_to(pendulum_design, tmp_path / "pendulum")
    src = root / "c" / "pendulum_ismpc.c"
    src.write_text(src.read_text(encoding="utf-8")
                   + "\nint pendulum_ismpc_trunc(double v);\n"
                     "int pendulum_ismpc_trunc(double v) { return v; }\n", encoding="utf-8")
    rep = verify.verify(root, target="host", checks=["compile"])
    assert [s.name for s in rep.steps] == ["gcc C99 strict", "clang C99 strict",
                                           "g++ C++ strict", "clang++ C++ strict"]
    for name in ("gcc C99 strict", "clang C99 strict"):
        bad = step(rep, name)
        assert not bad.ok and "conversion" in bad.detail.lower()


WRAPPERS = {
    # a rejected step (NaN x, bad dt) that wipes the state: a semantic bug
    "state": ("a rejected step changed the state",
              "if (status & (PENDULUM_ISMPC_NONFINITE | PENDULUM_ISMPC_BAD_DT)) {\n"
              "        memset(st, 0, sizeof *st);\n    }\n"),
    # undefined behaviour on a huge dt: UBSan's float-cast-overflow
    "ub": ("runtime error",
           "if (dt > 1e20) {\n        volatile int bad = (int)(dt * 1e300);\n"
           "        (void)bad;\n    }\n"),
}


@pytest.mark.slow
@pytest.mark.toolchain
@pytest.mark.parametrize("bug", sorted(WRAPPERS))
def test_fuzz_detects_injected_bugs(tmp_path, pendulum_design, bug):
    need(*HOST)
    root = render_to(pendulum_design, tmp_path / "pendulum")
    src = root / "c" / "pendulum_ismpc.c"
    text, count = re.subn(r"^int pendulum_ismpc_step\(", "static int real_step_(",
                          src.read_text(encoding="utf-8"), count=1, flags=re.M)
    assert count == 1
    want, body = WRAPPERS[bug]
    src.write_text(
        "#include <string.h>\n" + text
        + "\nint pendulum_ismpc_step(pendulum_ismpc_state *st, const pendulum_ismpc_real x[2],"
          " pendulum_ismpc_real dt, pendulum_ismpc_real u[1])\n{\n"
          "    int status = real_step_(st, x, dt, u);\n    " + body + "    return status;\n}\n",
        encoding="utf-8")
    rep = verify.verify(root, target="host", checks=["sanitize"], fuzz_steps=20_000)
    for cc in ("clang", "gcc"):
        bad = step(rep, f"asan+ubsan fuzz double ({cc})")
        assert not bad.ok and want in bad.detail, bad.detail
    assert step(rep, "asan+ubsan fuzz single (clang)").ok   # re-rendered, not injected


@pytest.mark.slow
@pytest.mark.toolchain
def test_host_fast_math_build_catches_a_folded_isfinite(tmp_path, pendulum_design):
    """The library built with -O2 -ffast-math keeps the flags and the state; the pre-fix
    isfinite() check passes every IEEE step but fails the fast-math ones (NaN input gave
    OUTSIDE_REGION instead of NONFINITE, and u became NaN for good)."""
    need(*HOST)
    root = render_to(pendulum_design, tmp_path / "pendulum")
    rep = verify.verify(root, target="host", checks=["fastmath"], fuzz_steps=20_000)
    names = ["fast-math double (gcc)", "fast-math double (clang)", "fast-math single (gcc)",
             "fast-math single (clang)"]
    assert [s.name for s in rep.steps] == ["render single", *names]
    assert rep.ok, "\n".join(rep.lines())
    for name in names:
        detail = step(rep, name).detail
        assert "-ffast-math: no warnings" in detail
        assert re.search(r"worst relative error \S+ \(tolerance (1e-12|0.0001), rounding "
                         r"\S+ x scale\), \S+ of the allowed: PASS", detail), detail
        assert re.search(r"fuzz: 20000 step calls .*, 0 violations$", detail, flags=re.M)

    inject_isfinite(root / "c" / "pendulum_ismpc.c")
    rep = verify.verify(root, target="host", checks=["fastmath", "vectors"], fuzz_steps=20_000)
    for cc in ("gcc", "clang"):
        assert step(rep, f"vectors double ({cc})").ok      # invisible without fast-math
        bad = step(rep, f"fast-math double ({cc})")
        assert not bad.ok
        assert "non-finite x without the NONFINITE flag" in bad.detail, bad.detail
        assert "u is not finite after a finite init" in bad.detail
        assert re.search(r"init status \d+, expected 2", bad.detail), bad.detail
        assert step(rep, f"fast-math single ({cc})").ok    # re-rendered from design.json


@pytest.mark.toolchain
@pytest.mark.parametrize("name", sorted(p.parent.name for p in
                                        (ROOT / "generated").glob("*/design.json")) or ["-"])
@pytest.mark.slow
def test_committed_generated_passes_host_verification(name):
    if name == "-":
        pytest.skip("no generated/<name>/design.json committed yet")
    need(*HOST)
    rep = verify.verify(ROOT / "generated" / name, target="host")
    assert rep.ok, "\n".join(rep.lines())


# ----------------------------------------------------------------------------- cortex-m4

@pytest.mark.toolchain
def test_firmware_harness_returns_the_exit_status(tmp_path):
    """The startup file + linker script reach SYS_EXIT with main's status, and a fault exits
    non-zero instead of hanging."""
    need(*M4)
    fw = verify.templates_dir() / "firmware"
    for body, want in (("return 3;", 3), ("*(volatile unsigned *)0xF0000000u = 1u; return 0;",
                                          126)):
        src = tmp_path / "t.c"
        src.write_text("#include <stdio.h>\nint main(void);\n"
                       f"int main(void) {{ printf(\"hi\\n\"); {body} }}\n", encoding="utf-8")
        elf = tmp_path / "t.elf"
        subprocess.run(["arm-none-eabi-gcc", *verify.M4_FLAGS, "-O2", "--specs=nano.specs",
                        "--specs=rdimon.specs", "-nostartfiles", "-T",
                        str(fw / "mps2_an386.ld"), str(fw / "startup_mps2_an386.c"), str(src),
                        "-o", str(elf)], check=True)
        run = subprocess.run(["qemu-system-arm", "-M", "mps2-an386", "-semihosting",
                              "-nographic", "-monitor", "none", "-serial", "none", "-kernel",
                              str(elf)], capture_output=True, text=True, timeout=60)
        assert run.returncode == want
        assert "hi" in run.stdout


@pytest.mark.toolchain
def test_cortex_m4_verification_passes(tmp_path, pendulum_design):
    need(*M4)
    root = render_to(pendulum_design, tmp_path / "pendulum")
    rep = verify.verify(root, target="cortex-m4")
    # the CMake cross build is checked on its own below
    assert all(s.ok for s in rep.steps if s.name != "cortex-m4 cmake add_subdirectory"), \
        "\n".join(rep.lines())
    assert step(rep, "cortex-m4 vectors single (qemu)").ok
    assert step(rep, "cortex-m4 vectors double (qemu, soft double)").ok
    rounding = verify.fastmath_rounding("single", pendulum_design.n, pendulum_design.m)
    assert (f"(tolerance 0.0001, rounding {rounding:.3g} x scale)"
            in step(rep, "cortex-m4 fast-math single (qemu)").detail)
    assert rep.text is not None and rep.text > 0
    assert rep.elf_text > rep.text                 # the image holds libc too
    fns = {s.function: s for s in rep.stack}
    assert {"pendulum_ismpc_init", "pendulum_ismpc_step", "pendulum_ismpc_region",
            "pendulum_ismpc_surface"} <= set(fns)
    st = fns["pendulum_ismpc_step"]
    assert st.worst >= st.frame > 0 and st.chain[0] == "pendulum_ismpc_step"
    # the linked image adds libm (sqrtf) on top of the library's own chain
    assert all(s.image_worst is not None and s.image_worst >= s.worst for s in rep.stack)
    assert st.bounded
    assert rep.stack_bytes == max(s.image_worst for s in rep.stack)
    # the size-and-stack step fails when -fstack-usage and the disassembly disagree
    assert step(rep, "cortex-m4 size and stack").ok
    assert step(rep, "cortex-m4 nm prefix").ok
    assert any(line.startswith("  library size") for line in rep.lines())


@pytest.mark.slow
@pytest.mark.toolchain
def test_cortex_m4_firmware_cmake_build(tmp_path, pendulum_design):
    need(*M4, "cmake")
    root = render_to(pendulum_design, tmp_path / "pendulum")
    rep = verify.verify(root, target="cortex-m4")
    cm = step(rep, "cortex-m4 cmake add_subdirectory")
    assert cm.ok, cm.detail
    assert rep.ok


@pytest.mark.slow
@pytest.mark.toolchain
def test_cortex_m4_detects_corrupted_vectors(tmp_path, pendulum_design):
    need(*M4)
    root = render_to(pendulum_design, tmp_path / "pendulum")
    corrupt_vectors(root, "pendulum_ismpc")
    rep = verify.verify(root, target="cortex-m4")
    bad = step(rep, "cortex-m4 vectors double (qemu, soft double)")
    assert not rep.ok and not bad.ok
    assert "exit status" in bad.detail      # the mismatch came back through SYS_EXIT
    assert step(rep, "cortex-m4 vectors single (qemu)").ok


# ----------------------------------------------------------------------------- bench comparator

def test_casadi_comparator_matches_the_reference(pendulum_design, mimo_design):
    """The CasADi step of ismpc_gen.bench.codegen (the benchmark's baseline) must compute the
    same step as the NumPy reference, or its timings compare different work."""
    pytest.importorskip("casadi")
    from ismpc_gen.bench import codegen

    for design in (pendulum_design, mimo_design):
        assert codegen.casadi_agreement(design, steps=150) < 1e-12


@pytest.mark.slow
@pytest.mark.toolchain
def test_cortex_m4_fast_math_build_catches_a_folded_isfinite(tmp_path, pendulum_design):
    need(*M4)
    root = render_to(pendulum_design, tmp_path / "pendulum", precision="single")
    inject_isfinite(root / "c" / "pendulum_ismpc.c")
    rep = verify.verify(root, target="cortex-m4")
    assert step(rep, "cortex-m4 vectors single (qemu)").ok   # IEEE build: no symptom
    bad = step(rep, "cortex-m4 fast-math single (qemu)")
    assert not bad.ok and "exit status 1" in bad.detail
    assert re.search(r"status \d+, expected [24]\b", bad.detail), bad.detail


@pytest.mark.slow
@pytest.mark.toolchain
def test_cortex_m4_hang_times_out(tmp_path, pendulum_design):
    need(*M4)
    root = render_to(pendulum_design, tmp_path / "pendulum")
    test_c = root / "c" / "pendulum_ismpc_test.c"
    text, count = re.subn(r"(int\s+main\s*\(\s*void\s*\)\s*\{)",
                          r"\1\n    for (;;) {\n    }", test_c.read_text(encoding="utf-8"),
                          count=1)
    assert count == 1
    test_c.write_text(text, encoding="utf-8")
    rep = verify.verify(root, target="cortex-m4", qemu_timeout=3)
    hung = step(rep, "cortex-m4 vectors double (qemu, soft double)")
    assert not hung.ok and "no exit within 3 s" in hung.detail
    assert step(rep, "cortex-m4 vectors single (qemu)").ok


# ----------------------------------------------------------------------------- issue 12

def _reassociate_kx(source: Path) -> None:
    """Sum K_i xbar in reverse order (a reordering -ffast-math may choose), M_i xbar forwards."""
    text = source.read_text(encoding="utf-8")
    old = ("            for (k = 0; k < NXBAR; ++k) {\n"
           "                kx += k_K[slab][r][k] * xbar[k];\n"
           "                mx += k_M[slab][r][k] * xbar[k];\n"
           "            }\n")
    new = ("            for (k = 0; k < NXBAR; ++k) {\n"
           "                kx += k_K[slab][r][NXBAR - 1 - k] * xbar[NXBAR - 1 - k];\n"
           "                mx += k_M[slab][r][k] * xbar[k];\n"
           "            }\n")
    assert old in text
    source.write_text(text.replace(old, new), encoding="utf-8")


def _replay(r: verify.Rendering, exe: Path) -> subprocess.CompletedProcess:
    subprocess.run([shutil.which("gcc"), "-std=c99", "-O2", *r.includes, str(r.source),
                    str(r.test_program), "-o", str(exe), "-lm"], check=True, capture_output=True)
    return subprocess.run([str(exe)], capture_output=True, text=True, timeout=300)


@pytest.mark.toolchain
def test_fastmath_tolerance_is_derived_from_the_rounding_scale(tmp_path):
    """S_x = 0: the reference's s is exactly 0 on the u0 = 0 segments while its terms are not.
    A reassociated library (K xbar summed in reverse) gets s of the order of the rounding of u:
    the old absolute tolerance (1e-9 relative to max(|want|, 1)) fails, the derived
    2 gamma_k * scale passes, and a wrong constant still fails."""
    import conftest

    from ismpc_gen import reference, render

    need("gcc")
    d = conftest.build_exact_zero()
    vec = render.vectors(d)
    zeros = [st for seg in vec["segments"] for st in seg["steps"] if st["s"] == [0.0]]
    assert len(zeros) > 100 and max(st["scale"]["s"][0] for st in zeros) > 1e9
    root = render_to(d, tmp_path / "zero")
    r = verify.Rendering(root, "zero", "double")
    _reassociate_kx(r.source)
    rounding = verify.fastmath_rounding("double", d.n, d.m)
    k = reference.chain_length(d.n, d.m)
    assert rounding == pytest.approx(2 * k * 2.0 ** -53 / (1 - k * 2.0 ** -53))

    old = verify.loosened(r, tmp_path / "old", 1e-9)
    run = _replay(old, tmp_path / "old.exe")
    assert run.returncode == 1 and re.search(r"step \d+: s\[0\] = \S+, expected 0\n", run.stdout)

    new = verify.loosened(r, tmp_path / "new", rounding=rounding)
    run = _replay(new, tmp_path / "new.exe")
    assert run.returncode == 0, run.stdout[-2000:]
    assert re.search(r"rounding 3\.\d+e-15 x scale\), \S+ of the allowed: PASS", run.stdout)

    text = new.source.read_text(encoding="utf-8")
    head, tail = text.split("static const real_t k_K[NSLABS][NU][NXBAR] = {\n")
    first = re.search(r"-?\d+\.\d+(?:e[-+]?\d+)?", tail)[0]
    assert float(first) != 0.0
    tail = tail.replace(first, repr(float(first) * (1 + 1e-6)), 1)   # one gain, 1e-6 off
    new.source.write_text(head + "static const real_t k_K[NSLABS][NU][NXBAR] = {\n" + tail)
    run = _replay(new, tmp_path / "bad.exe")
    assert run.returncode == 1 and "FAIL" in run.stdout


@pytest.mark.slow
@pytest.mark.toolchain
def test_fastmath_step_passes_on_the_exact_zero_design(tmp_path):
    import conftest

    need("gcc")
    root = render_to(conftest.build_exact_zero(), tmp_path / "zero")
    rep = verify.verify(root, target="host", checks=["fastmath"], fuzz_steps=5_000)
    assert rep.ok, "\n".join(rep.lines())
    ran = [s for s in rep.steps if not s.skipped and s.name.startswith("fast-math")]
    assert ran and all("2 gamma_k" not in s.detail for s in ran)


@pytest.mark.toolchain
def test_misra_step_has_no_finding_outside_the_deviations(tmp_path, pendulum_design):
    need("gcc", "cppcheck")
    from ismpc_gen import design as design_mod

    for d in (pendulum_design, design_mod.load(ROOT / "generated" / "chua" / "design.json")):
        root = render_to(d, tmp_path / d.name)
        rep = verify.verify(root, target="host", checks=["misra"])
        (row,) = rep.steps
        assert row.ok and not row.skipped, row.detail
        assert "0 findings outside the Advisory deviations" in row.detail
        header = (root / "c" / f"{d.name}_ismpc.h").read_text()
        assert set(verify.misra_deviations(header)) == {"2.5", "8.9", "19.2"}
    # a Required finding (rule 17.7: an unused return value) fails the step
    src = root / "c" / "chua_ismpc.c"
    src.write_text(src.read_text().replace("    return margin;\n}",
                                           "    finite_real(margin);\n    return margin;\n}"))
    (row,) = verify.verify(root, target="host", checks=["misra"]).steps
    assert not row.ok and "rule 17.7 (not a listed deviation)" in row.detail, row.detail


def test_misra_verdict_needs_a_finding_and_the_declared_counts():
    declared = {"8.9": 2, "2.5": 1}
    ok, _ = verify.misra_verdict({"8.9": ["a.c:1", "a.c:2"], "2.5": ["a.h:3"]}, declared)
    assert ok
    assert not verify.misra_verdict({"8.9": ["a.c:1"] * 3, "2.5": []}, declared)[0]
    assert not verify.misra_verdict({"8.9": ["a.c:1"], "15.5": ["a.c:9"]}, declared)[0]
    ok, detail = verify.misra_verdict({}, declared)          # cppcheck bailed out
    assert not ok and "did not analyse" in detail
    out = "x/a.c:12:misra-c2012-17.7\nx/a.c:3:variableScope\nx/a.h:4:misra-c2012-2.5\n"
    assert verify.misra_findings(out) == {"17.7": ["a.c:12"], "2.5": ["a.h:4"]}


def _path_without(tmp_path: Path, *drop: str) -> str:
    """A PATH of symlinks to every program on PATH but those starting with ``drop``."""
    bin_dir = tmp_path / "bin"
    bin_dir.mkdir()
    for entry in os.environ["PATH"].split(os.pathsep):
        if not os.path.isdir(entry):
            continue
        for name in os.listdir(entry):
            full = os.path.join(entry, name)
            if name.startswith(drop) or (bin_dir / name).exists() or not os.access(full, os.X_OK):
                continue
            (bin_dir / name).symlink_to(full)
    return str(bin_dir)


@pytest.mark.toolchain
def test_verify_without_clang_skips_and_passes(tmp_path):
    """gcc alone: the clang, valgrind and cppcheck steps are SKIPPED naming their Debian
    packages, the exit status is 0; --require-all makes the missing clang an error."""
    need("gcc", "g++", "nm")
    root = tmp_path / "chua"
    for sub in ("c", "vectors"):
        shutil.copytree(ROOT / "generated" / "chua" / sub, root / sub)
    shutil.copy(ROOT / "generated" / "chua" / "design.json", root / "design.json")
    env = {**os.environ, "PATH": _path_without(tmp_path, "clang", "valgrind", "cppcheck"),
           "PYTHONPATH": str(ROOT)}
    cmd = [shutil.which("python") or "python", "-m", "ismpc_gen.cli", "verify", str(root),
           "--target", "host"]
    run = subprocess.run(cmd, capture_output=True, text=True, env=env, timeout=900)
    assert run.returncode == 0, run.stdout + run.stderr
    assert re.search(r"clang C99 strict\s+SKIPPED .*apt-get install clang\)", run.stdout)
    assert re.search(r"asan\+ubsan fuzz double \(clang\)\s+SKIPPED .*libclang-rt-dev",
                     run.stdout)
    assert re.search(r"valgrind memcheck\s+SKIPPED .*apt-get install valgrind", run.stdout)
    assert re.search(r"misra c:2012 \(cppcheck\)\s+SKIPPED .*apt-get install cppcheck",
                     run.stdout)
    assert re.search(r"vectors double \(gcc\)\s+ok", run.stdout)
    assert re.search(r"PASS \(\d+/\d+ steps, \d+ skipped\)", run.stdout)
    strict = subprocess.run(cmd + ["--require-all"], capture_output=True, text=True, env=env,
                            timeout=900)
    assert strict.returncode != 0 and "`clang` is not installed" in strict.stderr
