"""A small, safe expression language for disturbances phi(t, x) and d(t, x).

Grammar: numbers, the variable ``t`` (seconds), the state components ``x1`` .. ``xn``
(1-based, as in the paper; only where the state dimension n is given), ``norm(x)`` (the
Euclidean norm ||x||_2 of the state, the norm of Assumption A2), the constants ``pi`` and
``e``, the binary operators ``+ - * / **`` (exponents: numeric constants of at most 64 in
magnitude), unary ``+ -``, parentheses and the functions sin cos tan exp log sqrt abs tanh.
The text is parsed with Python's ``ast`` module (parsing only) and every node is checked
against that whitelist; sub-expressions without a variable are folded to numbers. Nothing
is ever passed to ``eval`` or ``exec``, and no source code is generated.

The accepted tree has two back ends:

* a closure over numpy functions, f(t, X), evaluating it on an array of K times (and, when
  it uses the state, a (K, n) array of states). An expression in t alone is evaluated this
  way, vectorised, before the fine steps of a chunk run (what mmctl always did);
* a program of the stack machine of :mod:`mmctl.core.program` (:func:`compile_program`),
  which the fine-step kernel interprets at every step from the state at the start of the
  step. Expressions that use x1..xn or norm(x) are evaluated this way.
"""

from __future__ import annotations

import ast
import re
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from functools import cached_property

import numpy as np

from mmctl.core import program as pm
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
_STATE_NAME = re.compile(r"^x([1-9][0-9]{0,5})$")

Evaluator = Callable[..., np.ndarray]

# The checked tree ("IR"): tuples
#   ("const", value) | ("t",) | ("x", k)  (0-based) | ("norm",) | ("neg", node)
#   | ("bin", op, left, right)  (op one of ast.Add ... ast.Pow; a Pow's right is a const)
#   | ("call", name, node)
Node = tuple


@dataclass(frozen=True)
class Expression:
    """One checked expression: ``fn(t, X=None)`` evaluates it vectorised (X: (K, n) states,
    needed only when ``uses_state``), ``tree`` is the folded tree :func:`compile_program`
    compiles."""

    text: str
    tree: Node
    uses_state: bool
    fn: Evaluator

    def __call__(self, t: np.ndarray, X: np.ndarray | None = None) -> np.ndarray:
        return self.fn(t, X)


@dataclass(frozen=True)
class Scope:
    """A declared symbol table instead of t, x1..xn and norm(x) (the equations of a plant,
    :mod:`mmctl.plants.equations`).

    Attributes
    ----------
    variables
        The names of the variables, in order: name ``variables[k]`` becomes ``("x", k)`` (the
        k-th entry of the vector the expression is evaluated at, e.g. the states then the
        inputs).
    constants
        Names bound to numbers (parameters): folded into the tree like ``pi``.
    """

    variables: tuple[str, ...]
    constants: dict[str, float]

    def allowed(self) -> str:
        names = [*self.variables, *sorted(self.constants)]
        shown = ", ".join(names[:12]) + (", ..." if len(names) > 12 else "")
        return f"allowed: {shown}, pi, e"


RESERVED = frozenset({"t", "x", "norm", *FUNCTIONS, *CONSTANTS})


def parse_expression(text: str, n: int | None = None, scope: Scope | None = None) -> Expression:
    """Check ``text`` against the grammar (state components x1..xn when ``n`` is given; the
    names of ``scope`` instead of t, x1..xn and norm(x) when it is given).

    Raises
    ------
    ExpressionError
        If the text is too long, not an expression, or uses anything outside the grammar
        (other names, x_k with k > n, attributes, calls of other functions, comparisons, ...).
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
    node = _check(tree.body, 0, 0 if scope is not None else (n or 0), scope)
    uses_state = _uses_state(node)
    return Expression(text, node, uses_state, tree_evaluator(node))


def compile_expression(text: str, n: int | None = None) -> Evaluator:
    """Check ``text`` against the grammar and return f(t) evaluating it on an array of times
    (f(t, X) with a (K, n) array of states when it uses x1..xn or norm(x)).

    Sub-expressions without a variable are folded to numbers once, here; the returned
    function only runs the numpy operations that depend on the variables.

    Raises
    ------
    ExpressionError
        As :func:`parse_expression`.
    """
    return parse_expression(text, n).fn


def _fold(op: Callable, *args: float) -> float:
    with np.errstate(all="ignore"):
        value = float(op(*args))
    if not np.isfinite(value):
        raise ExpressionError("a constant part of the expression is not finite (overflow, "
                              "division by zero or a domain error)")
    return value


def _allowed(n: int) -> str:
    state = f"x1..x{n}, norm(x), " if n > 1 else ("x1, norm(x), " if n == 1 else "")
    return f"allowed: t, {state}pi, e"


def _check(node: ast.AST, depth: int, n: int, scope: Scope | None = None) -> Node:
    """The folded tree of ``node``, every node checked against the grammar (with ``scope``:
    its names only, no t)."""
    if depth > MAX_DEPTH:
        raise ExpressionError(f"expression deeper than {MAX_DEPTH} levels (each operator and "
                              "call is a level, a chain a + b + c + ... one per operator: "
                              "shorten it)")
    if isinstance(node, ast.Constant):
        if isinstance(node.value, bool) or not isinstance(node.value, (int, float)):
            raise ExpressionError(f"only numbers are allowed as constants, got {node.value!r}")
        try:
            value = float(node.value)
        except OverflowError:
            value = float("inf")
        if not np.isfinite(value):
            raise ExpressionError("numbers must be finite")
        return ("const", value)
    if isinstance(node, ast.Name) and scope is not None:
        if node.id in scope.variables:
            return ("x", scope.variables.index(node.id))
        if node.id in scope.constants:
            return ("const", float(scope.constants[node.id]))
        if node.id in CONSTANTS:
            return ("const", CONSTANTS[node.id])
        raise ExpressionError(f"unknown name {node.id!r} ({scope.allowed()})")
    if isinstance(node, ast.Name):
        if node.id == "t":
            return ("t",)
        if node.id in CONSTANTS:
            return ("const", CONSTANTS[node.id])
        match = _STATE_NAME.match(node.id)
        if match and n:
            k = int(match.group(1))
            if k > n:
                raise ExpressionError(f"unknown name {node.id!r}: the state has n = {n} "
                                      f"components ({_allowed(n)})")
            return ("x", k - 1)
        if node.id == "x" and n:
            raise ExpressionError("x is the state vector: use its components x1..x"
                                  f"{n} or norm(x)")
        raise ExpressionError(f"unknown name {node.id!r} ({_allowed(n)})")
    if isinstance(node, ast.UnaryOp) and isinstance(node.op, (ast.UAdd, ast.USub)):
        inner = _check(node.operand, depth + 1, n, scope)
        if isinstance(node.op, ast.UAdd):
            return inner
        if inner[0] == "const":
            return ("const", -inner[1])
        return ("neg", inner)
    if isinstance(node, ast.BinOp) and type(node.op) in _BINOPS:
        op = type(node.op)
        if op is ast.Pow:
            _check_exponent(node.right)
        left = _check(node.left, depth + 1, n, scope)
        right = _check(node.right, depth + 1, n, scope)
        if left[0] == "const" and right[0] == "const":
            return ("const", _fold(_BINOPS[op], left[1], right[1]))
        return ("bin", op, left, right)
    if isinstance(node, ast.Call):
        if not isinstance(node.func, ast.Name) or node.func.id not in (*FUNCTIONS, "norm"):
            name = node.func.id if isinstance(node.func, ast.Name) else "?"
            extra = ", norm" if n else ""
            raise ExpressionError(
                f"unknown function {name!r} (allowed: {', '.join(sorted(FUNCTIONS))}{extra})"
            )
        if node.keywords or len(node.args) != 1:
            raise ExpressionError(f"{node.func.id}() takes exactly one argument")
        if node.func.id == "norm":
            arg = node.args[0]
            if not n:
                raise ExpressionError(f"unknown function 'norm' (allowed: "
                                      f"{', '.join(sorted(FUNCTIONS))})")
            if not (isinstance(arg, ast.Name) and arg.id == "x"):
                raise ExpressionError("norm() takes the state x only: norm(x)")
            return ("norm",)
        arg = _check(node.args[0], depth + 1, n, scope)
        if arg[0] == "const":
            return ("const", _fold(FUNCTIONS[node.func.id], arg[1]))
        return ("call", node.func.id, arg)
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
            raise ExpressionError(f"exponent {sign * float(value.value)!r} is beyond the limit "
                                  f"|exponent| <= {MAX_EXPONENT:g}")
        return
    raise ExpressionError("exponents must be numbers (e.g. t**2), not expressions")


def _uses_state(node: Node) -> bool:
    kind = node[0]
    if kind in ("x", "norm"):
        return True
    if kind in ("const", "t"):
        return False
    return any(_uses_state(c) for c in node[1:] if isinstance(c, tuple))


# ---- the numpy back end -----------------------------------------------------------------
def tree_evaluator(node: Node) -> Evaluator:
    """f(t, X) of a checked, folded tree (the numpy back end; X: (K, number of variables)):
    exactly the numpy operations mmctl always ran for t."""
    if node[0] == "const":
        value = node[1]
        return lambda t, X=None: np.full(np.shape(t), value)
    fn = _vec(node)
    return lambda t, X=None: fn(t, X)


def _vec(node: Node) -> Callable | float:
    kind = node[0]
    if kind == "const":
        return node[1]
    if kind == "t":
        return lambda t, X: t
    if kind == "x":
        k = node[1]
        return lambda t, X: _state(X)[:, k]
    if kind == "norm":
        return lambda t, X: np.sqrt(np.sum(_state(X) ** 2, axis=1))
    if kind == "neg":
        inner = _vec(node[1])
        return lambda t, X: -inner(t, X)
    if kind == "call":
        fn = FUNCTIONS[node[1]]
        arg = _vec(node[2])
        return lambda t, X: fn(arg(t, X))
    op = _BINOPS[node[1]]
    left, right = _vec(node[2]), _vec(node[3])
    if isinstance(left, float):
        return lambda t, X: op(left, right(t, X))
    if isinstance(right, float):
        return lambda t, X: op(left(t, X), right)
    return lambda t, X: op(left(t, X), right(t, X))


def _state(X: np.ndarray | None) -> np.ndarray:
    if X is None:
        raise ExpressionError("this expression uses the state (x1..xn or norm(x)): evaluate "
                              "it with the states X, shape (K, n)")
    return np.atleast_2d(np.asarray(X, dtype=float))


# ---- the stack-machine back end ------------------------------------------------------------
@dataclass(frozen=True)
class Program:
    """Stack-machine code of some expressions (:mod:`mmctl.core.program`).

    Attributes
    ----------
    ops
        (L, 2) int64 instructions (opcode, operand).
    consts
        (C,) float64 constants the instructions refer to.
    ranges
        (E, 2) int64: expression i is ``ops[ranges[i, 0]:ranges[i, 1]]``; an empty range
        (start == stop) marks an expression that is not run in the kernel (it is
        precomputed: it depends on t only).
    depth
        The largest stack any of them needs.
    columns
        The maximal sub-expressions in t alone the code reads as columns (``OP_TCOL k``):
        :meth:`tcols` evaluates them vectorised, with the numpy operations an expression in t
        alone runs.
    """

    ops: np.ndarray
    consts: np.ndarray
    ranges: np.ndarray
    depth: int
    columns: tuple = ()

    @cached_property
    def _column_fns(self) -> tuple[Evaluator, ...]:
        """The numpy evaluator of each column, built once (tcols runs every sample)."""
        return tuple(tree_evaluator(node) for node in self.columns)

    def tcols(self, t: np.ndarray) -> np.ndarray:
        """(K, len(columns)) the t-only sub-expressions at the times ``t``."""
        t = np.atleast_1d(np.asarray(t, dtype=float))
        out = np.empty((t.size, len(self.columns)))
        with np.errstate(all="ignore"):
            for k, fn in enumerate(self._column_fns):
                out[:, k] = fn(t)
        return out


_BIN_CODES = {ast.Add: pm.OP_ADD, ast.Sub: pm.OP_SUB, ast.Mult: pm.OP_MUL, ast.Div: pm.OP_DIV}
# op with a constant on the right / on the left (None: not available, push the constant)
_RIGHT_CONST = {ast.Add: pm.OP_ADDC, ast.Sub: pm.OP_SUBC, ast.Mult: pm.OP_MULC,
                ast.Div: pm.OP_DIVC, ast.Pow: pm.OP_POW}
_LEFT_CONST = {ast.Add: pm.OP_ADDC, ast.Sub: pm.OP_RSUBC, ast.Mult: pm.OP_MULC,
               ast.Div: pm.OP_RDIVC}


def compile_program(trees: Sequence[Node | None]) -> Program:
    """Stack-machine code of the folded ``trees`` (None: an expression left empty).

    A maximal sub-expression in t alone (not a bare number or t) becomes a column, read by
    one instruction and evaluated vectorised per chunk (:meth:`Program.tcols`). A binary
    operation with a constant operand becomes one instruction with that operand (c + e as
    e + c, c * e as e * c: IEEE addition and multiplication are commutative, so the result
    is the same number); everything else is plain postfix order.

    Parameters
    ----------
    trees
        The ``tree`` of each :class:`Expression` to compile (those of phi_1..phi_m of (3),
        then d_1..d_n), None for one that is not run in the kernel.

    Returns
    -------
    Program
        One code for all of them; ``ranges[i]`` is the slice of expression i.
    """
    ops: list[tuple[int, int]] = []
    consts: list[float] = []
    columns: list[Node] = []
    ranges = []
    depth = 1

    def const(v: float) -> int:
        consts.append(float(v))
        return len(consts) - 1

    def emit(node: Node) -> int:
        """Emit ``node``; returns the stack depth its evaluation needs."""
        kind = node[0]
        if kind == "const":
            ops.append((pm.OP_CONST, const(node[1])))
            return 1
        if kind == "t":
            ops.append((pm.OP_T, 0))
            return 1
        if not _uses_state(node):  # a sub-expression in t alone: a precomputed column
            if node not in columns:
                columns.append(node)
            ops.append((pm.OP_TCOL, columns.index(node)))
            return 1
        if kind == "x":
            ops.append((pm.OP_X, node[1]))
            return 1
        if kind == "norm":
            ops.append((pm.OP_NORM, 0))
            return 1
        if kind == "neg":
            d = emit(node[1])
            ops.append((pm.OP_NEG, 0))
            return d
        if kind == "call":
            d = emit(node[2])
            ops.append((pm.OP_FUNC, pm.FUNCTION_CODES[node[1]]))
            return d
        op, left, right = node[1], node[2], node[3]
        if right[0] == "const":
            d = emit(left)
            ops.append((_RIGHT_CONST[op], const(right[1])))
            return d
        if left[0] == "const" and op in _LEFT_CONST:
            d = emit(right)
            ops.append((_LEFT_CONST[op], const(left[1])))
            return d
        d1 = emit(left)
        d2 = emit(right)
        ops.append((_BIN_CODES[op], 0))
        return max(d1, d2 + 1)

    for tree in trees:
        start = len(ops)
        if tree is not None:
            depth = max(depth, emit(tree))
        ranges.append((start, len(ops)))
    return Program(
        ops=np.array(ops, dtype=np.int64).reshape(-1, 2),
        consts=np.array(consts, dtype=float),
        ranges=np.array(ranges, dtype=np.int64).reshape(-1, 2),
        depth=depth,
        columns=tuple(columns),
    )


def run(program: Program, i: int, t: float, x: np.ndarray) -> float:
    """Expression ``i`` of ``program`` at (t, x), by the interpreter the kernel runs (plain
    Python; the compiled kernel gives the same number)."""
    start, stop = program.ranges[i]
    stack = np.empty(program.depth)
    return pm._interpreted(program.ops, program.consts, int(start), int(stop), float(t),
                           np.asarray(x, dtype=float), program.tcols(np.array([t])), 0, stack)


class Disturbance:
    """``width`` expressions (m for phi, n for the unmatched d); ``Disturbance([], m)`` means
    none (zeros). ``n``: the state dimension, which allows x1..xn and norm(x).

    Calling it on an array of K times (and, if it uses the state, a (K, n) array of states)
    returns an array of shape (K, width). :meth:`precompute` evaluates the expressions in t
    alone (those the kernel does not run) and leaves zeros for the others; :attr:`program`
    holds the stack code of the state-dependent ones.
    """

    def __init__(self, exprs: Sequence[str], m: int, n: int | None = None) -> None:
        self.exprs = list(exprs)
        self.m = m
        self.n = n
        self._parsed = [parse_expression(e, n) for e in self.exprs]
        self.state_dependent = tuple(p.uses_state for p in self._parsed)
        self.program = compile_program(self.program_trees()) if self.uses_state else None

    def program_trees(self) -> list[Node | None]:
        """The folded tree of each state-dependent expression, None for the others (what the
        kernel's program is compiled from, with :func:`compile_program`)."""
        return [p.tree if p.uses_state else None for p in self._parsed]

    @property
    def uses_state(self) -> bool:
        """Whether any expression depends on the state (then it runs in the kernel)."""
        return any(self.state_dependent)

    def __call__(self, t: np.ndarray, X: np.ndarray | None = None) -> np.ndarray:
        t = np.atleast_1d(np.asarray(t, dtype=float))
        out = np.zeros((t.size, self.m))
        with np.errstate(all="ignore"):
            for i, p in enumerate(self._parsed):
                out[:, i] = p.fn(t, X)
        return out

    def precompute(self, t: np.ndarray) -> np.ndarray:
        """(K, width): the expressions in t alone at the times ``t``, 0 for the others."""
        t = np.atleast_1d(np.asarray(t, dtype=float))
        out = np.zeros((t.size, self.m))
        with np.errstate(all="ignore"):
            for i, p in enumerate(self._parsed):
                if not p.uses_state:
                    out[:, i] = p.fn(t)
        return out
