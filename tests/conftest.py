"""Shared test fixtures: ``--update-golden`` and fixture designs for the renderer.

Until the synthesis stage lands real designs, the fixture designs are built here: the PALM from
the model stage (``model.build_palm(spec.load_spec(NAME))``; the synthetic two-input design is
linearised here with SymPy), and gains that are plausible, not certified:
an LQR gain on the augmented system ``xbar' = (R1 Abar_i + R2 Kbar_i) xbar`` per slab (scaled by
the box half-widths), ``S = R2^T P`` from a Lyapunov solve of the origin slab's closed loop, and
switching gains of the form of eq. ``errd``. A small synthetic design with two inputs (m = 2)
exercises the renderer for m > 1.
"""

from __future__ import annotations

# ismpc_gen first, before anything imports NumPy: it pins OpenBLAS's kernels and threads (see
# ismpc_gen.numerics), so the tests run on the numerics the committed designs were made with.
import ismpc_gen  # noqa: F401

# isort: split

import os
import re
from functools import cache

import numpy as np
import pytest
import scipy.linalg as sla
import sympy as sp

from ismpc_gen import design as design_mod


def pytest_addoption(parser):
    parser.addoption("--update-golden", action="store_true", default=False,
                     help="rewrite the committed generated/*/ files from their design.json")
    parser.addoption("--slow", action="store_true", default=False,
                     help="also run the tests marked slow, which a plain run deselects "
                          "(ISMPC_GEN_SLOW=1 does the same; `-m slow` runs only them)")


# ----------------------------------------------------------------------------- test selection
# A plain `python -m pytest` (the README's test command) runs the quick tests: the ones marked
# `slow` are deselected. They run with `--slow` or ISMPC_GEN_SLOW=1 (everything), with a `-m`
# expression that names `slow` (`-m slow`: only them; .ci/run runs it after the quick run, so CI
# runs every test once), or when a test is named by its node id (tests/test_x.py::test_y).

def _slow_selected(config) -> bool:
    """Whether the run keeps the slow tests (else they are deselected)."""
    return bool(config.getoption("--slow") or os.environ.get("ISMPC_GEN_SLOW") == "1"
                or re.search(r"\bslow\b", config.getoption("markexpr") or "")
                or any("::" in str(a) for a in config.args))


def pytest_collection_modifyitems(config, items):
    if _slow_selected(config):
        return
    slow = [it for it in items if it.get_closest_marker("slow")]
    if slow:
        items[:] = [it for it in items if not it.get_closest_marker("slow")]
        config.hook.pytest_deselected(items=slow)


def pytest_report_header(config):
    if not _slow_selected(config):
        return ("slow tests deselected: `python -m pytest -m slow` runs them, "
                "`python -m pytest --slow` runs everything")
    return None


@pytest.fixture
def update_golden(request) -> bool:
    return bool(request.config.getoption("--update-golden"))


# ----------------------------------------------------------------------------- fixture designs

def _linearise(states, inputs, exprs, ops):
    syms = sp.symbols(" ".join(states + inputs))
    syms = syms if isinstance(syms, tuple) else (syms,)
    f = sp.Matrix([sp.sympify(e, locals={str(s): s for s in syms}) for e in exprs])
    J = f.jacobian(sp.Matrix(syms))
    n = len(states)
    out = []
    for op in ops:
        subs = dict(zip(syms, op))
        Jn = np.array(J.subs(subs).evalf(), dtype=float)
        fn = np.array(f.subs(subs).evalf(), dtype=float).ravel()
        A, B = Jn[:, :n], Jn[:, n:]
        C = fn - A @ np.asarray(op[:n]) - B @ np.asarray(op[n:])
        out.append((A, B, np.where(np.abs(C) < 1e-13, 0.0, C)))
    return out


def _gains(slab_models, lower, upper, n, m, r):
    """LQR per slab on the augmented, box-scaled system; S from the origin slab's Lyapunov."""
    N = n + m
    T = np.diag((np.asarray(upper) - np.asarray(lower)) / 2.0)
    Ti = np.linalg.inv(T)
    Bb = np.vstack([np.zeros((n, m)), np.eye(m)])
    Ks, Acls = [], []
    for A, B, _ in slab_models:
        Aa = np.block([[A, B], [np.zeros((m, N))]])
        As, Bs = Ti @ Aa @ T, Ti @ Bb
        P = sla.solve_continuous_are(As, Bs, np.eye(N), r * np.eye(m))
        Ksc = -(Bs.T @ P) / r
        Ks.append(Ksc @ Ti)
        Acls.append(As + Bs @ Ksc)
    return Ks, Acls, T, Ti


def _tree(name, states, inputs, params, dyn_text, lower, upper, theta, bps, ops, models,
          origin, *, r, gamma, delta, dt, eps, S=None):
    n, m = len(states), len(inputs)
    Ks, Acls, T, Ti = _gains(models, lower, upper, n, m, r)
    Ps = sla.solve_continuous_lyapunov(Acls[origin].T, -np.eye(n + m))
    P = Ti @ Ps @ Ti
    S = P[n:, :] / np.linalg.norm(P[n:, :]) if S is None else np.asarray(S, dtype=float)
    sx = float(np.linalg.norm(S[:, :n], 2))
    slabs, K, D, alpha, ups = [], [], [], [], []
    for i, ((A, B, C), op) in enumerate(zip(models, ops)):
        lo, hi = bps[i], bps[i + 1]
        slabs.append({
            "index": i, "lower": lo, "upper": hi, "theta": list(theta), "operating_point": op,
            "contains_origin": i == origin, "A": A, "B": B, "C": C,
            "Q": [[2.0 * t / (hi - lo) for t in theta]], "f": -(hi + lo) / (hi - lo),
        })
        K.append(Ks[i])
        D.append(np.zeros(m) if i == origin else -(Ks[i] @ np.asarray(op)))
        alpha.append(0.0 if i == origin else eps[2] * sx)
        ups.append((eps[0] if i == origin else eps[1]) * sx)
    data = {
        "schema": design_mod.SCHEMA,
        "system": {"name": name, "states": list(states), "inputs": list(inputs),
                   "parameters": [{"name": k, "expr": v} for k, v in params],
                   "dynamics": dict(zip(states, dyn_text))},
        "region": {"lower": list(lower), "upper": list(upper)},
        "partition": {"theta": list(theta), "breakpoints": list(bps)},
        "slabs": slabs,
        "gains": {"K": K, "D": D, "S": S, "gamma": gamma, "delta": delta, "alpha": alpha,
                  "upsilon_coeff": ups, "sample_time": dt},
        "certificate": None,
        "provenance": {"tool": "ismpc-gen", "note": "test fixture: plausible, uncertified gains"},
    }
    return design_mod.from_dict(__import__("json").loads(design_mod.dumps(data)))


def _from_spec(name: str, *, r: float, gamma: float, delta: float, eps,
               spec_name: str | None = None):
    """A fixture design on the model stage's PALM of a built-in example (``spec_name``,
    default ``name``)."""
    from ismpc_gen import model, spec

    sp_ = spec.load_spec(spec_name or name)
    palm = model.build_palm(sp_)
    return _tree(name, tuple(sp_.states), tuple(sp_.inputs), list(sp_.parameter_exprs),
                 list(sp_.dynamics_text), list(palm.lower), list(palm.upper), list(palm.theta),
                 list(palm.breakpoints), [list(s.operating_point) for s in palm.slabs],
                 [(s.A, s.B, s.C) for s in palm.slabs], palm.origin_slab, r=r, gamma=gamma,
                 delta=delta, dt=sp_.design.sample_time, eps=eps)


@cache
def build_pendulum():
    """The paper's inverted pendulum (5 slabs on x1), with stiff paper-sized gains
    (|K| ~ 3e4, like the paper's printed K_0), plausible but uncertified."""
    return _from_spec("pendulum", r=1e-9, gamma=1.0, delta=0.02, eps=(0.5, 0.2, 0.5),
                      spec_name="pendulum_paper")


@cache
def build_chua():
    """Chua's circuit (FACTS.md parameters, the example's slabs on x1), plausible gains."""
    return _from_spec("chua", r=1e-2, gamma=1.0, delta=0.02, eps=(0.3, 0.1, 0.4))


@cache
def build_mimo():
    """A synthetic two-input design (n = 2, m = 2), 3 slabs on a mixed direction of xbar."""
    params = [("k", "0.5")]
    dyn = ["-x1 + k*sin(x2) + u1 + 0.2*u2", "x1 - x2**3/3 + u2"]
    num = ["-x1 + 0.5*sin(x2) + u1 + 0.2*u2", "x1 - x2**3/3 + u2"]
    lower, upper = [-2.0, -2.0, -10.0, -10.0], [2.0, 2.0, 10.0, 10.0]
    theta = [0.0, 1.0, 0.05, 0.0]      # slabs on x2 + u1/20: exercises a theta over inputs
    bps = [-2.5, -0.75, 0.75, 2.5]
    ops = [[0.0, -1.5, 0.0, 0.0], [0.0, 0.0, 0.0, 0.0], [0.0, 1.5, 0.0, 0.0]]
    models = _linearise(("x1", "x2"), ("u1", "u2"), num, ops)
    return _tree("duo", ("x1", "x2"), ("u1", "u2"), params, dyn, lower, upper, theta, bps, ops,
                 models, 1, r=1e-1, gamma=2.0, delta=0.05, dt=0.002, eps=(0.4, 0.3, 0.2))


@cache
def build_exact_zero():
    """A three-state plant, 3 slabs on a mixed direction of x, and the surface S = [0, 0, 0,
    4096] (S_x = 0, S_u a power of two): then M_i = S_u K_i and c_i = S_u D_i exactly, so from
    u0 = 0 the reference's s = S_u (u - u0) - I is exactly 0 at every step while its terms are
    not (large in the huge-value segments). A reassociating (-ffast-math) build gets s of the
    order of the rounding of S_u u: the case an absolute tolerance fails."""
    params = [("a", "0.1")]
    dyn = ["-x1 + x2 + u", "x1 - x2 - x3 + a*x1**3", "x2"]
    num = ["-x1 + x2 + u", "x1 - x2 - x3 + 0.1*x1**3", "x2"]
    lower, upper = [-2.0, -2.0, -2.0, -20.0], [2.0, 2.0, 2.0, 20.0]
    theta = [1.0, 0.5, 0.0, 0.0]
    bps = [-3.0, -1.0, 1.0, 3.0]
    ops = [[-4 / 3, -4 / 3, 0.0, 0.0], [0.0, 0.0, 0.0, 0.0], [4 / 3, 4 / 3, 0.0, 0.0]]
    models = _linearise(("x1", "x2", "x3"), ("u",), num, ops)
    return _tree("zero", ("x1", "x2", "x3"), ("u",), params, dyn, lower, upper, theta, bps, ops,
                 models, 1, r=1e-2, gamma=1.0, delta=0.02, dt=0.001, eps=(0.3, 0.2, 0.2),
                 S=[[0.0, 0.0, 0.0, 4096.0]])


FIXTURES = {"pendulum": build_pendulum, "chua": build_chua, "duo": build_mimo}


@pytest.fixture(params=sorted(FIXTURES))
def fixture_design(request):
    """Every fixture design in turn (chua, duo, pendulum)."""
    return FIXTURES[request.param]()


@pytest.fixture
def pendulum_design():
    return build_pendulum()


@pytest.fixture
def mimo_design():
    return build_mimo()


@pytest.fixture(scope="module")
def pendulum():
    """The paper's pendulum configuration's PALM (its slabs and printed eps; tests of the model
    and bounds stages): the built-in ``pendulum_paper``."""
    from ismpc_gen.model import build_palm
    from ismpc_gen.spec import load_spec

    return build_palm(load_spec("pendulum_paper"))


@pytest.fixture(scope="module")
def chua():
    """The built-in Chua circuit's PALM."""
    from ismpc_gen.model import build_palm
    from ismpc_gen.spec import load_spec

    return build_palm(load_spec("chua"))
