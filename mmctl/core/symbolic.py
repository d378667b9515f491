"""Exact derivatives of the safe expression language (:mod:`mmctl.core.disturbance`).

The checked, constant-folded tree of an expression (its ``tree``) is differentiated by the
rules of calculus into another tree of the same language, so the Jacobian of a plant's
equations is exact up to the rounding of its evaluation (no finite differences, no step to
choose) and can itself be evaluated, compiled or differentiated again. A small differentiator
over the whitelisted tree is used rather than a computer-algebra system built from the text:
the grammar has a dozen node kinds, the rules fit on a page, nothing is parsed twice and no
dependency is added (the tests check it against sympy when it is installed, and against
central differences).

Rules (u, w sub-trees, u' their derivatives, c a number): (u + w)' = u' + w', (u w)' = u' w +
u w', (u / w)' = (u' w - u w') / w**2, (u**c)' = c u**(c - 1) u', sin' = cos, cos' = -sin,
tan' = 1 + tan**2, exp' = exp, log'(u) = 1/u, sqrt'(u) = 0.5 / sqrt(u), abs'(u) = u / abs(u)
(undefined, NaN, at u = 0), tanh' = 1 - tanh**2. Products and sums with the numbers 0 and 1
are simplified as they are built, so that the derivative of a term that does not depend on
the variable is the number 0.
"""

from __future__ import annotations

import ast
from collections.abc import Sequence

import numpy as np

from mmctl.core.disturbance import Node, tree_evaluator

ZERO: Node = ("const", 0.0)
ONE: Node = ("const", 1.0)


def _c(v: float) -> Node:
    return ("const", float(v))


def _is(node: Node, value: float) -> bool:
    return node[0] == "const" and node[1] == value


def add(a: Node, b: Node) -> Node:
    """a + b, with 0 dropped and numbers folded."""
    if _is(a, 0.0):
        return b
    if _is(b, 0.0):
        return a
    if a[0] == "const" and b[0] == "const":
        return _c(a[1] + b[1])
    return ("bin", ast.Add, a, b)


def sub(a: Node, b: Node) -> Node:
    """a - b."""
    if _is(b, 0.0):
        return a
    if _is(a, 0.0):
        return neg(b)
    if a[0] == "const" and b[0] == "const":
        return _c(a[1] - b[1])
    return ("bin", ast.Sub, a, b)


def neg(a: Node) -> Node:
    """-a."""
    if a[0] == "const":
        return _c(-a[1])
    if a[0] == "neg":
        return a[1]
    return ("neg", a)


def mul(a: Node, b: Node) -> Node:
    """a b, with 0 and 1 simplified (0 times anything is the number 0: the derivative of a
    term free of the variable, not an IEEE product that could be NaN)."""
    if _is(a, 0.0) or _is(b, 0.0):
        return ZERO
    if _is(a, 1.0):
        return b
    if _is(b, 1.0):
        return a
    if a[0] == "const" and b[0] == "const":
        return _c(a[1] * b[1])
    return ("bin", ast.Mult, a, b)


def div(a: Node, b: Node) -> Node:
    """a / b."""
    if _is(a, 0.0):
        return ZERO
    if _is(b, 1.0):
        return a
    return ("bin", ast.Div, a, b)


def power(a: Node, c: float) -> Node:
    """a ** c (c a number, as the grammar's exponents)."""
    if c == 1.0:
        return a
    if c == 0.0:
        return ONE
    return ("bin", ast.Pow, a, _c(c))


def call(name: str, a: Node) -> Node:
    return ("call", name, a)


def derivative(node: Node, k: int) -> Node:
    """The tree of d(node)/d(variable k) (``("x", k)`` nodes; t, a number: 0).

    Parameters
    ----------
    node
        A checked, folded tree (:attr:`mmctl.core.disturbance.Expression.tree`).
    k
        The 0-based index of the variable.

    Returns
    -------
    Node
        The derivative, in the same language (``("const", 0.0)`` when node does not depend on
        the variable).

    Raises
    ------
    ValueError
        For ``norm(x)`` (not in the equations' language) or an unknown node.
    """
    kind = node[0]
    if kind == "const" or kind == "t":
        return ZERO
    if kind == "x":
        return ONE if node[1] == k else ZERO
    if kind == "neg":
        return neg(derivative(node[1], k))
    if kind == "call":
        name, u = node[1], node[2]
        du = derivative(u, k)
        if _is(du, 0.0):
            return ZERO
        if name == "sin":
            outer = call("cos", u)
        elif name == "cos":
            outer = neg(call("sin", u))
        elif name == "tan":
            outer = add(ONE, power(call("tan", u), 2.0))
        elif name == "exp":
            outer = call("exp", u)
        elif name == "log":
            outer = div(ONE, u)
        elif name == "sqrt":
            outer = div(_c(0.5), call("sqrt", u))
        elif name == "abs":
            outer = div(u, call("abs", u))
        elif name == "tanh":
            outer = sub(ONE, power(call("tanh", u), 2.0))
        else:
            raise ValueError(f"no derivative rule for the function {name!r}")
        return mul(outer, du)
    if kind == "bin":
        op, u, w = node[1], node[2], node[3]
        du, dw = derivative(u, k), derivative(w, k)
        if op is ast.Add:
            return add(du, dw)
        if op is ast.Sub:
            return sub(du, dw)
        if op is ast.Mult:
            return add(mul(du, w), mul(u, dw))
        if op is ast.Div:
            if _is(dw, 0.0):
                return div(du, w)
            return div(sub(mul(du, w), mul(u, dw)), power(w, 2.0))
        if op is ast.Pow:  # the exponent is a number (the grammar)
            c = w[1]
            return mul(mul(_c(c), power(u, c - 1.0)), du)
    raise ValueError(f"no derivative rule for the node {kind!r}")


def jacobian_trees(trees: Sequence[Node], size: int) -> list[list[Node]]:
    """The trees of d tree_i / d variable_k, i over ``trees``, k < ``size``."""
    return [[derivative(t, k) for k in range(size)] for t in trees]


def evaluate(trees: Sequence[Node], z: np.ndarray) -> np.ndarray:
    """The values of ``trees`` at the variables ``z`` (one vector), with numpy's IEEE
    semantics (a domain error gives NaN or inf, never an exception)."""
    Z = np.atleast_2d(np.asarray(z, dtype=float))
    t = np.zeros(1)
    out = np.empty(len(trees))
    with np.errstate(all="ignore"):
        for i, tree in enumerate(trees):
            out[i] = float(np.asarray(tree_evaluator(tree)(t, Z)).reshape(-1)[0])
    return out


def evaluate_matrix(trees: Sequence[Sequence[Node]], z: np.ndarray) -> np.ndarray:
    """:func:`evaluate` of a matrix of trees (rows of the Jacobian)."""
    return np.array([evaluate(row, z) for row in trees]).reshape(len(trees), -1)
