"""Local search for the lower bounds: SymPy -> CasADi, IPOPT multistart maximisation.

CasADi objects never leave this module (and the bounds package)."""

from __future__ import annotations

import math

import numpy as np
import sympy as sp

from ..errors import InputError
from ..model import Palm, Slab
from ..walker import SympyWalker
from .geometry import Region
from .objectives import Objective
from .records import IPOPT_STARTS, RANDOM_STARTS, SCREEN_POINTS


class CasadiConverter(SympyWalker):
    """SymPy -> CasADi SX by walking the expression tree (no strings, no lambdify).

    Parameters
    ----------
    symmap
        SymPy symbol -> CasADi expression.
    memo
        Translated nodes, shared by the expressions of one model (identical subexpressions are
        built once).
    """

    def __init__(self, symmap: dict, memo: dict):
        super().__init__(memo)
        self.symmap = symmap

    def unsupported(self, e):
        raise InputError(f"function {type(e).__name__} is not supported by the CasADi "
                         "converter", field="dynamics")

    def Symbol(self, e):
        return self.symmap[e]

    def Number(self, e):
        import casadi as ca

        return ca.SX(float(e))

    def Add(self, e):
        import casadi as ca

        out = ca.SX(0)
        for a in e.args:
            out = out + self.walk(a)
        return out

    def Mul(self, e):
        import casadi as ca

        out = ca.SX(1)
        for a in e.args:
            out = out * self.walk(a)
        return out

    def Pow(self, e):
        import casadi as ca

        base = self.walk(e.args[0])
        ex = e.args[1]
        if ex == sp.Rational(1, 2):
            return ca.sqrt(base)
        if ex.is_Integer:
            return ca.constpow(base, int(ex))
        return base ** self.walk(ex)

    def function(self, e, name):
        import casadi as ca

        return getattr(ca, name)(self.walk(e.args[0]))


def to_casadi(e: sp.Expr, symmap: dict, memo: dict):
    """SymPy -> CasADi SX (:class:`CasadiConverter`; ``memo`` is shared between calls)."""
    return CasadiConverter(symmap, memo).walk(e)


class Maximiser:
    """IPOPT maximisation of ||e||^2/||xbar||^2, ||e||^2 and ||e|| - a||xbar|| - b on a slab.

    Three ``nlpsol`` objects are built once per PALM; the slab's matrices are parameters.
    Variables are scaled to the box: ``xbar = mid + half * z``.
    """

    KINDS = ("ratio", "abs", "pair")

    def __init__(self, palm: Palm):
        import casadi as ca

        n, N = palm.n, palm.N
        self.mid = (palm.upper + palm.lower) / 2
        self.half = (palm.upper - palm.lower) / 2
        z = ca.SX.sym("z", N)
        xb = [self.mid[j] + self.half[j] * z[j] for j in range(N)]
        memo: dict = {}
        symmap = dict(zip(palm.symbols, xb))
        f = [to_casadi(palm.f[k], symmap, memo) for k in range(n)]
        p = ca.SX.sym("p", n * N + n + 2)
        abar = ca.reshape(p[: n * N], n, N)
        cvec = p[n * N: n * N + n]
        a, b = p[n * N + n], p[n * N + n + 1]
        x = ca.vertcat(*xb)
        e = ca.vertcat(*f) - ca.mtimes(abar, x) - cvec
        ee, xx = ca.dot(e, e), ca.dot(x, x)
        objectives = {
            "ratio": -ee / (xx + 1e-300),
            "abs": -ee,
            "pair": -(ca.sqrt(ee + 1e-24) - a * ca.sqrt(xx + 1e-24) - b),
        }
        g = ca.dot(ca.DM(palm.theta), x)
        opts = {"ipopt.print_level": 0, "print_time": False, "ipopt.sb": "yes",
                "show_eval_warnings": False,
                "ipopt.max_iter": 200, "ipopt.tol": 1e-10, "error_on_fail": False}
        self.solvers = {k: ca.nlpsol(f"ismpc_bounds_{k}", "ipopt",
                                     {"x": z, "p": p, "f": obj, "g": g}, opts)
                        for k, obj in objectives.items()}
        self.evaluations = 0

    def maximise(self, kind: str, slab: Slab, region: Region, starts: np.ndarray,
                 a: float = 0.0, b: float = 0.0) -> list[np.ndarray]:
        """Local maxima (clipped into the slab box) from every start; xbar coordinates."""
        solver = self.solvers[kind]
        p = np.concatenate([slab.Abar.ravel(order="F"), slab.C, [a, b]])
        zlo = (region.lo - self.mid) / self.half
        zhi = (region.hi - self.mid) / self.half
        out = []
        for x0 in starts:
            z0 = np.clip((x0 - self.mid) / self.half, zlo, zhi)
            res = solver(x0=z0, p=p, lbx=zlo, ubx=zhi, lbg=slab.lower, ubg=slab.upper)
            st = solver.stats()
            self.evaluations += sum(int(v) for k, v in st.items() if k.startswith("n_call_nlp"))
            zs = np.clip(np.asarray(res["x"], dtype=float).ravel(), zlo, zhi)
            x = np.clip(self.mid + self.half * zs, region.lo, region.hi)
            if np.all(np.isfinite(x)):
                out.append(x)
        return out


# =============================================================================== sups per slab

def start_points(palm: Palm, region: Region, seed: int, obj: Objective | None = None,
            ) -> np.ndarray:
    """Multistart points: the operating point, the centre, and the vertices and seeded random
    points of the slab box; with ``obj``, only the ``IPOPT_STARTS`` best (by objective value,
    at least 5% of the box apart) of the vertices, the edge and face centres, and
    ``SCREEN_POINTS`` seeded random points, besides the first two."""
    rng = np.random.default_rng(seed)
    fixed = np.vstack([np.clip(region.slab.operating_point, region.lo, region.hi)[None],
                       ((region.lo + region.hi) / 2)[None]])
    cand = np.vstack([region.vertices(),
                      region.lo + (region.hi - region.lo)
                      * rng.random((RANDOM_STARTS, len(region.lo)))])
    if obj is not None:
        more = region.lo + (region.hi - region.lo) * rng.random((SCREEN_POINTS, len(region.lo)))
        cand = np.vstack([cand, region.face_centres(), more, region.slab_points()])
        keep = np.array([region.inside(x) for x in cand])
        if np.any(keep):
            cand = cand[keep]
            order = np.argsort(-obj.values(cand), kind="stable")
            width = np.where(region.hi > region.lo, region.hi - region.lo, 1.0)
            chosen: list[np.ndarray] = []
            for k in order:          # the best points, at least 5% of the box apart
                z = cand[k] / width
                if all(np.max(np.abs(z - c / width)) > 0.05 for c in chosen):
                    chosen.append(cand[k])
                if len(chosen) == IPOPT_STARTS:
                    break
            cand = np.array(chosen)
    out = np.vstack([fixed, cand])
    nrm = np.linalg.norm(out, axis=1)
    return out[nrm > 1e-9 * (1 + np.max(np.abs(palm.upper - palm.lower)))]


def casadi_lower(obj: Objective, mx: Maximiser, starts: np.ndarray,
                  ) -> tuple[float, np.ndarray | None, list[np.ndarray]]:
    """Best (float) value over IPOPT local maxima from every start, and all candidate points."""
    pts = list(starts) + mx.maximise(obj.kind, obj.slab, obj.region, starts, obj.af, obj.bf)
    best, best_x = -math.inf, None
    for x in pts:
        if not obj.region.inside(x):
            continue
        v = obj.value(x)
        if v > best:
            best, best_x = v, x
    return best, best_x, pts
