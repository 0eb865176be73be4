"""What a command reads, checked before any work: an output path that can be written, a design
given as its directory or as its design.json (its certificate re-checked), a spec with the
command's overrides."""

from __future__ import annotations

from pathlib import Path

from ..errors import InputError, IsmpcError
from .console import _err, _why


def _check_output(path: str | None, *, field: str = "-o", kind: str = "directory") -> None:
    """Fail at once (exit 2, naming the path) when ``path`` cannot be written.

    ``kind`` is ``"directory"`` (the path is, or will be created as, a directory) or ``"file"``.
    The nearest existing ancestor must be a directory in which a scratch directory can be
    created (it is removed again); nothing else is created.
    """
    import tempfile

    if path is None:
        return
    p = Path(path)
    if kind == "directory" and p.exists() and not p.is_dir():
        raise InputError(f"{p} exists and is not a directory", field=field,
                         hint="Give a directory (it is created if missing)")
    if kind == "file" and p.is_dir():
        raise InputError(f"{p} is a directory", field=field, hint="Give a file name")
    anc = p.absolute().parent if kind == "file" else p.absolute()
    while not anc.exists():
        anc = anc.parent
    if not anc.is_dir():
        raise InputError(f"cannot write {p}: {anc} is a file, not a directory", field=field,
                         hint="Consider another path")
    try:
        Path(tempfile.mkdtemp(prefix=".ismpc-gen-probe-", dir=anc)).rmdir()
    except OSError as exc:
        raise InputError(f"cannot write {p}: {anc} is not writable ({exc.strerror})",
                         field=field, hint="Consider another path") from None


def _design_dir(path: str) -> Path:
    """The directory of a design given as its directory or as its design.json."""
    p = Path(path)
    return p.parent if p.suffix == ".json" or p.is_file() else p


def _palm(spec_src: str, refine: int | None = None, budget: float | None = None):
    """Load, validate and linearise a spec (:func:`_spec`)."""
    from ..model import build_palm

    return build_palm(_spec(spec_src, refine, budget))


def _spec(spec_src: str, refine: int | None = None, budget: float | None = None):
    """Load and validate a spec; ``refine`` overrides design.refine_limit and ``budget``
    design.budget."""
    from dataclasses import replace

    from ..spec import load_spec

    spec = load_spec(spec_src)
    if refine is not None:
        spec = replace(spec, design=replace(spec.design, refine_limit=refine))
    if budget is not None:
        if not budget >= 0:
            raise InputError(f"must be >= 0, got {budget}", field="--budget")
        spec = replace(spec, design=replace(spec.design, budget=float(budget)))
    return spec


def _load_design(path: str, *, certified: bool = True):
    from .. import design as design_mod

    d = design_mod.load(path)  # validates schema, shapes and numbers first
    if certified:
        try:
            _require_certificate(d)
        except IsmpcError:
            raise
        except design_mod.MALFORMED as exc:
            raise design_mod.malformed(exc) from None
    return d


def _require_certificate(d) -> None:
    from ..derived import check_record
    from ..errors import DesignFileError

    checks = check_record(d.data)
    bad = [c for c in checks if not c.ok]
    if bad:
        raise DesignFileError(f"certificate does not hold: {_why(bad[0])}", field="design.json",
                              hint="Consider regenerating it with `ismpc-gen design`")
    from ..certify import PAIR_BY_PROOF

    # a pair only certify's proof settles needs no action here (certify runs the proof)
    warned = sorted({c.warning for c in checks if getattr(c, "warning", None)
                     and c.warning != PAIR_BY_PROOF})
    # "<mode> eps do not bound the PALM error on slab i (...)": one line for all the slabs,
    # with what to do (the verdict below says what the certificate covers)
    slabs = sorted({c.slab for c in checks if getattr(c, "warning", None)
                    and " eps do not bound the PALM error on slab " in c.warning})
    warned = [w for w in warned if " eps do not bound the PALM error on slab " not in w]
    if slabs:
        mode = d.bounds.mode or "the given"
        warned.append(f"the {mode} eps do not bound the PALM error on slab"
                      f"{'s' if len(slabs) > 1 else ''} {', '.join(map(str, slabs))}: the "
                      "certificate covers those eps, not the plant. For a design certified for "
                      'the plant, design with [design] bounds = "certified"; `ismpc-gen certify '
                      "DIR --verbose` shows each slab's numbers")
    for w in warned:
        _err(f"warning: {w}")
    from .. import verdict as verdict_mod

    v = verdict_mod.decide(d.data, checks)          # no interval proof here: see `certify`
    _err(f"verdict: {v.value} ({d.name}; the eps proof is `ismpc-gen certify`'s)")
