"""Safe expression parsing: Python's ``ast`` against a whitelist, then SymPy built node by node.

This is the only place expressions from a spec are parsed. SymPy's ``parse_expr``/``sympify`` call
``eval`` and are never used on spec text: the SymPy tree is built directly from a checked ``ast``
tree, so nothing in a spec is ever executed.

Accepted: int/float literals, declared names, the constants ``pi`` and ``E``, the operators
``+ - * / **`` (unary ``+``/``-`` too), and calls of the whitelisted smooth functions with
positional arguments.
"""

from __future__ import annotations

import ast
import math
import re
from collections.abc import Mapping

import sympy as sp

from .errors import SpecError, did_you_mean

#: Smooth functions a spec may call, with their arity.
FUNCTIONS: dict[str, tuple[object, int]] = {
    "sin": (sp.sin, 1), "cos": (sp.cos, 1), "tan": (sp.tan, 1),
    "exp": (sp.exp, 1), "log": (sp.log, 1), "sqrt": (sp.sqrt, 1),
    "tanh": (sp.tanh, 1), "sinh": (sp.sinh, 1), "cosh": (sp.cosh, 1),
    "atan": (sp.atan, 1), "asin": (sp.asin, 1), "acos": (sp.acos, 1),
}
CONSTANTS: dict[str, sp.Expr] = {"pi": sp.pi, "E": sp.E}
#: Functions that are recognised but rejected because f must be C1 on the box.
NON_SMOOTH = frozenset({"abs", "Abs", "sign", "sgn", "Max", "Min", "max", "min", "Piecewise",
                        "floor", "ceil", "ceiling", "Heaviside", "round", "mod", "fmod"})
RESERVED = frozenset(FUNCTIONS) | frozenset(CONSTANTS)
#: Largest magnitude of a constant (sub)expression: beyond it, doubles overflow.
MAX_MAGNITUDE = 1e300

_BINOPS = {ast.Add: "+", ast.Sub: "-", ast.Mult: "*", ast.Div: "/", ast.Pow: "**"}


def parse(text: object, names: Mapping[str, sp.Expr], *, field: str) -> sp.Expr:
    """Parse one expression into SymPy.

    Parameters
    ----------
    text : str, int or float
        The expression as written in the spec (TOML numbers are accepted as is).
    names : mapping
        The names the expression may use, each bound to its SymPy value (a symbol for states and
        inputs, the parameter's value for parameters).
    field : str
        The spec field, for error messages (e.g. ``"dynamics.x2"``).
    """
    if isinstance(text, bool):
        raise SpecError(f"expected a number or an expression string, got {text!r}", field=field)
    if isinstance(text, (int, float)):
        if isinstance(text, int) and abs(text) > MAX_MAGNITUDE:
            raise SpecError("integer literal too large", field=field)
        if not math.isfinite(text):
            raise SpecError(f"{text!r} is not a finite number", field=field)
        return _number(text)
    if not isinstance(text, str):
        raise SpecError(f"expected a number or an expression string, got {type(text).__name__}",
                        field=field)
    if len(text) > 10_000:
        raise SpecError("expression longer than 10000 characters", field=field)
    try:
        tree = ast.parse(text.strip(), mode="eval")
    except SyntaxError as exc:
        raise SpecError(f"invalid expression {text!r} ({exc.msg})", field=field) from None
    return _Builder(names, field, text).build(tree.body)


def _number(value: int | float) -> sp.Expr:
    if isinstance(value, int):
        return sp.Integer(value)
    return sp.Float(value)


class _Builder:
    """Turns a whitelisted ``ast`` tree into SymPy; anything else is a SpecError."""

    def __init__(self, names: Mapping[str, sp.Expr], field: str, text: str):
        self.names = names
        self.field = field
        self.text = text
        self.depth = 0

    def fail(self, what: str, hint: str | None = None) -> SpecError:
        return SpecError(f"{what} in {self.text!r}", field=self.field, hint=hint)

    def names_hint(self, word: str) -> str:
        """The valid names, grouped (states and inputs, parameters, functions, constants), with
        the closest ones first."""
        import difflib

        variables = [k for k, v in self.names.items() if isinstance(v, sp.Symbol) and str(v) == k]
        params = [k for k in self.names if k not in variables]
        every = list(self.names) + list(FUNCTIONS) + list(CONSTANTS)
        close = difflib.get_close_matches(word, every, n=3, cutoff=0.6)
        parts = [f"states and inputs: {', '.join(variables) or '(none)'}",
                 f"parameters: {', '.join(params) or '(none)'}",
                 f"functions: {', '.join(FUNCTIONS)}", f"constants: {', '.join(CONSTANTS)}"]
        lead = "Did you mean " + " or ".join(map(repr, close)) + "? " if close else ""
        return lead + "Valid names: " + "; ".join(parts)

    def build(self, node: ast.AST) -> sp.Expr:
        self.depth += 1
        if self.depth > 200:
            raise self.fail("expression nested too deeply")
        try:
            out = self._build(node)
        finally:
            self.depth -= 1
        if not out.free_symbols:
            self.check_constant(out)
        return out

    def check_constant(self, value: sp.Expr) -> None:
        """A constant subexpression must be a finite real number (asin(2), log(0), 1e400 are
        errors, not crashes)."""
        try:
            v = complex(value.evalf(20))
        except (TypeError, ValueError, OverflowError, ZeroDivisionError):
            raise self.fail(f"the constant {sp.sstr(value)[:40]} is not a finite real "
                            "number") from None
        if not (math.isfinite(v.real) and math.isfinite(v.imag)) or abs(v) > MAX_MAGNITUDE:
            raise self.fail(f"the constant {sp.sstr(value)[:40]} is not finite")
        if v.imag != 0:
            raise self.fail(f"the constant {sp.sstr(value)[:40]} is not real")

    def _build(self, node: ast.AST) -> sp.Expr:
        if isinstance(node, ast.Constant):
            v = node.value
            if isinstance(v, bool) or not isinstance(v, (int, float)):
                raise self.fail(f"literal {v!r} is not a number")
            if isinstance(v, int) and abs(v) > MAX_MAGNITUDE:
                raise self.fail("integer literal too large")
            if not math.isfinite(v):
                raise self.fail("non-finite literal")
            return _number(v)
        if isinstance(node, ast.Name):
            if node.id in self.names:
                return self.names[node.id]
            if node.id in CONSTANTS:
                return CONSTANTS[node.id]
            if node.id in FUNCTIONS:
                raise self.fail(f"function {node.id!r} used without a call")
            raise self.fail(f"unknown name {node.id!r}", hint=self.names_hint(node.id))
        if isinstance(node, ast.BinOp) and type(node.op) in _BINOPS:
            a, b = self.build(node.left), self.build(node.right)
            op = _BINOPS[type(node.op)]
            if op == "+":
                return a + b
            if op == "-":
                return a - b
            if op == "*":
                return a * b
            if op == "/":
                if b == 0:
                    raise self.fail("division by zero")
                return a / b
            if b.is_Number and abs(float(b)) > 64:
                raise self.fail("exponent larger than 64")
            if a.is_Number and b.is_Number and a != 0:
                # constant power: refuse before SymPy computes a huge exact integer
                if float(b) * math.log10(abs(float(a))) > 300:
                    raise self.fail("constant too large")
            return a ** b
        if isinstance(node, ast.UnaryOp) and isinstance(node.op, (ast.UAdd, ast.USub)):
            v = self.build(node.operand)
            return v if isinstance(node.op, ast.UAdd) else -v
        if isinstance(node, ast.Call):
            if not isinstance(node.func, ast.Name):
                raise self.fail("only calls of plain function names are allowed")
            fname = node.func.id
            if fname in NON_SMOOTH:
                raise self.fail(f"{fname} is not smooth (f must be C1 on the box)")
            if fname not in FUNCTIONS:
                raise self.fail(f"unknown function {fname!r}",
                                hint=did_you_mean(fname, FUNCTIONS, known="Functions"))
            if node.keywords:
                raise self.fail(f"keyword arguments in a call of {fname}")
            fn, arity = FUNCTIONS[fname]
            if len(node.args) != arity or any(isinstance(a, ast.Starred) for a in node.args):
                raise self.fail(f"{fname} takes {arity} argument")
            return fn(*[self.build(a) for a in node.args])
        if isinstance(node, ast.Attribute):
            raise self.fail("attribute access is not allowed")
        if isinstance(node, ast.BinOp):
            raise self.fail(f"operator {type(node.op).__name__} is not allowed")
        raise self.fail(f"{type(node).__name__} is not allowed")


def free_names(expr: sp.Expr) -> set[str]:
    return {str(s) for s in expr.free_symbols}


#: A decimal literal of an expression text (not part of a name).
_DECIMAL = re.compile(r"(?<![A-Za-z_0-9.])((?:\d+\.\d*|\.\d+|\d+)(?:[eE][-+]?\d+)?)")


def rational_text(text: str) -> str:
    """``text`` with every decimal literal written as an exact fraction ``(p/q)`` (how
    ``certify``'s prover and the ``[equilibrium]`` shift read ``system.dynamics``)."""
    def repl(m: re.Match) -> str:
        lit = m.group(1)
        if lit.isdigit():
            return lit
        r = sp.Rational(lit)
        return f"({r.p}/{r.q})" if r.q != 1 else f"({r.p})"

    return _DECIMAL.sub(repl, text)
