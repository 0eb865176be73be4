"""Where independent work items run: in this process, a local process pool, or a Dask cluster.

The interface is one method, ``map(fn, items)``: apply ``fn`` to every item and return the
results **in the order of the items**, whatever order they finish in. Callers rely on that
order (and on ``fn`` being a pure function of its item) for results that do not depend on the
executor: a parallel or remote run gives the same floats as a serial one. Every parallel stage
goes through it: the per-sup brackets of the bounds stage (:func:`ismpc_gen.bounds.compute_bounds`)
and the Monte Carlo (:func:`ismpc_gen.montecarlo.run`).

Contract for ``fn`` and the items, so that any engine can run them:

- ``fn`` is a module-level function (picklable by reference);
- every item and every result is picklable with the standard :mod:`pickle` (plain Python,
  NumPy arrays, frozen dataclasses; no open solvers, no C extension handles: those are built
  inside ``fn``, typically cached per process);
- ``fn`` does not rely on state shared with the caller or with other items (randomness is
  seeded from the item's content, never per worker).

Progress reports
----------------
A running item may call :func:`report` with a small dict (e.g. the bounds stage's branch and
bound: its slab, sup, bracket and boxes per second, once a second). In the parent the innermost
:func:`listening` callable receives them, from a serial run directly and from a
:class:`LocalExecutor`'s workers through a queue the pool is started with; a Dask worker's
reports are dropped. Reports never change a result.

Engines
-------
:class:`SerialExecutor`
    This process, one item after the other (``workers = 1``).
:class:`LocalExecutor`
    A ``concurrent.futures.ProcessPoolExecutor`` with the ``forkserver`` start method (where
    available): the parent may hold threads (BLAS, CasADi), which make a plain ``fork`` unsafe,
    and a ``spawn`` re-imports every module per worker. As with any ``multiprocessing`` start
    method other than ``fork``, a script that calls into a pool must guard its entry point with
    ``if __name__ == "__main__":``.
:class:`DaskExecutor`
    A ``dask.distributed`` cluster, by scheduler address (``ismpc-gen design --scheduler
    tcp://HOST:8786``) or an existing ``Client``; the optional extra ``pip install
    "ismpc-gen[dask]"``, imported only when used. Every worker needs the same ``ismpc-gen``
    (and dependency versions) as the caller: checked on connection.

Adding an engine
----------------
Implement two methods (no base class needed: :class:`Executor` is a structural protocol):

``map(fn, items) -> Iterator``
    ``fn(item)`` for every item, yielded **in item order**; an exception raised by ``fn`` is
    re-raised when its result is reached. Ship ``fn`` and the items with :mod:`pickle` (or
    cloudpickle), run them anywhere, return the results in order.
``close() -> None``
    Release what the engine started (processes, connections); idempotent.

Optionally a ``workers`` attribute (parallel slots; reported, and used to size Monte Carlo
chunks). For example::

    class ThreadExecutor:                     # the smallest engine: a thread pool
        workers = 4

        def __init__(self):
            self._pool = concurrent.futures.ThreadPoolExecutor(self.workers)

        def map(self, fn, items):
            return self._pool.map(fn, list(items))

        def close(self):
            self._pool.shutdown()

Pass it explicitly (``compute_bounds(palm, executor=ex)``, ``montecarlo.run(d, executor=ex)``)
or install it for a whole block with :func:`using`, which every :func:`make_executor` call in
the block (the design search's re-runs of the bounds stage included) then returns.

:func:`make_executor` (what ``compute_bounds(workers=N)`` uses) hands out one
:func:`shared_executor` per worker count: the pool is started on first use and kept until the
interpreter exits, so repeated calls (tests, the design search's refinements, benchmarks) pay
the start-up of its processes once.
"""

from __future__ import annotations

import atexit
import collections
import contextlib
import contextvars
import multiprocessing
import os
import threading
from collections.abc import Callable, Iterable, Iterator, Sequence
from concurrent.futures import ProcessPoolExecutor
from typing import Any, Protocol, runtime_checkable

from .errors import InputError, ToolchainError


class MissingExtraError(ToolchainError, ImportError):
    """An optional dependency is not installed; the message names the ``pip install`` line."""


def require_extra(module: str, extra: str, what: str):
    """Import ``module`` or raise :class:`MissingExtraError` naming ``ismpc-gen[extra]``.

    Parameters
    ----------
    module : str
        The module to import, e.g. ``"dask.distributed"``.
    extra : str
        The optional extra of ismpc-gen that installs it, e.g. ``"dask"``.
    what : str
        What needs it, for the message (e.g. ``"--scheduler"``).
    """
    import importlib

    try:
        return importlib.import_module(module)
    except ImportError as exc:
        raise MissingExtraError(
            f"{what} needs the optional package {module.split('.')[0]!r}, which is not "
            f"installed ({exc})",
            hint=f'Install it with: pip install "ismpc-gen[{extra}]"') from exc


@runtime_checkable
class Executor(Protocol):
    """Runs ``fn`` over items; results in item order (see the module docstring)."""

    def map(self, fn: Callable[[Any], Any], items: Iterable[Any]) -> Iterator[Any]:
        """Results of ``fn(item)``, in the order of ``items`` (lazily, as they complete)."""
        ...

    def close(self) -> None:
        """Release the engine's resources (worker processes); idempotent."""
        ...


class SerialExecutor:
    """Runs every item in this process, one after the other (``workers = 1``)."""

    workers = 1

    def map(self, fn: Callable[[Any], Any], items: Iterable[Any]) -> Iterator[Any]:
        return (fn(item) for item in items)

    def close(self) -> None:
        pass

    def __enter__(self) -> SerialExecutor:
        return self

    def __exit__(self, *exc) -> None:
        self.close()


def default_workers() -> int:
    """All cores of this machine (``os.cpu_count()``; 1 when unknown)."""
    return max(1, os.cpu_count() or 1)


def _start_method() -> str:
    methods = multiprocessing.get_all_start_methods()
    return "forkserver" if "forkserver" in methods else "spawn"


# ----------------------------------------------------------------------------- reports

_CHANNEL: Any = None          # in a pool worker: the queue to its parent (see report)
_LISTENERS: list = []         # in the parent: the report listeners, innermost last
_LISTEN_LOCK = threading.Lock()


def report(event: dict) -> None:
    """A progress report of a running item (a small dict of plain values), for the parent.

    In a :class:`LocalExecutor` worker it is queued to the parent, where a thread hands it to
    the innermost :func:`listening` callable; in the parent itself (a serial run) it goes to
    that callable directly; with no listener, or on a Dask worker, it is dropped. Never
    raises, never blocks (a full queue drops the report): reports are advisory, results do
    not depend on them.
    """
    ch = _CHANNEL
    if ch is not None:
        try:
            ch.put_nowait(event)
        except Exception:  # noqa: BLE001 - a full or closed queue: drop the report
            pass
        return
    _dispatch(event)


def _dispatch(event) -> None:
    with _LISTEN_LOCK:
        fn = _LISTENERS[-1] if _LISTENERS else None
    if fn is not None:
        try:
            fn(event)
        except Exception:  # noqa: BLE001 - a broken listener must not stop the work
            pass


@contextlib.contextmanager
def listening(fn: Callable[[dict], None]) -> Iterator[None]:
    """Within the block, :func:`report` calls from this process and from the local pools'
    workers go to ``fn`` (from the pool's reader thread: ``fn`` must be thread-safe)."""
    with _LISTEN_LOCK:
        _LISTENERS.append(fn)
    try:
        yield
    finally:
        with _LISTEN_LOCK:
            _LISTENERS.remove(fn)


def _init_worker(channel) -> None:
    global _CHANNEL
    _CHANNEL = channel


def _drain(channel) -> None:
    """The parent's reader of a pool's reports (a daemon thread, ended by a None)."""
    while True:
        try:
            event = channel.get()
        except Exception:  # noqa: BLE001 - the queue closed (interpreter exit): stop reading
            return
        if event is None:
            return
        _dispatch(event)


class LocalExecutor:
    """A pool of ``workers`` local processes (started lazily, on the first ``map``).

    ``preload``: modules the forkserver imports once, so that each worker starts as a cheap
    fork with them already imported (ignored by other start methods). The workers'
    :func:`report` calls reach the parent's :func:`listening` callable through a queue.
    """

    def __init__(self, workers: int | None = None, *, preload: Sequence[str] = ()):
        self.workers = default_workers() if workers is None else int(workers)
        if self.workers < 1:
            raise ValueError(f"workers must be >= 1, got {workers}")
        self.preload = tuple(preload)
        self._pool: ProcessPoolExecutor | None = None
        self._channel: Any = None

    def _stop_channel(self) -> None:
        if self._channel is not None:
            try:
                self._channel.put_nowait(None)
            except Exception:  # noqa: BLE001 - already closed
                pass
            self._channel = None

    def _ensure(self) -> ProcessPoolExecutor:
        if self._pool is not None and getattr(self._pool, "_broken", False):
            self._pool.shutdown(wait=False, cancel_futures=True)    # a worker died: replace
            self._pool = None
            self._stop_channel()
        if self._pool is None:
            ctx = multiprocessing.get_context(_start_method())
            if self.preload and ctx.get_start_method() == "forkserver":
                ctx.set_forkserver_preload(list(self.preload))
            self._channel = ctx.Queue(maxsize=10_000)
            threading.Thread(target=_drain, args=(self._channel,), daemon=True,
                             name="ismpc-gen-reports").start()
            self._pool = ProcessPoolExecutor(max_workers=self.workers, mp_context=ctx,
                                             initializer=_init_worker,
                                             initargs=(self._channel,))
        return self._pool

    def map(self, fn: Callable[[Any], Any], items: Iterable[Any]) -> Iterator[Any]:
        items = list(items)
        if not items:
            return iter(())
        return self._ensure().map(fn, items, chunksize=1)

    def close(self) -> None:
        if self._pool is not None:
            self._pool.shutdown(wait=True, cancel_futures=True)
            self._pool = None
        self._stop_channel()

    def __enter__(self) -> LocalExecutor:
        return self

    def __exit__(self, *exc) -> None:
        self.close()


_SHARED: dict = {}
_SHARED_LOCK = threading.Lock()


def shared_executor(workers: int | None = None, *,
                    preload: Sequence[str] = ()) -> LocalExecutor:
    """A process-wide :class:`LocalExecutor` per ``(workers, preload)``, reused by every call:
    its workers stay up (imports done, per-process caches warm), so a pool costs its start-up
    once per program rather than once per call. Shut down at interpreter exit; do not close it.
    """
    w = default_workers() if workers is None else int(workers)
    key = (w, tuple(preload))
    with _SHARED_LOCK:
        ex = _SHARED.get(key)
        if ex is None:
            ex = _SHARED[key] = LocalExecutor(w, preload=preload)
        return ex


@atexit.register
def _close_shared() -> None:
    for ex in list(_SHARED.values()):
        ex.close()
    _SHARED.clear()


# ----------------------------------------------------------------------------- Dask

def _worker_version() -> str:
    """Run on each Dask worker: the ismpc-gen version it imports."""
    from . import __version__

    return __version__


class DaskExecutor:
    """Items on a ``dask.distributed`` cluster (optional extra ``pip install "ismpc-gen[dask]"``).

    Parameters
    ----------
    address : str, optional
        The scheduler's address, e.g. ``"tcp://10.0.0.5:8786"`` (what ``dask scheduler``
        prints). The client connects on first use and is closed by :meth:`close`.
    client : distributed.Client, optional
        An existing client instead (e.g. of a ``LocalCluster``); it is not closed here.
    timeout : float
        Seconds to wait for the scheduler when connecting.

    Notes
    -----
    ``fn`` and the items travel by (cloud)pickle; ``fn`` is pickled by reference, so every
    worker must import the same ``ismpc_gen`` (checked on connection: a worker without it, or
    with another version, is an error naming the fix). Items are submitted with
    ``pure=False`` (no deduplication by content) and results are yielded in item order; each
    result is released on the cluster once it has been yielded.

    Passed explicitly (``compute_bounds(palm, executor=ex)``) it runs that call; to run the
    design search's own re-runs of the bounds stage on it too, install it for the block with
    :func:`using` (what ``--scheduler`` does, via :func:`engine`).
    """

    def __init__(self, address: str | None = None, *, client: Any = None,
                 timeout: float = 10.0):
        if (address is None) == (client is None):
            raise ValueError("give exactly one of address (a scheduler) or client")
        self.address = address if address is not None else getattr(
            getattr(client, "scheduler", None), "address", None)
        self.timeout = float(timeout)
        self._client = client
        self._owns = client is None
        self._checked = False

    @property
    def client(self) -> Any:
        """The ``distributed.Client`` (connected, and its workers checked, on first access)."""
        if self._client is None:
            distributed = require_extra("dask.distributed", "dask", "the Dask executor "
                                        "(--scheduler)")
            try:
                self._client = distributed.Client(self.address, timeout=self.timeout,
                                                  set_as_default=False)
            except (OSError, TimeoutError, ValueError) as exc:
                raise InputError(
                    f"cannot reach a Dask scheduler at {self.address!r} ({exc})",
                    field="--scheduler",
                    hint="Start one with `dask scheduler` and workers with `dask worker "
                         "ADDRESS`, then pass the address it prints (tcp://HOST:8786)") from exc
        if not self._checked:
            self._check_workers()
        return self._client

    def _check_workers(self) -> None:
        from . import __version__

        try:
            found = self._client.run(_worker_version)
        except Exception as exc:  # noqa: BLE001 - a worker that cannot unpickle the check
            raise ToolchainError(
                f"the Dask workers at {self.address!r} cannot run ismpc-gen code "
                f"({type(exc).__name__}: {exc})",
                hint=f'Install the same version on every worker: pip install '
                     f'"ismpc-gen[dask]=={__version__}"') from exc
        other = {w: v for w, v in found.items() if v != __version__}
        if other:
            raise ToolchainError(
                f"Dask workers run another ismpc-gen than this one ({__version__}): "
                + ", ".join(f"{w}: {v}" for w, v in sorted(other.items())),
                hint=f'Install ismpc-gen=={__version__} on every worker')
        self._checked = True

    def connect(self) -> DaskExecutor:
        """Connect now (and check the workers) rather than on the first :meth:`map`."""
        self.client  # noqa: B018 - the property connects
        return self

    @property
    def workers(self) -> int:
        """Parallel slots of the cluster (threads over all workers; at least 1)."""
        info = self.client.scheduler_info()
        return max(1, sum(int(w.get("nthreads", 1)) for w in info.get("workers", {}).values()))

    def map(self, fn: Callable[[Any], Any], items: Iterable[Any]) -> Iterator[Any]:
        items = list(items)
        if not items:
            return iter(())
        futures = collections.deque(self.client.map(fn, items, pure=False))
        return self._results(futures)

    @staticmethod
    def _results(futures: collections.deque) -> Iterator[Any]:
        try:
            while futures:
                fut = futures.popleft()
                yield fut.result()
                fut.release()
        finally:                          # abandoned early (an error, a break): free the rest
            for fut in futures:
                fut.cancel()

    def close(self) -> None:
        if self._client is not None and self._owns:
            self._client.close()
            self._client = None
            self._checked = False

    def __enter__(self) -> DaskExecutor:
        return self

    def __exit__(self, *exc) -> None:
        self.close()


# ----------------------------------------------------------------------------- selection

_ENGINE: contextvars.ContextVar = contextvars.ContextVar("ismpc_gen_engine", default=None)


@contextlib.contextmanager
def using(executor: Executor | None) -> Iterator[Executor | None]:
    """Within the block, :func:`make_executor` returns ``executor`` (None: the default rule).

    So every stage that asks for an executor by worker count (the bounds stage, the design
    search's re-runs of it, the Monte Carlo) runs on that engine without it being passed down.
    The executor is not closed here.
    """
    token = _ENGINE.set(executor)
    try:
        yield executor
    finally:
        _ENGINE.reset(token)


def current() -> Executor | None:
    """The executor installed by the innermost :func:`using` block, if any."""
    return _ENGINE.get()


@contextlib.contextmanager
def engine(workers: int | None = None, scheduler: str | None = None
           ) -> Iterator[Executor | None]:
    """What the CLI's ``--workers N`` / ``--scheduler ADDRESS`` select, for a ``with`` block.

    With a scheduler address, a :class:`DaskExecutor` is installed by :func:`using` (it takes
    precedence over ``workers``) and closed at the end of the block; otherwise nothing is
    installed and ``workers`` applies as usual.
    """
    if not scheduler:
        yield None
        return
    with DaskExecutor(scheduler) as ex, using(ex):
        yield ex.connect()                # connect (and check the workers) now: fail early


def make_executor(workers: int | None = None, *, items: int | None = None,
                  preload: Sequence[str] = ()) -> Executor:
    """The engine installed by :func:`using`, if any (whatever ``workers`` says); else a
    :class:`SerialExecutor` for one worker (or at most one item), else the
    :func:`shared_executor` of ``workers`` processes (not to be closed by the caller).
    ``workers`` None: all cores."""
    installed = _ENGINE.get()
    if installed is not None:
        return installed
    w = default_workers() if workers is None else int(workers)
    if w < 1:
        raise ValueError(f"workers must be >= 1, got {workers}")
    if w == 1 or (items is not None and items <= 1):
        return SerialExecutor()
    return shared_executor(w, preload=preload)


__all__ = ["DaskExecutor", "Executor", "LocalExecutor", "MissingExtraError", "SerialExecutor",
           "current", "default_workers", "engine", "listening", "make_executor", "report",
           "require_extra", "shared_executor", "using"]
