"""One walk over SymPy expression trees, shared by the evaluators that translate them.

:class:`SympyWalker` dispatches on the node type to one method per type: ``Symbol``, the
numbers (``Integer``, ``Rational``, ``Float``, any other ``Number``, ``Pi``, ``Exp1``), ``Add``,
``Mul``, ``Pow`` and each smooth function a spec may call (:data:`ismpc_gen.expr.FUNCTIONS`;
``sqrt`` is a ``Pow`` in SymPy). A subclass implements the methods its target needs; a method
it does not implement reports the node through :meth:`SympyWalker.unsupported`. The methods
receive the node itself and walk its arguments with :meth:`SympyWalker.walk`, so that each
evaluator keeps its own order of evaluation and its own handling of special cases.

With ``memo`` (a dict), identical subexpressions (as SymPy compares them) are translated once.

Users: the interval check of the spec (:mod:`ismpc_gen.spec`), the ball-arithmetic tape and
the CasADi converter of :mod:`ismpc_gen.bounds`. :mod:`ismpc_gen.prove` deliberately keeps its
own, independent evaluator (it is the second implementation ``certify`` compares against).
"""

from __future__ import annotations

import sympy as sp

from .expr import FUNCTIONS

#: SymPy function class -> name of the walker method (``sqrt`` builds a Pow, not a class).
FUNCTION_NODES: dict = {fn: name for name, (fn, arity) in FUNCTIONS.items()
                        if isinstance(fn, type) and arity == 1}


class SympyWalker:
    """Base class of a translation of SymPy expressions, one method per node type.

    Parameters
    ----------
    memo
        A dict of translated nodes (node -> result), consulted before and filled after each
        node; None translates every occurrence afresh.
    """

    def __init__(self, memo: dict | None = None):
        self.memo = memo

    def walk(self, e: sp.Expr):
        """The translation of the node ``e`` (from ``memo`` when it is there)."""
        memo = self.memo
        if memo is not None and e in memo:
            return memo[e]
        out = self.dispatch(e)
        if memo is not None:
            memo[e] = out
        return out

    def dispatch(self, e: sp.Expr):
        """Call the method of the node's type (no memo)."""
        if e.is_Symbol:
            return self.Symbol(e)
        if e.is_Integer:
            return self.Integer(e)
        if e.is_Rational:
            return self.Rational(e)
        if e.is_Float:
            return self.Float(e)
        if e.is_Number:
            return self.Number(e)
        if e is sp.pi:
            return self.Pi(e)
        if e is sp.E:
            return self.Exp1(e)
        if e.is_Add:
            return self.Add(e)
        if e.is_Mul:
            return self.Mul(e)
        if e.is_Pow:
            return self.Pow(e)
        name = FUNCTION_NODES.get(type(e))
        if name is None or len(e.args) != 1:
            return self.unsupported(e)
        return getattr(self, name)(e)

    # ---- what a subclass does not override
    def unsupported(self, e: sp.Expr):
        """A node the target cannot represent: raise (the subclass says how)."""
        raise ValueError(f"no translation for {type(e).__name__}")

    def function(self, e: sp.Expr, name: str):
        """Default of every function method: one generic rule for all of them (``name`` is the
        key in :data:`ismpc_gen.expr.FUNCTIONS`); unsupported unless overridden."""
        return self.unsupported(e)

    # ---- leaves
    def Symbol(self, e: sp.Symbol):
        return self.unsupported(e)

    def Number(self, e: sp.Number):
        """Any number; the default of ``Integer``, ``Rational``, ``Float``, ``Pi``, ``Exp1``."""
        return self.unsupported(e)

    def Integer(self, e: sp.Integer):
        return self.Number(e)

    def Rational(self, e: sp.Rational):
        return self.Number(e)

    def Float(self, e: sp.Float):
        return self.Number(e)

    def Pi(self, e):
        return self.Number(e)

    def Exp1(self, e):
        return self.Number(e)

    # ---- operators
    def Add(self, e: sp.Add):
        return self.unsupported(e)

    def Mul(self, e: sp.Mul):
        return self.unsupported(e)

    def Pow(self, e: sp.Pow):
        return self.unsupported(e)

    # ---- the smooth functions of a spec (expr.FUNCTIONS)
    def sin(self, e):
        return self.function(e, "sin")

    def cos(self, e):
        return self.function(e, "cos")

    def tan(self, e):
        return self.function(e, "tan")

    def exp(self, e):
        return self.function(e, "exp")

    def log(self, e):
        return self.function(e, "log")

    def tanh(self, e):
        return self.function(e, "tanh")

    def sinh(self, e):
        return self.function(e, "sinh")

    def cosh(self, e):
        return self.function(e, "cosh")

    def atan(self, e):
        return self.function(e, "atan")

    def asin(self, e):
        return self.function(e, "asin")

    def acos(self, e):
        return self.function(e, "acos")


class IntervalEvaluator(SympyWalker):
    """Encloses an expression over flint ``arb`` balls (symbol -> arb in ``env``): each node's
    arguments first, then the node's natural interval extension (no memo)."""

    def __init__(self, env: dict):
        super().__init__()
        self.env = env

    def unsupported(self, e):
        for a in e.args:
            self.walk(a)
        raise ValueError(f"no interval form for {e.func.__name__}")

    def Symbol(self, e):
        return self.env[e]

    def Pi(self, e):
        import flint

        return flint.arb.pi()

    def Exp1(self, e):
        import flint

        return flint.arb(1).exp()

    def Integer(self, e):
        import flint

        return flint.arb(int(e))

    def Rational(self, e):
        import flint

        return flint.arb(int(e.p)) / int(e.q)

    def Number(self, e):
        import flint

        return flint.arb(float(e))

    def Add(self, e):
        args = [self.walk(a) for a in e.args]
        out = args[0]
        for a in args[1:]:
            out = out + a
        return out

    def Mul(self, e):
        args = [self.walk(a) for a in e.args]
        out = args[0]
        for a in args[1:]:
            out = out * a
        return out

    def Pow(self, e):
        base, ex = (self.walk(a) for a in e.args)
        if e.args[1].is_Integer:
            return base ** int(e.args[1])
        return (ex * base.log()).exp()

    def function(self, e, name):
        return getattr(self.walk(e.args[0]), name)()


def iv_eval(e: sp.Expr, env: dict):
    """Enclose ``e`` over the flint ``arb`` balls in ``env`` (symbol -> arb)."""
    return IntervalEvaluator(env).walk(e)
