"""Picklable work items (one sup, or one slab's pair) and their worker entries."""

from __future__ import annotations

import hashlib
import pickle
from dataclasses import dataclass

import numpy as np

from ..errors import IsmpcError
from ..model import Palm
from .branch import bracket
from .enclosure import Enclosure
from .geometry import Region
from .local import Maximiser
from .objectives import make_objective
from .records import DEFAULT_ENCLOSURES, PAIR_SPLITS
from .tradeoff import PairPoints, certify_pair


@dataclass(frozen=True)
class Problem:
    """The PALM as pickled bytes (its lambdified cache dropped), and a key for caching what
    a worker builds from it (ball-arithmetic tapes, CasADi solvers)."""

    key: str
    blob: bytes

    @staticmethod
    def of(palm: Palm) -> Problem:
        import dataclasses

        blob = pickle.dumps(dataclasses.replace(palm, _numeric={}),
                            protocol=pickle.HIGHEST_PROTOCOL)
        return Problem(hashlib.sha256(blob).hexdigest(), blob)


@dataclass(frozen=True)
class SupTask:
    """One sup to bracket: a picklable work item (no CasADi or flint objects)."""

    problem: Problem
    region: Region
    kind: str                 # "ratio" | "abs"
    tol: float
    seed: int
    enclosures: str = DEFAULT_ENCLOSURES


_CONTEXTS: dict = {}          # per process: problem key -> (palm, enclosure, maximiser)


def _context(problem: Problem) -> tuple[Palm, Enclosure, Maximiser]:
    ctx = _CONTEXTS.get(problem.key)
    if ctx is None:
        palm = pickle.loads(problem.blob)
        ctx = (palm, Enclosure(palm), Maximiser(palm))
        while len(_CONTEXTS) >= 4:
            _CONTEXTS.pop(next(iter(_CONTEXTS)))
        _CONTEXTS[problem.key] = ctx
    return ctx


def run_sup(task: SupTask) -> tuple:
    """Worker entry: ``("ok", bracket, points, singular)`` or ``("error", cls, message,
    field, hint)`` (re-raised by the caller: exceptions with keyword fields do not pickle).

    The same function runs serially and on a pool, on a palm rebuilt from the same bytes, with
    its own maximiser per process: a bracket depends on its task only, so the results do not
    depend on the executor.
    """
    try:
        palm, enc, mx = _context(task.problem)
        obj = make_objective(palm, enc, task.region, task.kind,
                             enclosures=task.enclosures)
        br, pts, singular = bracket(obj, mx, task.tol, task.seed)
        return ("ok", br, [np.asarray(p, dtype=float) for p in pts],
                None if singular is None else tuple(float(v) for v in singular))
    except IsmpcError as exc:
        return ("error", type(exc), exc.message, exc.field, exc.hint)


@dataclass(frozen=True)
class PairTask:
    """One slab's own (eps_f, eps_g) pair: its region and its known cuts (r, e, xbar)."""

    problem: Problem
    region: Region
    points: tuple
    weight: float
    amax: float
    bmax: float
    tol: float
    enclosures: str = DEFAULT_ENCLOSURES


def run_pair(task: PairTask) -> tuple:
    """Worker entry: ``("ok", pair)`` (see :func:`certify_pair`; None when not certified)."""
    try:
        palm, enc, mx = _context(task.problem)
        j = task.region.slab.index
        pts = PairPoints({j: list(task.points)})
        return ("ok", certify_pair(palm, enc, {j: task.region}, mx, pts, [j], task.weight,
                                    task.amax, task.bmax, task.tol, budget=PAIR_SPLITS,
                                    enclosures=task.enclosures))
    except IsmpcError as exc:
        return ("error", type(exc), exc.message, exc.field, exc.hint)


def unwrap(result: tuple) -> tuple:
    if result[0] == "error":
        _, cls, message, field, hint = result
        raise cls(message, field=field, hint=hint)
    return result[1:]
