"""Shared test fixtures: ``--update-golden`` and fixture designs for the renderer.

Until the synthesis stage lands real designs, the fixture designs are built here: the PALM from
the model stage when it is available (``model.build_palm(spec.load_spec(NAME))``), otherwise
from the same equations linearised here with SymPy; the gains are plausible, not certified:
an LQR gain on the augmented system ``xbar' = (R1 Abar_i + R2 Kbar_i) xbar`` per slab (scaled by
the box half-widths), ``S = R2^T P`` from a Lyapunov solve of the origin slab's closed loop, and
switching gains of the form of eq. ``errd``. A small synthetic design with two inputs (m = 2)
exercises the renderer for m > 1.
"""

from __future__ import annotations

import math
from functools import cache

import numpy as np
import pytest
import scipy.linalg as sla
import sympy as sp

from ismpc_gen import design as design_mod


def pytest_addoption(parser):
    parser.addoption("--update-golden", action="store_true", default=False,
                     help="rewrite the committed generated/*/ files from their design.json")


@pytest.fixture
def update_golden(request) -> bool:
    return bool(request.config.getoption("--update-golden"))


# ----------------------------------------------------------------------------- fixture designs

def _palm_from_model(name: str):
    """(A, B, C, Q, f, lower, upper, theta, breakpoints, ops, origin flags) from the model stage,
    or None while ``build_palm``/``load_spec`` are not implemented yet."""
    try:
        from ismpc_gen import model, spec
        palm = model.build_palm(spec.load_spec(name))
    except (NotImplementedError, ImportError, AttributeError):
        return None
    return palm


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
          origin, *, r, gamma, delta, dt, eps):
    n, m = len(states), len(inputs)
    Ks, Acls, T, Ti = _gains(models, lower, upper, n, m, r)
    Ps = sla.solve_continuous_lyapunov(Acls[origin].T, -np.eye(n + m))
    P = Ti @ Ps @ Ti
    S = P[n:, :] / np.linalg.norm(P[n:, :])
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


@cache
def build_pendulum():
    """The paper's inverted pendulum, 5 slabs on x1, with plausible (uncertified) gains."""
    pi = math.pi
    params = [("g", "9.8"), ("M", "4"), ("m", "2"), ("l", "0.5"), ("a", "1/(M + m)")]
    dyn = ["x2",
           "(g*sin(x1) - a*m*l*x2**2*sin(2*x1)/2 - a*cos(x1)*u)/(4*l/3 - a*m*l*cos(x1)**2)"]
    a, ml = "(1/6)", "(2*0.5)"
    num = ["x2", f"(9.8*sin(x1) - {a}*{ml}*x2**2*sin(2*x1)/2 - {a}*cos(x1)*u)"
                 f"/(4*0.5/3 - {a}*{ml}*cos(x1)**2)"]
    lower, upper = [-pi / 2, -3.0, -300.0], [pi / 2, 3.0, 300.0]
    bps = [-pi / 2, -5 * pi / 12, -pi / 3, pi / 3, 5 * pi / 12, pi / 2]
    ops = [[p, 0.0, 0.0] for p in (-13 * pi / 30, -pi / 3, 0.0, pi / 3, 13 * pi / 30)]
    palm = _palm_from_model("pendulum")
    if palm is not None:
        models = [(s.A, s.B, s.C) for s in palm.slabs]
        lower, upper = list(palm.lower), list(palm.upper)
        bps = list(palm.breakpoints)
        ops = [list(s.operating_point) for s in palm.slabs]
    else:
        models = _linearise(("x1", "x2"), ("u",), num, ops)
    return _tree("pendulum", ("x1", "x2"), ("u",), params, dyn, lower, upper, [1.0, 0.0, 0.0],
                 bps, ops, models, 2, r=1e-9, gamma=1.0, delta=0.02, dt=0.001,
                 eps=(0.5, 0.2, 0.5))


@cache
def build_chua():
    """Chua's circuit (FACTS.md parameters), 13 uniform slabs on x1, plausible gains."""
    params = [("C1", "1/10.4"), ("L", "1/16.5"), ("a", "-1.16"), ("c", "0.041")]
    dyn = ["((x2 - x1) - (a*x1 + c*x1**3) - u)/C1", "(x1 - x2) - x3", "x2/L"]
    C1, L, a, c = 1 / 10.4, 1 / 16.5, -1.16, 0.041
    num = [f"((x2 - x1) - ({a}*x1 + {c}*x1**3) - u)/{C1!r}", "(x1 - x2) - x3", f"x2/{L!r}"]
    lower, upper = [-5.0, -5.0, -5.0, -50.0], [5.0, 5.0, 5.0, 50.0]
    bps = list(np.linspace(-5.0, 5.0, 14))
    mids = [(bps[i] + bps[i + 1]) / 2 for i in range(13)]
    ops = [[0.0 if i == 6 else mids[i], 0.0, 0.0, 0.0] for i in range(13)]
    palm = _palm_from_model("chua")
    if palm is not None and len(palm.slabs) == 13:
        models = [(s.A, s.B, s.C) for s in palm.slabs]
        lower, upper = list(palm.lower), list(palm.upper)
        bps = list(palm.breakpoints)
        ops = [list(s.operating_point) for s in palm.slabs]
        origin = palm.origin_slab
    else:
        models = _linearise(("x1", "x2", "x3"), ("u",), num, ops)
        origin = 6
    return _tree("chua", ("x1", "x2", "x3"), ("u",), params, dyn, lower, upper,
                 [1.0, 0.0, 0.0, 0.0], bps, ops, models, origin, r=1e-2, gamma=1.0,
                 delta=0.02, dt=0.001, eps=(0.3, 0.1, 0.4))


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
