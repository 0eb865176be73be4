"""Atomic output: a generated directory is replaced whole, or not at all.

Files are written into a temporary sibling directory (a copy of the existing one, so files the
tool does not manage survive), then swapped into place by rename. A failure or Ctrl-C before the
swap leaves the existing directory byte-for-byte unchanged and removes the temporary one.
"""

from __future__ import annotations

import os
import shutil
import tempfile
from collections.abc import Iterable, Mapping
from pathlib import Path

from .backends import registry
from .errors import InputError

#: Folders the report writes (beside the rendered ones).
REPORT_DIRS = ("plots",)


def managed_dirs() -> tuple[str, ...]:
    """Every backend's output folders, the renderer's ``vectors/`` and the report's ``plots/``."""
    return registry.output_dirs() + REPORT_DIRS


#: Sub-directories whose content the tool owns: stale files there are removed on re-render.
MANAGED_DIRS = registry.LiveTuple(managed_dirs)


def write_tree(outdir: Path, files: Mapping[str, bytes], *,
               managed: Iterable[str] = MANAGED_DIRS) -> list[str]:
    """Write ``files`` (relative path -> bytes) into ``outdir`` atomically.

    Returns the sorted list of relative paths written.
    """
    outdir = Path(outdir)
    for rel in files:
        p = Path(rel)
        if p.is_absolute() or ".." in p.parts:
            raise InputError(f"refusing to write outside the output directory: {rel}")
    if outdir.exists() and not outdir.is_dir():
        raise InputError(f"{outdir} exists and is not a directory", field="-o")
    parent = outdir.resolve().parent
    parent.mkdir(parents=True, exist_ok=True)
    tmp = Path(tempfile.mkdtemp(prefix=f".{outdir.name}.tmp-", dir=parent))
    backup: Path | None = None
    try:
        if outdir.exists():
            shutil.copytree(outdir, tmp, dirs_exist_ok=True, symlinks=True)
            new = {Path(r) for r in files}
            # a managed sub-directory is replaced only when this write covers it (rendering
            # replaces c/, python/, vectors/; a report replaces plots/ and keeps the code)
            managed_set = set(managed) & {p.parts[0] for p in new if len(p.parts) > 1}
            for p in sorted(tmp.rglob("*")):
                rel = p.relative_to(tmp)
                if p.is_file() and rel.parts[0] in managed_set and rel not in new:
                    p.unlink()
        for rel, data in sorted(files.items()):
            target = tmp / rel
            target.parent.mkdir(parents=True, exist_ok=True)
            target.write_bytes(data)
        if outdir.exists():
            backup = Path(tempfile.mkdtemp(prefix=f".{outdir.name}.old-", dir=parent))
            os.rmdir(backup)
            os.rename(outdir, backup)
        os.rename(tmp, outdir)
        tmp = None  # type: ignore[assignment]
    finally:
        if tmp is not None and Path(tmp).exists():
            shutil.rmtree(tmp, ignore_errors=True)
        if backup is not None:
            if outdir.exists():
                shutil.rmtree(backup, ignore_errors=True)
            else:  # swap failed half-way: put the old directory back
                os.rename(backup, outdir)
    return sorted(files)
