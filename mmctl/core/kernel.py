"""The fine-step loop between two samples, in plain numpy and compiled with numba.

One call advances the plant over the fine steps of one sample interval (Section III-A):
s = B+(x - x0) - int u0 (5), u1 = -beta(x) s/||s|| (6) (the helpers of :mod:`mmctl.core.ism`,
shared with :class:`~mmctl.core.ism.ISMLaw`), x+ = Ad x + Bd (u0 + u1 + phi) with
the exact ZOH matrices of the active model alpha. With ``tank`` set, the plant is instead the
nonlinear tank cascade of :class:`~mmctl.core.models.NonlinearFourTank`, stepped by explicit
Euler on the levels h = href + x with saturated pump flows and mass-conserving outflows.
The disturbance samples ``phi`` and the model indices ``alpha`` are computed beforehand
(vectorised), so any expression stays allowed. The numba-compiled kernel is the default;
``MMCTL_JIT=0`` runs the same function interpreted (slow; the reference the tests compare
the compiled one with).
"""

from __future__ import annotations

import os
import types
from collections.abc import Callable

import numpy as np

from mmctl.core import ism
from mmctl.core.ism import ism_u1_into, sliding_variable_into

Kernel = Callable[..., None]


def fine_steps(x, x0, int_u0, u0, tau, Bp, Ad, Bd, alpha, phi, gain, offset, bmax, enabled,
               j0, rec, lo, hi, lo_all, hi_all, ulo, uhi, slim, bound, X, S, U1, acc,
               tank, area, aout, drain, G, href, qref, qlo, qhi, fscale, H, QP, QO) -> int:
    """Advance ``x`` and ``int_u0`` in place over len(alpha) fine steps.

    Steps j = j0, j0 + rec, ... are written to the rows of X, S, U1 (state, sliding variable and
    u1 at the start of the step). ``acc`` accumulates the run metrics over every step:
    acc[0] += ||x||^2 tau (ISE), acc[1] = max |s_i|, acc[2] = max violation of the active
    model's box (lo[alpha], hi[alpha]), acc[3] = max violation of the box (lo_all, hi_all),
    acc[4] += ||u0 + u1||^2 tau (input effort; that of u0 alone is ||u0||^2 tau per step,
    added by the caller), acc[6] = max violation of the input box (ulo, uhi) by u = u0 + u1,
    acc[7] = the index j (in this call) of the first step at which max |s_i| over the run
    exceeds ``slim`` (sliding mode lost; checked only when the maximum grows), left as it is
    when it was set before this call (>= 0) or no step exceeds it (-1).

    Nonlinear tanks (``tank`` true; the Ad, Bd arguments are then unused): the pump flows
    q = clip(qref + u0 + u1 + phi, qlo, qhi) (input unit) enter tank k at the rate
    (G q)_k (m^3/s, G = Gamma * flow scale); tank k loses aout_k sqrt(h_k) (aout = a sqrt(2g)),
    never more than it holds plus what enters it during the step, into tank drain[k] (or out
    of the process when -1; drain[k] < k); then h_k += tau (inflow_k - outflow_k) / area_k.
    So the volume of every tank changes by exactly tau times its net flow (mass balance).
    Recorded rows also get H = levels (m), QP = pump flows and QO = outflows (input unit).

    Returns -1, or the index of the first step whose state is not finite or exceeds ``bound``
    in absolute value (the loop stops there, before recording that step).

    Written as scalar loops so that the interpreted and the compiled version perform the
    same floating-point operations in the same order (their traces are bit-identical).
    """
    n = x.shape[0]
    m = u0.shape[0]
    s = np.empty(m)
    u1v = np.empty(m)
    v = np.empty(m)
    xn = np.empty(n)
    qv = np.empty(m)
    fin = np.empty(n)
    fout = np.empty(n)
    ise = acc[0]
    effort = acc[4]
    smax = acc[1]
    vmax = acc[2]
    vmax_all = acc[3]
    umax = acc[6]
    lost = acc[7]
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
        ss = sliding_variable_into(Bp, x, x0, int_u0, s)
        for i in range(m):
            if abs(s[i]) > smax:
                smax = abs(s[i])
                if smax > slim and lost < 0.0:
                    lost = j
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
        ism_u1_into(xx, s, ss, gain, offset, bmax, enabled, u1v)
        record = countdown == 0
        uu = 0.0
        for i in range(m):
            u1 = u1v[i]
            ui = u0[i] + u1
            uu += ui * ui
            viol = max(ui - uhi[i], ulo[i] - ui)
            if viol > umax:
                umax = viol
            v[i] = ui + phi[j, i]
            if record:
                S[r, i] = s[i]
                U1[r, i] = u1
        effort += uu * tau
        if tank:
            for i in range(m):
                qi = qref[i] + v[i]
                if qi < qlo[i]:
                    qi = qlo[i]
                if qi > qhi[i]:
                    qi = qhi[i]
                qv[i] = qi
            for k in range(n):
                f = 0.0
                for i in range(m):
                    f += G[k, i] * qv[i]
                fin[k] = f
            for kk in range(n):
                k = n - 1 - kk
                hk = href[k] + x[k]
                out = 0.0
                if hk > 0.0:
                    out = aout[k] * np.sqrt(hk)
                    cap = area[k] * hk / tau + fin[k]
                    if out > cap:
                        out = cap
                fout[k] = out
                if drain[k] >= 0:
                    fin[drain[k]] += out
        if record:
            for k in range(n):
                X[r, k] = x[k]
            if tank:
                for k in range(n):
                    H[r, k] = href[k] + x[k]
                    QO[r, k] = fout[k] / fscale
                for i in range(m):
                    QP[r, i] = qv[i]
            r += 1
            countdown = rec
        countdown -= 1
        if tank:
            for k in range(n):
                xk = x[k] + tau * (fin[k] - fout[k]) / area[k]
                if href[k] + xk < 0.0:  # only by rounding: the outflow is capped
                    xk = -href[k]
                xn[k] = xk
        else:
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
    acc[4] = effort
    acc[6] = umax
    acc[7] = lost
    return stop


_COMPILED: Kernel | None = None


def _njit(numba, fn, **callees):
    """``fn`` compiled, with the globals named in ``callees`` bound to those (compiled)
    functions instead of the module's plain Python ones (which the interpreted path keeps)."""
    ns = dict(fn.__globals__)
    ns.update(callees)
    copy = types.FunctionType(fn.__code__, ns, fn.__name__, fn.__defaults__, fn.__closure__)
    copy.__qualname__ = fn.__qualname__
    copy.__doc__ = fn.__doc__
    return numba.njit(cache=True, fastmath=False, nogil=True)(copy)


def _source_stamp(*modules) -> tuple:
    """(mtime, size) of the source files of ``modules``."""
    out = []
    for mod in modules:
        st = os.stat(mod.__file__)
        out.append((st.st_mtime, st.st_size))
    return tuple(out)


def compile_kernel():
    """The numba-compiled :func:`fine_steps` (and the ISM helpers it calls).

    numba's cache only checks the source file of the function it compiles, not those of the
    functions it calls (numba documents this limitation); so the kernel's cache entry is stamped
    with the source files of the callees' modules too, and is recompiled when one changes.
    """
    import numba

    beta = _njit(numba, ism.ism_beta)
    helpers = {
        "sliding_variable_into": _njit(numba, ism.sliding_variable_into),
        "ism_u1_into": _njit(numba, ism.ism_u1_into, ism_beta=beta),
    }
    kernel = _njit(numba, fine_steps, **helpers)
    cache_file = getattr(getattr(kernel, "_cache", None), "_cache_file", None)
    if cache_file is not None and hasattr(cache_file, "_source_stamp"):
        cache_file._source_stamp = (cache_file._source_stamp, _source_stamp(ism))
    return kernel


def get_kernel() -> tuple[Kernel, str]:
    """The compiled kernel when numba is available and MMCTL_JIT is not 0, else interpreted."""
    global _COMPILED
    if os.environ.get("MMCTL_JIT", "1") == "0":
        return fine_steps, "python"
    if _COMPILED is None:
        try:
            _COMPILED = compile_kernel()
        except ImportError:
            return fine_steps, "python"
    return _COMPILED, "numba"
