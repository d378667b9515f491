"""The fine-step loop between two samples, in plain numpy and compiled with numba.

One call advances the plant over the fine steps of one sample interval (Section III-A):
s = B+(x - x0) - int u0 (5), u1 = -beta(x) s/||s|| (6), x+ = Ad x + Bd (u0 + u1 + phi) with
the exact ZOH matrices of the active model alpha. The disturbance samples ``phi`` and the
model indices ``alpha`` are computed beforehand (vectorised), so any expression stays
allowed. The numba-compiled kernel is the default; ``MMCTL_JIT=0`` runs the same function
interpreted (slow; the reference the tests compare the compiled one with).
"""

from __future__ import annotations

import os
from collections.abc import Callable

import numpy as np

Kernel = Callable[..., None]


def fine_steps(x, x0, int_u0, u0, tau, Bp, Ad, Bd, alpha, phi, gain, offset, bmax, enabled,
               j0, rec, lo, hi, lo_all, hi_all, bound, X, S, U1, acc) -> int:
    """Advance ``x`` and ``int_u0`` in place over len(alpha) fine steps.

    Steps j = j0, j0 + rec, ... are written to the rows of X, S, U1 (state, sliding variable and
    u1 at the start of the step). ``acc`` accumulates the run metrics over every step:
    acc[0] += ||x||^2 tau (ISE), acc[1] = max |s_i|, acc[2] = max violation of the active
    model's box (lo[alpha], hi[alpha]), acc[3] = max violation of the box (lo_all, hi_all).

    Returns -1, or the index of the first step whose state is not finite or exceeds ``bound``
    in absolute value (the loop stops there, before recording that step).

    Written as scalar loops so that the interpreted and the compiled version perform the
    same floating-point operations in the same order (their traces are bit-identical).
    """
    n = x.shape[0]
    m = u0.shape[0]
    s = np.empty(m)
    v = np.empty(m)
    xn = np.empty(n)
    ise = acc[0]
    smax = acc[1]
    vmax = acc[2]
    vmax_all = acc[3]
    r = 0
    countdown = j0  # steps until the next recorded one
    stop = -1
    for j in range(alpha.shape[0]):
        a = alpha[j]
        for k in range(n):
            if not abs(x[k]) <= bound:  # also catches NaN
                stop = j
        if stop >= 0:
            break
        ss = 0.0
        for i in range(m):
            si = -int_u0[i]
            for k in range(n):
                si += Bp[i, k] * (x[k] - x0[k])
            s[i] = si
            ss += si * si
            if abs(si) > smax:
                smax = abs(si)
        xx = 0.0
        for k in range(n):
            xk = x[k]
            xx += xk * xk
            viol = max(xk - hi[a, k], lo[a, k] - xk)
            if viol > vmax:
                vmax = viol
            viol = max(xk - hi_all[k], lo_all[k] - xk)
            if viol > vmax_all:
                vmax_all = viol
        ise += xx * tau
        coef = 0.0
        if enabled and ss > 0.0:
            beta = gain * np.sqrt(xx) + offset
            if beta > bmax:
                beta = bmax
            coef = -beta / np.sqrt(ss)
        record = countdown == 0
        for i in range(m):
            u1 = coef * s[i]
            v[i] = u0[i] + u1 + phi[j, i]
            if record:
                S[r, i] = s[i]
                U1[r, i] = u1
        if record:
            for k in range(n):
                X[r, k] = x[k]
            r += 1
            countdown = rec
        countdown -= 1
        for q in range(n):
            xq = 0.0
            for k in range(n):
                xq += Ad[a, q, k] * x[k]
            for i in range(m):
                xq += Bd[a, q, i] * v[i]
            xn[q] = xq
        for q in range(n):
            x[q] = xn[q]
        for i in range(m):
            int_u0[i] += u0[i] * tau
    acc[0] = ise
    acc[1] = smax
    acc[2] = vmax
    acc[3] = vmax_all
    return stop


_COMPILED: Kernel | None = None


def get_kernel() -> tuple[Kernel, str]:
    """The compiled kernel when numba is available and MMCTL_JIT is not 0, else interpreted."""
    global _COMPILED
    if os.environ.get("MMCTL_JIT", "1") == "0":
        return fine_steps, "python"
    if _COMPILED is None:
        try:
            import numba
        except ImportError:
            return fine_steps, "python"
        _COMPILED = numba.njit(cache=True, fastmath=False, nogil=True)(fine_steps)
    return _COMPILED, "numba"
