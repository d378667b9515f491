"""A stack machine for the disturbance expressions that depend on the state.

An expression of :mod:`mmctl.core.disturbance` that uses x1..xn or norm(x) cannot be
precomputed over a chunk of times: it is evaluated at every fine step inside the kernel, from
the state at the start of the step. The whitelisted, constant-folded expression is compiled
(by :func:`mmctl.core.disturbance.compile_program`) into instructions of this machine, two
int64 per instruction (opcode, operand) in an ``(L, 2)`` array, and a float64 array of
constants; :func:`run_program` interprets a slice of them. Nothing is generated as source
and nothing is recompiled per expression: the one interpreter is compiled with the kernel.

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

# opcodes (column 0 of an instruction); the operand (column 1) is a constant's index, a state
# component (0-based) or a function code, as noted
OP_CONST = 0  # push consts[arg]
OP_T = 1  # push t
OP_X = 2  # push x[arg]
OP_NORM = 3  # push ||x||_2 (summed in index order)
OP_NEG = 4  # top = -top
OP_ADD = 5  # b = pop; top = top + b
OP_SUB = 6  # b = pop; top = top - b
OP_MUL = 7  # b = pop; top = top * b
OP_DIV = 8  # b = pop; top = top / b
OP_POW = 9  # top = top ** consts[arg] (exponents are constants in the grammar)
OP_FUNC = 10  # top = f(top), f = arg (F_* below)
OP_ADDC = 11  # top = top + consts[arg]
OP_SUBC = 12  # top = top - consts[arg]
OP_RSUBC = 13  # top = consts[arg] - top
OP_MULC = 14  # top = top * consts[arg]
OP_DIVC = 15  # top = top / consts[arg]
OP_RDIVC = 16  # top = consts[arg] / top

# function codes (operand of OP_FUNC), in the order of mmctl.core.disturbance.FUNCTIONS
F_SIN, F_COS, F_TAN, F_EXP, F_LOG, F_SQRT, F_ABS, F_TANH = range(8)
FUNCTION_CODES = {"sin": F_SIN, "cos": F_COS, "tan": F_TAN, "exp": F_EXP, "log": F_LOG,
                  "sqrt": F_SQRT, "abs": F_ABS, "tanh": F_TANH}


def unary(code, a):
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


def power(a, b):
    """a ** b with libm's pow (compiled by numba)."""
    return math.pow(a, b)


def unary_checked(code, a):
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


def power_checked(a, b):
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


def divide(a, b):
    """a / b with IEEE results for b = 0 (+-inf, NaN for 0/0), which neither Python nor numba
    (error model "python") returns on its own."""
    if b != 0.0:
        return a / b
    if a != a or a == 0.0:
        return math.nan
    return math.copysign(math.inf, a) * math.copysign(1.0, b)


def run_program(ops, consts, start, stop, t, x, stack):
    """Evaluate instructions ``ops[start:stop]`` at time ``t`` and state ``x``; returns the
    value left on the stack. ``stack`` is scratch of at least the program's depth (see
    :class:`mmctl.core.disturbance.Program`)."""
    sp = 0
    for k in range(start, stop):
        op = ops[k, 0]
        arg = ops[k, 1]
        if op == OP_CONST:
            stack[sp] = consts[arg]
            sp += 1
        elif op == OP_T:
            stack[sp] = t
            sp += 1
        elif op == OP_X:
            stack[sp] = x[arg]
            sp += 1
        elif op == OP_NORM:
            acc = 0.0
            for i in range(x.shape[0]):
                acc += x[i] * x[i]
            stack[sp] = math.sqrt(acc)
            sp += 1
        elif op == OP_MULC:
            stack[sp - 1] = stack[sp - 1] * consts[arg]
        elif op == OP_ADDC:
            stack[sp - 1] = stack[sp - 1] + consts[arg]
        elif op == OP_FUNC:
            stack[sp - 1] = unary(arg, stack[sp - 1])
        elif op == OP_ADD:
            sp -= 1
            stack[sp - 1] = stack[sp - 1] + stack[sp]
        elif op == OP_MUL:
            sp -= 1
            stack[sp - 1] = stack[sp - 1] * stack[sp]
        elif op == OP_SUB:
            sp -= 1
            stack[sp - 1] = stack[sp - 1] - stack[sp]
        elif op == OP_DIV:
            sp -= 1
            stack[sp - 1] = divide(stack[sp - 1], stack[sp])
        elif op == OP_NEG:
            stack[sp - 1] = -stack[sp - 1]
        elif op == OP_SUBC:
            stack[sp - 1] = stack[sp - 1] - consts[arg]
        elif op == OP_RSUBC:
            stack[sp - 1] = consts[arg] - stack[sp - 1]
        elif op == OP_DIVC:
            stack[sp - 1] = divide(stack[sp - 1], consts[arg])
        elif op == OP_RDIVC:
            stack[sp - 1] = divide(consts[arg], stack[sp - 1])
        else:  # OP_POW
            stack[sp - 1] = power(stack[sp - 1], consts[arg])
    return stack[0]


def _interpreted_copy():
    """:func:`run_program` for plain Python: its globals ``unary`` and ``power`` are the
    checked versions (the compiled kernel binds the libm ones)."""
    import types

    ns = dict(run_program.__globals__)
    ns.update(unary=unary_checked, power=power_checked)
    return types.FunctionType(run_program.__code__, ns, "run_program")


_interpreted = _interpreted_copy()
