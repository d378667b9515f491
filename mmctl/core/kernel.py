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


def fine_steps(x, x0, int_u0, u0, tau, Bp, Ad, Bd, alpha, phi, gain, offset, bmax,
                      enabled, X, S, U1) -> None:
    """Advance ``x`` and ``int_u0`` in place over len(alpha) fine steps; fill X, S, U1.

    Written as scalar loops so that the interpreted and the compiled version perform the
    same floating-point operations in the same order (their traces are bit-identical).
    """
    n = x.shape[0]
    m = u0.shape[0]
    s = np.empty(m)
    v = np.empty(m)
    xn = np.empty(n)
    for j in range(alpha.shape[0]):
        ss = 0.0
        for i in range(m):
            acc = 0.0
            for k in range(n):
                acc += Bp[i, k] * (x[k] - x0[k])
            s[i] = acc - int_u0[i]
            ss += s[i] * s[i]
        ns = np.sqrt(ss)
        xx = 0.0
        for k in range(n):
            xx += x[k] * x[k]
            X[j, k] = x[k]
        coef = 0.0
        if enabled and ns > 0.0:
            beta = gain * np.sqrt(xx) + offset
            if beta > bmax:
                beta = bmax
            coef = -beta / ns
        for i in range(m):
            S[j, i] = s[i]
            u1 = coef * s[i]
            U1[j, i] = u1
            v[i] = u0[i] + u1 + phi[j, i]
        a = alpha[j]
        for r in range(n):
            acc = 0.0
            for k in range(n):
                acc += Ad[a, r, k] * x[k]
            for i in range(m):
                acc += Bd[a, r, i] * v[i]
            xn[r] = acc
        for r in range(n):
            x[r] = xn[r]
        for i in range(m):
            int_u0[i] += u0[i] * tau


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
