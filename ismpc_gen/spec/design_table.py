"""The ``[design]`` table of a spec: every option checked against :mod:`ismpc_gen.options`
(numbers, ``bounds``, choices, flags, counts, the per-slab ``offsets``); a mixin of
:class:`~ismpc_gen.spec.Validator`."""

from __future__ import annotations

import math

from .. import options as _opt
from ..cells import cell_cuts, holds_origin
from ..errors import SpecError, did_you_mean
from .keys import _DESIGN_CHOICES, _DESIGN_NUMBERS, DESIGN_KEYS
from .records import DesignOptions


def _is_number(v: object) -> bool:
    return isinstance(v, (int, float)) and not isinstance(v, bool)


class _DesignSection:
    """The ``[design]`` checks of :class:`~ismpc_gen.spec.Validator` (they use its ``d`` and
    :meth:`~ismpc_gen.spec.Validator.table`)."""

    def design_options(self) -> DesignOptions:
        des = self.table("design", required=False)
        extra = sorted(set(des) - DESIGN_KEYS)
        if extra:
            raise SpecError(f"unknown key {extra[0]!r}", field="design",
                            hint=did_you_mean(extra[0], DESIGN_KEYS, known="Known keys"))
        kw: dict = {}
        for key in sorted(_DESIGN_NUMBERS & set(des)):
            v = des[key]
            if not _is_number(v) or not math.isfinite(v):
                raise SpecError(f"must be a finite number, got {v!r}", field=f"design.{key}")
            check = _opt.BY_NAME[key].check
            if check == "positive" and not v > 0:
                raise SpecError(f"must be positive, got {v!r}", field=f"design.{key}")
            if check == "nonnegative" and v < 0:
                raise SpecError(f"must be >= 0, got {v!r}", field=f"design.{key}")
            if check == "unit" and not 0 < v <= 1:
                raise SpecError(f"must be in (0, 1], got {v!r}", field=f"design.{key}")
            kw[key] = float(v)
        if "bounds" in des:
            b = des["bounds"]
            if isinstance(b, str):
                if b not in _opt.BOUNDS_WORDS:
                    words = ", ".join(f'"{w}"' for w in _opt.BOUNDS_WORDS)
                    raise SpecError(f"must be {words} or a table "
                                    f"{{ eps_f0, eps_f, eps_g }}, got {b!r}", field="design.bounds")
                kw["bounds"] = b
            elif isinstance(b, dict):
                keys = ("eps_f0", "eps_f", "eps_g")
                for key in b:
                    if key not in keys:
                        raise SpecError(f"unknown key {key!r} (expected eps_f0, eps_f, eps_g)",
                                        field="design.bounds",
                                        hint=did_you_mean(key, keys, known="Known keys"))
                vals = []
                for key in keys:
                    if key not in b:
                        raise SpecError("missing", field=f"design.bounds.{key}")
                    v = b[key]
                    if not _is_number(v) or not math.isfinite(v) or v < 0:
                        raise SpecError(f"must be a finite number >= 0, got {v!r}",
                                        field=f"design.bounds.{key}")
                    vals.append(float(v))
                kw["bounds"] = _opt.EXPLICIT
                kw["eps"] = tuple(vals)
            else:
                raise SpecError("must be a string or a table", field="design.bounds")
        for key, allowed in sorted(_DESIGN_CHOICES.items()):
            if key in des:
                if des[key] not in allowed:
                    choices = " or ".join(f'"{a}"' for a in allowed)
                    raise SpecError(f"must be {choices}, got {des[key]!r}", field=f"design.{key}")
                kw[key] = des[key]
        for key in _opt.names("bool"):
            if key in des:
                if not isinstance(des[key], bool):
                    raise SpecError("must be true or false", field=f"design.{key}")
                kw[key] = des[key]
        for key in _opt.names("count"):
            if key in des:
                r = des[key]
                if not isinstance(r, int) or isinstance(r, bool) or not 0 <= r <= _opt.MAX_COUNT:
                    raise SpecError(f"must be a whole number from 0 to {_opt.MAX_COUNT}, "
                                    f"got {r!r}",
                                    field=f"design.{key}")
                kw[key] = r
        if "offsets" in des:
            kw["offsets"] = des["offsets"]
        if "region_objective" in des:
            ro = des["region_objective"]
            names = list(self.d.get("states") or []) + list(self.d.get("inputs") or [])
            if ro not in names:
                raise SpecError(f"must name a state or input, got {ro!r}",
                                field="design.region_objective",
                                hint="Valid names: " + ", ".join(map(str, names)))
            kw["region_objective"] = ro
        kw["given"] = tuple(sorted(des))
        return DesignOptions(**kw)

    def offsets(self, raw, n_slabs: int, m: int, bps, directions=()):
        """``design.offsets``: one per slab (per cell, row-major, for a partition into
        cells), the origin slab's (cell's) 0."""
        field = "design.offsets"
        if not isinstance(raw, list):
            raise SpecError("must be a list with one entry per slab", field=field)
        if len(raw) != n_slabs:
            raise SpecError(f"has {len(raw)} entries for {n_slabs} slabs", field=field)
        out = []
        for k, v in enumerate(raw):
            f = f"{field}[{k}]"
            if m == 1 and _is_number(v):
                vec = [v]
            elif isinstance(v, list):
                vec = v
            else:
                raise SpecError(f"must be a list of {m} numbers (one per input)", field=f)
            if len(vec) != m:
                raise SpecError(f"has {len(vec)} values for {m} inputs", field=f)
            for x in vec:
                if not _is_number(x) or not math.isfinite(x):
                    raise SpecError(f"{x!r} is not a finite number", field=f)
            kt, cuts = cell_cuts(directions, k) if directions else (k, ())
            if holds_origin(bps[kt], bps[kt + 1], cuts) and any(x != 0 for x in vec):
                raise SpecError("the origin slab's offset must be 0 (D_0 = 0)", field=f)
            out.append(tuple(float(x) for x in vec))
        return tuple(out)
