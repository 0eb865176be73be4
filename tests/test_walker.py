"""The shared SymPy walker: every spec function has a method, and dispatch is by node type."""

import pytest
import sympy as sp

from ismpc_gen.expr import FUNCTIONS
from ismpc_gen.walker import FUNCTION_NODES, SympyWalker


class Names(SympyWalker):
    """Records the method each node reaches (no memo)."""

    def unsupported(self, e):
        return "unsupported"

    def function(self, e, name):
        return name

    def Number(self, e):
        return "Number"

    def Symbol(self, e):
        return "Symbol"

    def Integer(self, e):
        return "Integer"

    def Add(self, e):
        return "Add"

    def Mul(self, e):
        return "Mul"

    def Pow(self, e):
        return "Pow"


def test_every_spec_function_has_a_walker_method():
    names = {n for n, (fn, _) in FUNCTIONS.items() if isinstance(fn, type)}
    assert set(FUNCTION_NODES.values()) == names
    assert names | {"sqrt"} == set(FUNCTIONS)
    x = sp.Symbol("x")
    for fn, name in FUNCTION_NODES.items():
        assert Names().walk(fn(x)) == name


@pytest.mark.parametrize("expr, method", [
    (sp.Symbol("x"), "Symbol"), (sp.Integer(3), "Integer"), (sp.Rational(1, 3), "Number"),
    (sp.Float(0.5), "Number"), (sp.pi, "Number"), (sp.E, "Number"),
    (sp.Symbol("x") + 1, "Add"), (2 * sp.Symbol("x"), "Mul"), (sp.sqrt(sp.Symbol("x")), "Pow"),
    (sp.Abs(sp.Symbol("x")), "unsupported"), (sp.EulerGamma, "unsupported"),
])
def test_dispatch_on_node_type(expr, method):
    assert Names().walk(expr) == method


def test_memo_translates_identical_nodes_once():
    calls = []

    class Count(Names):
        def Symbol(self, e):
            calls.append(e)
            return "Symbol"

    x = sp.Symbol("x")
    w = Count({})
    w.walk(x)
    w.walk(x)
    assert calls == [x]
    Count().walk(x)
    assert calls == [x, x]
