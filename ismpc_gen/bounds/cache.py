"""The per-slab cache of sup and pair results, keyed by their content."""

from __future__ import annotations

import hashlib
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import sympy as sp

from ..model import Palm, Slab
from . import records
from .records import Bracket
from .tasks import unwrap

CACHE_VERSION = 1        # bump when a sup's algorithm changes (stale disk entries then miss)
CACHE_ENV = "ISMPC_GEN_CACHE_DIR"


def floats_of(a) -> list:
    return np.asarray(a, dtype=float).ravel().tolist()


def palm_content(palm: Palm) -> list:
    """What every sup of a PALM depends on besides its slab: the dynamics (parameters
    substituted), the symbols in order, the box and theta."""
    return [sp.srepr(palm.f), sp.srepr(tuple(palm.symbols)), floats_of(palm.lower),
            floats_of(palm.upper), floats_of(palm.theta)]


def _slab_content(slab: Slab) -> list:
    """The slab as its sups see it (not its index: the same slab anywhere in the partition)."""
    return [float(slab.lower), float(slab.upper), floats_of(slab.theta),
            floats_of(slab.operating_point), bool(slab.contains_origin), floats_of(slab.A),
            list(np.shape(slab.A)), floats_of(slab.B), list(np.shape(slab.B)),
            floats_of(slab.C)] + ([[[int(j), float(a), float(b)] for j, a, b in slab.cuts]]
                                  if slab.cuts else [])


def _budget() -> list:
    """The module constants a sup's result depends on (read at call time)."""
    r = records
    return [r.SEED, r.RANDOM_STARTS, r.ASPECT, r.MAX_SPLITS, r.PAIR_SPLITS, r.SCREEN_POINTS,
            r.IPOPT_STARTS, r.TINY_BOX]


def _digest(content: list) -> str:
    import json

    return hashlib.sha256(json.dumps(content, separators=(",", ":")).encode()).hexdigest()


def sup_identity(palm_content: list, slab: Slab, kind: str, tol: float, mode: str,
                  extra: list | None = None) -> tuple[str, int]:
    """``(cache key, seed)`` of one sup task, both from its content: the seed is what the
    multistart's random points are drawn with, so a slab gets the same points (and floats)
    wherever it sits in the partition, and a cached result is exactly a fresh run's."""
    content = [palm_content, _slab_content(slab), kind, float(tol), mode, _budget(),
               extra or []]
    h = _digest(content)
    return _digest([CACHE_VERSION, h]), int(h[:15], 16)


def _encode(kind: str, result: tuple):
    """A cached task result as plain JSON data (floats round-trip exactly through repr)."""
    if kind == "pair":
        pair = result[0]
        return {"pair": None if pair is None else [float(pair[0]), float(pair[1]),
                                                   float(pair[2]), int(pair[3])]}
    br, pts, singular = result
    return {"bracket": {"lower": br.lower, "upper": br.upper,
                        "argmax": None if br.argmax is None else list(br.argmax),
                        "seconds": br.seconds, "evaluations": br.evaluations,
                        "boxes": br.boxes, "converged": br.converged},
            "points": [np.asarray(p, dtype=float).tolist() for p in pts],
            "singular": None if singular is None else list(singular)}


def _decode(kind: str, data) -> tuple:
    """The inverse of :func:`_encode`: the tuple ``unwrap`` returns for the task."""
    if kind == "pair":
        p = data["pair"]
        return (None if p is None else (float(p[0]), float(p[1]), float(p[2]), int(p[3])),)
    b = data["bracket"]
    br = Bracket(float(b["lower"]), float(b["upper"]),
                 None if b["argmax"] is None else tuple(float(v) for v in b["argmax"]),
                 float(b["seconds"]), int(b["evaluations"]), int(b["boxes"]),
                 bool(b["converged"]))
    pts = [np.array(p, dtype=float) for p in data["points"]]
    sg = data["singular"]
    return br, pts, None if sg is None else tuple(float(v) for v in sg)


class BoundsCache:
    """Results of the per-slab sup tasks, keyed by their content (see :func:`compute_bounds`).

    A key is a sha256 of what the task's result depends on: the dynamics (SymPy ``srepr`` of
    ``palm.f``, parameters substituted), the symbols in order, the box, theta, the slab's
    sigma_lo/sigma_hi, operating point and A, B, C, the mode, the tolerance, the kind of sup
    ("ratio", "abs" or "pair", the latter with its weight, maxima and known points) and the
    module's budget constants. The slab's index is not part of it, so a refined partition finds
    its unchanged slabs. Values: the bracket and candidate points of a sup, or a slab's pair.

    In memory (a dict, the oldest entries dropped beyond ``max_entries``; 0 keeps nothing);
    with ``directory``, also one JSON file per key there (written atomically: a temporary file
    renamed), read on a miss in memory. ``hits`` and ``misses`` count the lookups.
    """

    def __init__(self, directory=None, *, max_entries: int = 10_000):
        import threading
        from pathlib import Path

        self.directory = None if directory is None else Path(directory)
        if self.directory is not None:
            self.directory.mkdir(parents=True, exist_ok=True)
        self.max_entries = int(max_entries)
        self._mem: dict[str, tuple[str, dict]] = {}
        self._lock = threading.Lock()
        self.hits = 0
        self.misses = 0

    def __len__(self) -> int:
        return len(self._mem)

    def clear(self) -> None:
        """Forget the in-memory entries and the counts (files on disk stay)."""
        with self._lock:
            self._mem.clear()
            self.hits = self.misses = 0

    def _path(self, key: str):
        return self.directory / f"{key}.json"

    def get(self, key: str, kind: str) -> tuple | None:
        """The cached result of a task (as :func:`unwrap` returns it), or None (a miss)."""
        import json

        with self._lock:
            ent = self._mem.get(key)
        if ent is None and self.directory is not None:
            try:
                data = json.loads(self._path(key).read_text())
                if data.get("key") == key and data.get("kind") == kind:
                    ent = (kind, data["result"])
                    self._remember(key, ent)
            except (OSError, ValueError, KeyError, TypeError):
                ent = None                      # absent or unreadable: recompute
        with self._lock:
            if ent is None or ent[0] != kind:
                self.misses += 1
                return None
            self.hits += 1
        return _decode(kind, ent[1])

    def _remember(self, key: str, ent: tuple[str, dict]) -> None:
        if self.max_entries <= 0:
            return
        with self._lock:
            self._mem[key] = ent
            while len(self._mem) > self.max_entries:
                self._mem.pop(next(iter(self._mem)))

    def put(self, key: str, kind: str, result: tuple) -> None:
        """Store a task's result (the tuple :func:`unwrap` returns)."""
        import json
        import os
        import tempfile

        ent = (kind, _encode(kind, result))
        self._remember(key, ent)
        if self.directory is None:
            return
        text = json.dumps({"key": key, "kind": kind, "version": CACHE_VERSION,
                           "result": ent[1]})
        try:
            fd, tmp = tempfile.mkstemp(dir=self.directory, prefix=".tmp-", suffix=".part")
        except OSError:         # a directory that cannot be written: memory only
            return
        try:
            with os.fdopen(fd, "w") as fh:
                fh.write(text)
            os.replace(tmp, self._path(key))
        except BaseException as exc:
            try:
                os.unlink(tmp)
            except OSError:
                pass
            if not isinstance(exc, OSError):
                raise


_DEFAULT_CACHE = BoundsCache()
_DISK_CACHES: dict = {}


def default_directory() -> Path | None:
    """The directory of the default cache (read at each call), or None (memory only):

    - ``$ISMPC_GEN_CACHE_DIR`` when set and not empty; set to the empty string, no directory
      (the opt-out: nothing is kept between processes);
    - else the user's cache directory (XDG base directories): ``$XDG_CACHE_HOME/ismpc-gen/
      bounds`` or ``~/.cache/ismpc-gen/bounds``;
    - else (no home directory), and under a running pytest (``PYTEST_CURRENT_TEST``, so that a
      test never writes to the user's cache unless it sets the variable), none.
    """
    import os

    d = os.environ.get(CACHE_ENV)
    if d is not None:
        return Path(d) if d else None
    if os.environ.get("PYTEST_CURRENT_TEST"):
        return None
    base = os.environ.get("XDG_CACHE_HOME")
    if not base or not os.path.isabs(base):
        try:
            base = str(Path.home() / ".cache")
        except (RuntimeError, KeyError):    # no home directory
            return None
    return Path(base) / "ismpc-gen" / "bounds"


def default_cache() -> BoundsCache:
    """The process-wide cache ``compute_bounds`` uses when given none: in memory, backed by
    :func:`default_directory` (one JSON file per finished sup, shared by later processes: an
    interrupted run resumes from it). A directory that cannot be created leaves the cache in
    memory."""
    d = default_directory()
    if d is None:
        return _DEFAULT_CACHE
    key = str(d)
    c = _DISK_CACHES.get(key)
    if c is None:
        try:
            c = BoundsCache(d)
        except OSError:
            return _DEFAULT_CACHE
        _DISK_CACHES[key] = c
    return c


def cache_location(cache: BoundsCache | None = None) -> str:
    """Where ``cache`` (default: :func:`default_cache`) keeps its entries, for messages."""
    c = default_cache() if cache is None else cache
    if c.directory is None:
        return "this process's memory" if c.max_entries > 0 else "nowhere (caching disabled)"
    return str(c.directory)


def cached_map(ex_factory, fn, tasks: list, keys: list, kinds: list,
                cache: BoundsCache) -> tuple:
    """Results of ``fn`` over ``tasks`` in order (as :func:`unwrap` returns them): the cached
    ones from ``cache``, the others run on the executor ``ex_factory(count)`` and stored.
    Returns ``(lazy results, executor, number of cached ones)``; the results' generator has
    a ``cached`` attribute, which of the tasks were found in the cache.

    With a disk cache and a local pool, each task to run carries the directory and its key
    (``Stored``), so that the worker stores its result the moment it finishes (a run
    interrupted while later tasks are still running keeps every finished one, whatever order
    they finish in); the results are stored here as well, when read."""
    from ..executor import LocalExecutor

    found = [cache.get(k, kd) for k, kd in zip(keys, kinds)]
    todo = [t for t, r in zip(tasks, found) if r is None]
    ex = ex_factory(len(todo))
    if cache.directory is not None and isinstance(ex, LocalExecutor):
        # (a serial run stores each result before the next starts; a remote worker may not
        # see this directory)
        todo_keys = [(k, kd) for (k, kd), r in zip(zip(keys, kinds), found) if r is None]
        todo = [Stored(t, str(cache.directory), k, kd) for t, (k, kd) in zip(todo, todo_keys)]
        fn = _StoringCall(fn)
    fresh = iter(ex.map(fn, todo))

    def gen():
        for k, kd, r in zip(keys, kinds, found):
            if r is None:
                r = unwrap(next(fresh))
                cache.put(k, kd, r)
            yield r

    return _Results(gen(), [r is not None for r in found]), ex, sum(r is not None for r in found)


class _Results:
    """An iterator of task results with ``cached``: which came from the cache."""

    def __init__(self, it, cached: list):
        self._it, self.cached = it, cached

    def __iter__(self):
        return self

    def __next__(self):
        return next(self._it)


@dataclass(frozen=True)
class Stored:
    """A task and where its worker stores its result: a cache directory and the key."""

    task: object
    directory: str
    key: str
    kind: str


@dataclass(frozen=True)
class _StoringCall:
    """``fn`` on a :class:`Stored` task, its result written to the task's cache directory
    (best effort: a worker that cannot write there, e.g. on another machine, only returns it).
    Picklable (``fn`` by reference)."""

    fn: object

    def __call__(self, item: Stored):
        out = self.fn(item.task)
        if out[0] != "error":
            try:
                BoundsCache(item.directory, max_entries=0).put(item.key, item.kind, out[1:])
            except OSError:
                pass
        return out
