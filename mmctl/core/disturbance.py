"""A small, safe expression language for disturbances phi(t).

Grammar: numbers, the variable ``t`` (seconds), the constants ``pi`` and ``e``, the binary
operators ``+ - * / **``, unary ``+ -``, parentheses and the functions sin cos tan exp log
sqrt abs tanh. The text is parsed with Python's ``ast`` module (parsing only) and every node
is checked against that whitelist; the accepted tree is turned into a closure over numpy
functions. Nothing is ever passed to ``eval`` or ``exec``.
"""

from __future__ import annotations

import ast
from collections.abc import Callable, Sequence

import numpy as np

from mmctl.errors import ExpressionError

MAX_LENGTH = 1000
MAX_DEPTH = 40
MAX_EXPONENT = 64.0

FUNCTIONS: dict[str, Callable[[np.ndarray], np.ndarray]] = {
    "sin": np.sin,
    "cos": np.cos,
    "tan": np.tan,
    "exp": np.exp,
    "log": np.log,
    "sqrt": np.sqrt,
    "abs": np.abs,
    "tanh": np.tanh,
}
CONSTANTS = {"pi": float(np.pi), "e": float(np.e)}
_BINOPS = {
    ast.Add: np.add,
    ast.Sub: np.subtract,
    ast.Mult: np.multiply,
    ast.Div: np.divide,
    ast.Pow: np.power,
}

Evaluator = Callable[[np.ndarray], np.ndarray]


def compile_expression(text: str) -> Evaluator:
    """Check ``text`` against the grammar and return f(t) evaluating it on an array of times.

    Sub-expressions without ``t`` are folded to numbers once, here; the returned function
    only runs the numpy operations that depend on t.

    Raises
    ------
    ExpressionError
        If the text is too long, not an expression, or uses anything outside the grammar
        (names other than t/pi/e, attributes, calls of other functions, comparisons, ...).
    """
    if not isinstance(text, str):
        raise ExpressionError(f"an expression must be a string, got {type(text).__name__}")
    if len(text) > MAX_LENGTH:
        raise ExpressionError(f"expression longer than {MAX_LENGTH} characters")
    if not text.strip():
        raise ExpressionError("empty expression")
    try:
        tree = ast.parse(text.strip(), mode="eval")
    except (SyntaxError, ValueError, MemoryError, RecursionError) as exc:
        raise ExpressionError(f"not a valid expression ({type(exc).__name__})") from None
    node = _build(tree.body, 0)
    if isinstance(node, float):
        value = node
        return lambda t: np.full(np.shape(t), value)
    return node


# A built node is either a float (no t inside: folded) or a function of t.
Node = float | Evaluator


def _fold(op: Callable, *args: float) -> float:
    with np.errstate(all="ignore"):
        value = float(op(*args))
    if not np.isfinite(value):
        raise ExpressionError("a constant part of the expression is not finite (overflow, "
                              "division by zero or a domain error)")
    return value


def _build(node: ast.AST, depth: int) -> Node:
    if depth > MAX_DEPTH:
        raise ExpressionError(f"expression nested deeper than {MAX_DEPTH}")
    if isinstance(node, ast.Constant):
        if isinstance(node.value, bool) or not isinstance(node.value, (int, float)):
            raise ExpressionError(f"only numbers are allowed as constants, got {node.value!r}")
        try:
            value = float(node.value)
        except OverflowError:
            value = float("inf")
        if not np.isfinite(value):
            raise ExpressionError("numbers must be finite")
        return value
    if isinstance(node, ast.Name):
        if node.id == "t":
            return lambda t: t
        if node.id in CONSTANTS:
            return CONSTANTS[node.id]
        raise ExpressionError(f"unknown name {node.id!r} (allowed: t, pi, e)")
    if isinstance(node, ast.UnaryOp) and isinstance(node.op, (ast.UAdd, ast.USub)):
        inner = _build(node.operand, depth + 1)
        if isinstance(node.op, ast.UAdd):
            return inner
        if isinstance(inner, float):
            return -inner
        return lambda t: -inner(t)
    if isinstance(node, ast.BinOp) and type(node.op) in _BINOPS:
        op = _BINOPS[type(node.op)]
        if isinstance(node.op, ast.Pow):
            _check_exponent(node.right)
        left = _build(node.left, depth + 1)
        right = _build(node.right, depth + 1)
        if isinstance(left, float) and isinstance(right, float):
            return _fold(op, left, right)
        if isinstance(left, float):
            return lambda t: op(left, right(t))
        if isinstance(right, float):
            return lambda t: op(left(t), right)
        return lambda t: op(left(t), right(t))
    if isinstance(node, ast.Call):
        if not isinstance(node.func, ast.Name) or node.func.id not in FUNCTIONS:
            name = node.func.id if isinstance(node.func, ast.Name) else "?"
            raise ExpressionError(
                f"unknown function {name!r} (allowed: {', '.join(sorted(FUNCTIONS))})"
            )
        if node.keywords or len(node.args) != 1:
            raise ExpressionError(f"{node.func.id}() takes exactly one argument")
        fn = FUNCTIONS[node.func.id]
        arg = _build(node.args[0], depth + 1)
        if isinstance(arg, float):
            return _fold(fn, arg)
        return lambda t: fn(arg(t))
    raise ExpressionError(f"{type(node).__name__} is not allowed in an expression")


def _check_exponent(node: ast.AST) -> None:
    """Exponents must be numeric constants (optionally signed) of modest size."""
    value = node
    sign = 1.0
    while isinstance(value, ast.UnaryOp) and isinstance(value.op, (ast.UAdd, ast.USub)):
        if isinstance(value.op, ast.USub):
            sign = -sign
        value = value.operand
    if (
        isinstance(value, ast.Constant)
        and isinstance(value.value, (int, float))
        and not isinstance(value.value, bool)
    ):
        if abs(float(value.value)) > MAX_EXPONENT:
            raise ExpressionError(f"exponent {sign * float(value.value):g} exceeds {MAX_EXPONENT:g}")
        return
    raise ExpressionError("exponents must be numbers (e.g. t**2), not expressions")


class Disturbance:
    """Matched disturbance phi(t) in R^m from m expressions; ``Disturbance([])`` means none.

    Calling it on an array of K times returns an array of shape (K, m).
    """

    def __init__(self, exprs: Sequence[str], m: int) -> None:
        self.exprs = list(exprs)
        self.m = m
        self._fns = [compile_expression(e) for e in self.exprs]

    def __call__(self, t: np.ndarray) -> np.ndarray:
        t = np.atleast_1d(np.asarray(t, dtype=float))
        if not self._fns:
            return np.zeros((t.size, self.m))
        out = np.empty((t.size, self.m))
        with np.errstate(all="ignore"):
            for i, f in enumerate(self._fns):
                out[:, i] = f(t)
        return out
