"""A stack machine for the disturbance expressions that depend on the state.

An expression of :mod:`mmctl.core.disturbance` that uses x1..xn or norm(x) cannot be
precomputed over a chunk of times: it is evaluated at every fine step inside the kernel, from
the state at the start of the step. The whitelisted, constant-folded expression is compiled
(by :func:`mmctl.core.disturbance.compile_program`) into instructions of this machine, two
int64 per instruction (opcode, operand) in an ``(L, 2)`` array, and a float64 array of
constants; :func:`run_program` interprets a slice of them. Nothing is generated as source
and nothing is recompiled per expression: the one interpreter is compiled with the kernel.
Its maximal sub-expressions in t alone (``sin(3*pi*t)`` in ``x1*sin(3*pi*t)``) are not run
here: they are evaluated vectorised over the chunk, like an expression in t alone, and the
program reads them as columns (``OP_TCOL``).

The machine keeps the top of the stack in a local variable (``top``); ``stack`` holds the
values below it. Opcodes are grouped (pushes, operations with a constant, unary, binary) so
that an instruction is dispatched by a few comparisons.

Floating-point semantics are those of IEEE double and the C library (libm), identical in
the compiled and the interpreted kernel: numba calls libm for ``math.sin`` etc., and the
interpreted kernel calls the same functions through :func:`unary_checked` and
:func:`power_checked`, which only replace Python's exceptions (``math.log(0)`` raises where
libm returns -inf) by libm's results. A division by zero gives +-inf or NaN (as IEEE, not
an exception in either kernel). A non-finite value then stops the run as ``diverged`` when
it reaches the state.
"""

from __future__ import annotations

import math
import types

# opcodes (column 0 of an instruction); the operand (column 1) is a constant's index, a state
# component (0-based), a column of the precomputed t-only sub-expressions or a function code.
# pushes (< OP_ADDC): the previous top goes to the stack
OP_CONST = 0  # push consts[arg]
OP_T = 1  # push t
OP_X = 2  # push x[arg]
OP_TCOL = 3  # push tcols[j, arg] (a sub-expression in t alone, precomputed for step j)
OP_NORM = 4  # push ||x||_2 (summed in index order)
# operations with a constant operand c = consts[arg] (< OP_NEG)
OP_ADDC = 5  # top = top + c
OP_SUBC = 6  # top = top - c
OP_RSUBC = 7  # top = c - top
OP_MULC = 8  # top = top * c
OP_DIVC = 9  # top = top / c
OP_RDIVC = 10  # top = c / top
OP_POW = 11  # top = top ** c (exponents are constants in the grammar)
# unary (< OP_ADD)
OP_NEG = 12  # top = -top
OP_FUNC = 13  # top = f(top), f = arg (F_* below)
# binary: a = pop (the value below the top); top = a (op) top
OP_ADD = 14
OP_SUB = 15
OP_MUL = 16
OP_DIV = 17

# function codes (operand of OP_FUNC)
F_SIN, F_COS, F_TAN, F_EXP, F_LOG, F_SQRT, F_ABS, F_TANH = range(8)
FUNCTION_CODES = {"sin": F_SIN, "cos": F_COS, "tan": F_TAN, "exp": F_EXP, "log": F_LOG,
                  "sqrt": F_SQRT, "abs": F_ABS, "tanh": F_TANH}


def unary(code, a) -> float:
    """f(a) for the function ``code`` (F_*), with libm's IEEE results (compiled by numba)."""
    if code == F_SIN:
        return math.sin(a)
    if code == F_COS:
        return math.cos(a)
    if code == F_TAN:
        return math.tan(a)
    if code == F_EXP:
        return math.exp(a)
    if code == F_LOG:
        return math.log(a)
    if code == F_SQRT:
        return math.sqrt(a)
    if code == F_ABS:
        return abs(a)
    return math.tanh(a)


def power(a, b) -> float:
    """a ** b with libm's pow (compiled by numba)."""
    return math.pow(a, b)


def unary_checked(code, a) -> float:
    """:func:`unary` in plain Python: where Python raises (ValueError, OverflowError) the
    result libm returns instead (what the compiled kernel computes)."""
    try:
        return unary(code, a)
    except OverflowError:  # exp of a large argument
        return math.inf
    except ValueError:  # domain: sin/cos/tan of +-inf, log of <= 0, sqrt of < 0
        if code == F_LOG and a == 0.0:
            return -math.inf
        return math.nan


def _odd_integer(b) -> bool:
    return b == math.floor(b) and abs(b) < 2.0**53 and math.fmod(b, 2.0) != 0.0


def power_checked(a, b) -> float:
    """:func:`power` in plain Python, with libm's results where ``math.pow`` raises: a
    negative base to a non-integer power is NaN, 0 to a negative power and an overflow are
    infinite (negative for a negative base and an odd integer exponent, C99 F.9.4.4)."""
    try:
        return math.pow(a, b)
    except OverflowError:
        return -math.inf if a < 0.0 and _odd_integer(b) else math.inf
    except ValueError:
        if a == 0.0:  # b < 0
            return math.copysign(math.inf, a) if _odd_integer(b) else math.inf
        return math.nan


def divide(a, b) -> float:
    """a / b with IEEE results for b = 0 (+-inf, NaN for 0/0), which neither Python nor numba
    (error model "python") returns on its own."""
    if b != 0.0:
        return a / b
    if a != a or a == 0.0:
        return math.nan
    return math.copysign(math.inf, a) * math.copysign(1.0, b)


def run_program(ops, consts, start, stop, t, x, tcols, j, stack) -> float:
    """Evaluate instructions ``ops[start:stop]`` at time ``t``, state ``x`` and step ``j`` of
    the precomputed columns ``tcols`` (K, C); returns the value it leaves. ``stack`` is
    scratch of at least the program's depth (see :class:`mmctl.core.disturbance.Program`)."""
    sp = 0
    top = 0.0
    for k in range(start, stop):
        op = ops[k, 0]
        arg = ops[k, 1]
        if op < OP_ADDC:  # a push: the previous top (garbage before the first) goes below
            stack[sp] = top
            sp += 1
            if op == OP_TCOL:
                top = tcols[j, arg]
            elif op == OP_X:
                top = x[arg]
            elif op == OP_CONST:
                top = consts[arg]
            elif op == OP_T:
                top = t
            else:  # OP_NORM
                acc = 0.0
                for i in range(x.shape[0]):
                    acc += x[i] * x[i]
                top = math.sqrt(acc)
        elif op < OP_NEG:
            c = consts[arg]
            if op == OP_MULC:
                top = top * c
            elif op == OP_ADDC:
                top = top + c
            elif op == OP_SUBC:
                top = top - c
            elif op == OP_RSUBC:
                top = c - top
            elif op == OP_DIVC:
                top = divide(top, c)
            elif op == OP_RDIVC:
                top = divide(c, top)
            else:  # OP_POW
                top = power(top, c)
        elif op < OP_ADD:
            if op == OP_FUNC:
                top = unary(arg, top)
            else:  # OP_NEG
                top = -top
        else:
            sp -= 1
            a = stack[sp]
            if op == OP_MUL:
                top = a * top
            elif op == OP_ADD:
                top = a + top
            elif op == OP_SUB:
                top = a - top
            else:  # OP_DIV
                top = divide(a, top)
    return top


def _interpreted_copy():
    """:func:`run_program` for plain Python: its globals ``unary`` and ``power`` are the
    checked versions (the compiled kernel binds the libm ones)."""
    ns = dict(run_program.__globals__)
    ns.update(unary=unary_checked, power=power_checked)
    return types.FunctionType(run_program.__code__, ns, "run_program")


_interpreted = _interpreted_copy()
