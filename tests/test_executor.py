"""Executors: results in item order, the same from a serial run and a process pool."""

from __future__ import annotations

import os
import pickle
import time

import pytest

from ismpc_gen import executor as exm


@pytest.fixture(autouse=True, scope="module")
def _no_home_cache():
    """No test of this module writes to the user's cache directory (the bounds stage's
    default cache stays in memory)."""
    with pytest.MonkeyPatch.context() as mp:
        mp.setenv("ISMPC_GEN_CACHE_DIR", "")
        yield


def _square_slowly(x):
    """Later items finish first (so order is the executor's doing, not the schedule's)."""
    time.sleep(0.02 * (5 - x % 5))
    return x * x, os.getpid()


def _fails(x):
    if x == 3:
        raise ValueError("item 3")
    return x


def test_serial_executor_maps_in_order():
    ex = exm.SerialExecutor()
    assert isinstance(ex, exm.Executor)
    assert [r for r, _ in ex.map(_square_slowly, range(7))] == [x * x for x in range(7)]
    assert {pid for _, pid in ex.map(_square_slowly, range(3))} == {os.getpid()}
    ex.close()
    ex.close()                                 # idempotent


def test_local_executor_preserves_order_and_uses_other_processes():
    with exm.LocalExecutor(2) as ex:
        assert isinstance(ex, exm.Executor)
        out = list(ex.map(_square_slowly, range(10)))
        assert [r for r, _ in out] == [x * x for x in range(10)]
        assert os.getpid() not in {pid for _, pid in out}
        assert list(ex.map(_square_slowly, [])) == []
    ex.close()


def test_local_executor_reraises_worker_errors():
    with exm.LocalExecutor(2) as ex:
        it = ex.map(_fails, range(6))
        assert [next(it) for _ in range(3)] == [0, 1, 2]
        with pytest.raises(ValueError, match="item 3"):
            next(it)


def test_make_executor_and_the_shared_pool():
    assert isinstance(exm.make_executor(1), exm.SerialExecutor)
    assert isinstance(exm.make_executor(4, items=1), exm.SerialExecutor)
    ex = exm.make_executor(2, items=5)
    assert isinstance(ex, exm.LocalExecutor) and ex.workers == 2
    assert exm.make_executor(2, items=9) is ex            # one pool per (workers, preload)
    assert [r for r, _ in ex.map(_square_slowly, range(4))] == [0, 1, 4, 9]
    assert exm.default_workers() == max(1, os.cpu_count() or 1)
    for bad in (0, -1):
        with pytest.raises(ValueError):
            exm.make_executor(bad)
        with pytest.raises(ValueError):
            exm.LocalExecutor(bad)


SPEC = """
name = "engine"
states = ["x1", "x2"]
inputs = ["u"]
[dynamics]
x1 = "x2"
x2 = "-x1 - x2 + 0.5*sin(x1 + x2) + u"
[region]
x1 = [-1, 1]
x2 = [-1, 1]
u = [-2, 2]
[partition]
theta = { x1 = 1, x2 = 1 }
slabs = 3
"""


def test_a_custom_engine_plugs_in():
    """Any object with an order-preserving ``map`` (here: the items pickled on the way, as a
    remote engine would) runs the bounds stage with the serial run's results."""
    from ismpc_gen.bounds import bounds_to_dict, compute_bounds
    from ismpc_gen.model import build_palm
    from ismpc_gen.spec import parse_spec

    class Pickling:
        calls = 0

        def map(self, fn, items):
            Pickling.calls += 1
            return [pickle.loads(pickle.dumps(fn(pickle.loads(pickle.dumps(it)))))
                    for it in items]

        def close(self):
            pass

    palm = build_palm(parse_spec(SPEC, origin="test"))
    ref = compute_bounds(palm, mode="certified", workers=1)
    got = compute_bounds(palm, mode="certified", executor=Pickling())
    assert Pickling.calls >= 1                # the brackets (and the per-slab pairs)
    assert bounds_to_dict(got) == bounds_to_dict(ref)


# ------------------------------------------------------------------ real work, every engine

def _engine_bounds(executor):
    """The bounds stage of SPEC on ``executor`` (None: serial), computed afresh (no cache)."""
    from ismpc_gen.bounds import BoundsCache, bounds_to_dict, compute_bounds
    from ismpc_gen.model import build_palm
    from ismpc_gen.spec import parse_spec

    palm = build_palm(parse_spec(SPEC, origin="test"))
    kw = {"workers": 1} if executor is None else {"executor": executor}
    return bounds_to_dict(compute_bounds(palm, mode="certified",
                                         cache=BoundsCache(max_entries=0), **kw))


def _engine_montecarlo(executor):
    """A small Monte Carlo of the committed pendulum design on ``executor`` (None: serial)."""
    from test_simulate import pendulum

    from ismpc_gen import montecarlo as mc

    kw = {"workers": 1} if executor is None else {"executor": executor}
    res = mc.run(pendulum(), samples=10, seed=3, t_end=4.0, **kw)
    return (mc.summary_bytes(res), res.outcomes, res.starts.tobytes(),
            res.converged_time.tobytes(), res.left_time.tobytes(), res.sliding_time.tobytes())


@pytest.fixture(scope="module")
def serial_results():
    return _engine_bounds(None), _engine_montecarlo(None)


@pytest.mark.slow
def test_local_pool_gives_the_serial_results(serial_results):
    with exm.LocalExecutor(2) as ex:
        assert _engine_bounds(ex) == serial_results[0]
        assert _engine_montecarlo(ex) == serial_results[1]


@pytest.fixture(scope="module")
def dask_cluster():
    """A real two-process ``dask.distributed`` cluster on loopback."""
    distributed = pytest.importorskip(
        "dask.distributed", reason='dask is not installed (pip install "ismpc-gen[dask]")')
    # Its nannies set OMP/MKL/OPENBLAS_NUM_THREADS=1, PYTHONHASHSEED... in *this* process's
    # environment before spawning workers; restored at once, or every later subprocess (and
    # a forkserver started later) would run single-threaded BLAS and differ in the last bits.
    saved = dict(os.environ)
    cluster = distributed.LocalCluster(n_workers=2, threads_per_worker=1, processes=True,
                                       host="127.0.0.1", dashboard_address=None)
    _restore_environ(saved)
    try:
        yield cluster
    finally:
        cluster.close()
        _restore_environ(saved)


def _restore_environ(saved: dict) -> None:
    for key in set(os.environ) - set(saved):
        del os.environ[key]
    os.environ.update(saved)


@pytest.mark.slow
def test_dask_cluster_gives_the_serial_results(serial_results, dask_cluster):
    with exm.DaskExecutor(dask_cluster.scheduler_address) as ex:
        assert ex.workers == 2
        out = list(ex.map(_square_slowly, range(6)))
        assert [r for r, _ in out] == [x * x for x in range(6)]        # item order
        assert os.getpid() not in {pid for _, pid in out}              # ran on the workers
        assert len({pid for _, pid in out}) == 2
        assert _engine_bounds(ex) == serial_results[0]
        assert _engine_montecarlo(ex) == serial_results[1]
        it = ex.map(_fails, range(6))
        assert [next(it) for _ in range(3)] == [0, 1, 2]
        with pytest.raises(ValueError, match="item 3"):                # the worker's error
            next(it)


@pytest.mark.slow
def test_dask_executor_on_a_given_client_leaves_it_open(dask_cluster):
    from dask.distributed import Client

    with Client(dask_cluster, set_as_default=False) as client:
        ex = exm.DaskExecutor(client=client)
        assert ex.address == dask_cluster.scheduler_address
        assert [r for r, _ in ex.map(_square_slowly, [4, 1, 2])] == [16, 1, 4]
        ex.close()
        assert client.status == "running"                              # not ours to close


@pytest.mark.slow
def test_an_installed_engine_is_what_make_executor_returns(serial_results, dask_cluster):
    """``using``/``engine`` (what ``--scheduler`` does) route every stage to the cluster,
    however it asks for workers, and only inside the block."""
    with exm.engine(2, dask_cluster.scheduler_address) as ex:
        assert isinstance(ex, exm.DaskExecutor) and exm.current() is ex
        assert exm.make_executor(1) is ex and exm.make_executor(2, items=1) is ex
        from test_simulate import pendulum

        from ismpc_gen import montecarlo as mc

        res = mc.run(pendulum(), samples=10, seed=3, t_end=4.0, workers=1)
        assert mc.summary_bytes(res) == serial_results[1][0] and res.workers == 2
    assert exm.current() is None and ex._client is None              # closed at the end
    assert isinstance(exm.make_executor(1), exm.SerialExecutor)


def test_missing_dask_names_the_extra(monkeypatch):
    import sys

    monkeypatch.setitem(sys.modules, "dask.distributed", None)         # import fails
    with pytest.raises(exm.MissingExtraError, match=r'pip install "ismpc-gen\[dask\]"'):
        exm.DaskExecutor("tcp://127.0.0.1:8786").connect()
    with pytest.raises(ImportError):                                   # also an ImportError
        exm.DaskExecutor("tcp://127.0.0.1:8786").connect()


def test_engine_without_scheduler_installs_nothing():
    with exm.engine(3, None) as ex:
        assert ex is None and exm.current() is None
    with pytest.raises(ValueError, match="exactly one"):
        exm.DaskExecutor()


@pytest.mark.slow
def test_cli_scheduler_option(tmp_path, dask_cluster):
    """``ismpc-gen montecarlo --scheduler`` writes the same montecarlo.json as ``--workers 1``;
    an unreachable scheduler is a clean input error naming the option."""
    from pathlib import Path

    from ismpc_gen.cli import main
    from ismpc_gen.errors import InputError

    design = str(Path(__file__).resolve().parents[1] / "generated" / "pendulum" / "design.json")
    args = ["montecarlo", design, "--samples", "6", "--t-end", "3", "-q"]
    assert main(args + ["--workers", "1", "-o", str(tmp_path / "serial")]) == 0
    assert main(args + ["--scheduler", dask_cluster.scheduler_address,
                        "-o", str(tmp_path / "dask")]) == 0
    assert (tmp_path / "dask" / "montecarlo.json").read_bytes() == \
        (tmp_path / "serial" / "montecarlo.json").read_bytes()
    with pytest.raises(InputError, match=r"--scheduler: cannot reach a Dask scheduler.*dask "
                       r"scheduler"):
        exm.DaskExecutor("tcp://127.0.0.1:9", timeout=1).connect()


# ------------------------------------------------------------------ progress reports

def _reporting(x):
    exm.report({"item": x, "pid": os.getpid()})
    return x


def test_reports_reach_the_innermost_listener_in_a_serial_run():
    outer, inner = [], []
    exm.report({"nobody": "listens"})                       # dropped, no error
    with exm.listening(outer.append):
        with exm.listening(inner.append):
            assert list(exm.SerialExecutor().map(_reporting, range(3))) == [0, 1, 2]
        exm.report({"item": 9})
    assert [e["item"] for e in inner] == [0, 1, 2] and [e["item"] for e in outer] == [9]

    def broken(ev):
        raise RuntimeError("a listener's error never stops the work")

    with exm.listening(broken):
        exm.report({"item": 1})


def test_reports_of_pool_workers_reach_the_parent():
    got = []
    with exm.LocalExecutor(2) as ex, exm.listening(got.append):
        assert list(ex.map(_reporting, range(6))) == list(range(6))
        deadline = time.monotonic() + 10
        while len(got) < 6 and time.monotonic() < deadline:
            time.sleep(0.02)
    assert sorted(e["item"] for e in got) == list(range(6))
    assert os.getpid() not in {e["pid"] for e in got}


def test_pool_workers_store_finished_sups_in_the_disk_cache(serial_results, tmp_path):
    """With a disk cache, the pool's workers write each finished sup there themselves; the
    results are the serial run's."""
    from ismpc_gen.bounds import BoundsCache, bounds_to_dict, compute_bounds
    from ismpc_gen.model import build_palm
    from ismpc_gen.spec import parse_spec

    palm = build_palm(parse_spec(SPEC, origin="test"))
    with exm.LocalExecutor(2) as ex:
        b = compute_bounds(palm, mode="certified", executor=ex, cache=BoundsCache(tmp_path))
    assert bounds_to_dict(b) == serial_results[0]
    assert len(list(tmp_path.glob("*.json"))) == b.computed == b.tasks
    again = compute_bounds(palm, mode="certified", workers=1, cache=BoundsCache(tmp_path))
    assert again.reused == again.tasks and bounds_to_dict(again) == serial_results[0]
