"""Safe expression parsing: the whitelist, and that nothing is ever executed."""

from __future__ import annotations

import builtins

import pytest
import sympy as sp

from ismpc_gen.errors import SpecError
from ismpc_gen.expr import FUNCTIONS, parse

x = sp.Symbol("x1", real=True)
NAMES = {"x1": x, "k": sp.Float(2.0)}


@pytest.mark.parametrize("fname", sorted(FUNCTIONS))
def test_whitelisted_functions(fname):
    e = parse(f"{fname}(x1/4)", NAMES, field="f")
    ref = getattr(sp, fname)(x / 4)
    assert float(e.subs(x, 0.3)) == pytest.approx(float(ref.subs(x, 0.3)), rel=1e-15)


def test_arithmetic_and_constants():
    e = parse("-k*x1**2 + +x1/3 - pi*E", NAMES, field="f")
    v = float(e.subs(x, 0.5))
    assert v == pytest.approx(-2 * 0.25 + 0.5 / 3 - 3.141592653589793 * 2.718281828459045)


@pytest.mark.parametrize("text, message", [
    ("__import__('os').system('echo hi')", "only calls of plain function names"),
    ("eval('1')", "unknown function 'eval'"),
    ("x1.real", "attribute access is not allowed"),
    ("x1[0]", "Subscript is not allowed"),
    ("(lambda: 1)()", "only calls of plain function names"),
    ("[x1 for x1 in 'ab']", "ListComp is not allowed"),
    ("x1 if x1 else 0", "IfExp is not allowed"),
    ("x1 < 1", "Compare is not allowed"),
    ("x1 @ x1", "operator MatMult is not allowed"),
    ("x1 % 2", "operator Mod is not allowed"),
    ("sin(x=x1)", "keyword arguments"),
    ("sin(*x1)", "sin takes 1 argument"),
    ("sin", "function 'sin' used without a call"),
    ("1j", "literal 1j is not a number"),
    ("True", "literal True is not a number"),
    ("x1 ** 1000", "exponent larger than 64"),
    ("1 +", "invalid expression"),
    ("Abs(x1)", "Abs is not smooth"),
    ("sign(x1)", "sign is not smooth"),
])
def test_rejected(text, message):
    with pytest.raises(SpecError, match="^f: .*" + message.replace("(", r"\(").replace(")", r"\)")
                       .replace("[", r"\[").replace("*", r"\*")):
        parse(text, NAMES, field="f")


def test_parse_never_calls_eval(monkeypatch):
    calls = []
    for name in ("eval", "exec", "compile", "__import__"):
        real = getattr(builtins, name)

        def spy(*a, _real=real, _name=name, **k):
            calls.append(_name)
            return _real(*a, **k)

        monkeypatch.setattr(builtins, name, spy)
    parse("sin(x1) + k*x1**2", NAMES, field="f")
    with pytest.raises(SpecError):
        parse("__import__('os')", NAMES, field="f")
    assert "eval" not in calls and "exec" not in calls


def test_deep_nesting_is_an_error_not_a_crash():
    with pytest.raises(SpecError, match="nested too deeply|invalid expression"):
        parse("(" * 300 + "x1" + ")" * 300, NAMES, field="f")
