"""The code commands: ``render``, ``check`` (``--redesign``: designed again from the spec
text a design.json carries) and ``verify``."""

from __future__ import annotations

import json
import sys
from pathlib import Path

from ..errors import InputError
from ..progress import Progress
from .console import _err, emit_json, emits_json
from .inputs import _check_output, _design_dir, _load_design
from .stages import _design_from_spec, _render_files, _report_files


@emits_json
def cmd_render(args, progress: Progress) -> int:
    from ..output import write_tree

    _check_output(args.output)
    design = _load_design(args.design)
    outdir = Path(args.output)
    written = write_tree(outdir, _render_files(design, args.precision))
    if args.json:
        emit_json({"output": str(outdir), "files": written})
    elif not args.quiet:
        print(f"{design.name}: rendered {len(written)} files into {outdir}/")
    return 0


def _redesign_diffs(d: Path, progress: Progress) -> list[str]:
    """``check --redesign``: design again from the spec text ``d/design.json`` carries, render
    and report as ``design`` does, and name every file of ``d`` (but timings.md) that differs
    (for design.json, its first differing fields)."""
    import tempfile

    from .. import design as design_mod
    from ..derived import leaves
    from ..render import rendered_precision

    old = design_mod.load(d / "design.json")
    text = design_mod.lookup_or(old.data, "system.spec")
    if not isinstance(text, str):
        raise InputError(f"{d}/design.json carries no spec text", field="check --redesign",
                         hint="Regenerate it with `ismpc-gen design`")
    with tempfile.TemporaryDirectory() as tmp:
        spec = Path(tmp) / f"{old.name}.toml"
        spec.write_text(text, encoding="utf-8")
        new, _, _ = _design_from_spec(str(spec), progress)
        files = _render_files(new, rendered_precision(d, old.name))
        if (d / "report.md").exists():
            files.update(_report_files(new, progress, code=files))
    have = {p.relative_to(d).as_posix() for p in d.rglob("*")
            if p.is_file() and "__pycache__" not in p.parts}
    out = []
    for rel in sorted((set(files) | have) - {"timings.md"}):
        if rel not in files or rel not in have:
            out.append(f"{d}/{rel}: {'only in the committed tree' if rel in have else 'new'}")
        elif (d / rel).read_bytes() != files[rel]:
            out.append(f"{d}/{rel}: differs")
            if rel == "design.json":
                a = dict(leaves(old.data))
                b = dict(leaves(json.loads(files[rel])))
                fields = [k for k in sorted(set(a) | set(b)) if a.get(k) != b.get(k)]
                out += [f"  {k}: {a.get(k)!r} -> {b.get(k)!r}" for k in fields[:10]]
                if len(fields) > 10:
                    out.append(f"  ... {len(fields) - 10} more fields")
    return out


def cmd_check(args, progress: Progress) -> int:
    from ..render import check

    dirs = [_design_dir(d) for d in (args.dirs or ["generated"])]
    targets = []
    for d in dirs:
        if (d / "design.json").exists():
            targets.append(d)
        elif d.is_dir():
            targets += sorted(p.parent for p in d.glob("*/design.json"))
        else:
            raise InputError(f"{d} is not a directory", field="check",
                             hint="Give a generated directory, its design.json, or a folder "
                             "of generated directories")
    if not targets:
        raise InputError(f"no design.json under {', '.join(map(str, dirs))}", field="check")
    dirty = 0
    for d in targets:
        _load_design(str(d))
        diffs = _redesign_diffs(d, progress) if args.redesign else check(d)
        if diffs:
            dirty += 1
            for chunk in diffs:
                sys.stdout.write(chunk if chunk.endswith("\n") else chunk + "\n")
        if not args.quiet:
            print(f"{d}: {'differs' if diffs else 'up to date'}", file=sys.stderr)
    if dirty and args.redesign:
        _err(f"{dirty} design{'' if dirty == 1 else 's'} not reproduced by a fresh design on "
             "this machine; check the dependency versions against constraints.txt "
             "(`pip install -c constraints.txt .`) and the numerics pin (docs: determinism)")
        return 1
    if dirty:
        _err(f"{dirty} generated director{'y' if dirty == 1 else 'ies'} out of date; "
             "Consider `ismpc-gen render DIR/design.json -o DIR` or `pytest --update-golden`")
        return 1
    return 0


def cmd_verify(args, progress: Progress) -> int:
    from ..verify import verify

    d = _design_dir(args.dir)
    _load_design(str(d))
    rep = verify(d, target=args.target, progress=progress,
                 require_all=getattr(args, "require_all", False))
    for line in rep.lines():
        print(line)
    return 0 if rep.ok else 1
