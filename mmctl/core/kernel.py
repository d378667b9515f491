"""The fine-step loop between two samples, in plain numpy and compiled with numba.

One call advances the plant over the fine steps of one sample interval (Section III-A):
s = B+(x - x0) - int u0 (5), u1 = -beta(x) s/||s|| (6) (the helpers of :mod:`mmctl.core.ism`,
shared with :class:`~mmctl.core.ism.ISMLaw`), then one step of the plant under the input
u0 + u1 + phi: a :class:`~mmctl.core.plants.Plant` (the linear multi-model with the exact ZOH
matrices of the active model alpha, or the nonlinear tank cascade), whose ``step`` the kernel
is bound to. The arguments come in a few namedtuples (numba compiles them as structs): the
plant's data, :class:`ISMArgs`, :class:`Limits`, :class:`Buffers`.
The model indices ``alpha``, the disturbance expressions in t alone and the noise are
computed beforehand for each chunk (vectorised); expressions that use the state (x1..xn,
norm(x)) are evaluated at every fine step by the stack machine of :mod:`mmctl.core.program`
(:class:`DisturbanceArgs`), from the state at the start of the step. The numba-compiled kernel
is the default;
``MMCTL_JIT=0`` runs the same function interpreted (slow; the reference the tests compare
the compiled one with).
"""

from __future__ import annotations

import hashlib
import os
import sys
import types
from collections.abc import Callable
from typing import TYPE_CHECKING, NamedTuple

import numpy as np

from mmctl.core import ism, program
from mmctl.core.ism import ism_u1_into, sliding_variable_into
from mmctl.core.program import run_program

if TYPE_CHECKING:
    from mmctl.core.plants import Plant

Kernel = Callable[..., None]


class ISMArgs(NamedTuple):
    """The ISM law (5)-(6) of one run: s = B+(x - x0) - int u0, beta(x) (see ISMLaw)."""

    Bp: np.ndarray  # (m, n)
    x0: np.ndarray  # (n,)
    gain: float
    offset: float
    beta_max: float
    enabled: bool


class Limits(NamedTuple):
    """The boxes the metrics are measured against and the divergence bound."""

    lo: np.ndarray  # (N, n) state box of each model
    hi: np.ndarray
    lo_all: np.ndarray  # (n,) the intersection of all the boxes
    hi_all: np.ndarray
    ulo: np.ndarray  # (m,) input box U
    uhi: np.ndarray
    slim: float  # max |s_i| above which the sliding mode counts as lost
    bound: float  # divergence bound on |x_k|
    v0: np.ndarray  # (N, n) how far x0 itself is outside each model's box (>= 0)
    settle2: float  # (settle ||x0||)^2: settling_time's threshold on ||x||^2


class DisturbanceArgs(NamedTuple):
    """The disturbances of one run as the kernel applies them.

    phi_i (matched, input unit) is the expression i: precomputed when ``phi_prog[i]`` is an
    empty range, else ``run_program`` of ``ops[phi_prog[i, 0]:phi_prog[i, 1]]`` at (t, x);
    plus the noise of the step when there is noise. With ``clip``, phi is then scaled
    radially onto the ball ||phi|| <= gamma ||x|| + delta (Assumption A2). d_k (unmatched,
    state unit per second) likewise from ``d_prog`` (nd = n rows, or 0: no unmatched term).
    """

    ops: np.ndarray  # (L, 2) int64 stack-machine code (mmctl.core.program)
    consts: np.ndarray  # (C,) its constants
    phi_prog: np.ndarray  # (m, 2) int64 [start, stop) of each phi_i
    d_prog: np.ndarray  # (nd, 2) int64 [start, stop) of each d_k
    stack: np.ndarray  # (depth,) scratch of the stack machine
    gamma: float  # the bound gamma ||x|| + delta of Assumption A2
    delta: float
    clip: bool


class Buffers(NamedTuple):
    """Recorded rows: state, sliding variable, u1, the applied phi and d (at the start of the
    step) and the plant's extras (its ``extras`` side by side)."""

    X: np.ndarray  # (K, n)
    S: np.ndarray  # (K, m)
    U1: np.ndarray  # (K, m)
    E: np.ndarray  # (K, width of the extras)
    PHI: np.ndarray  # (K, m)
    D: np.ndarray  # (K, nd)


def empty_buffers(rows: int, n: int, m: int, ne: int, nd: int) -> Buffers:
    """Uninitialised buffers for ``rows`` recorded steps."""
    return Buffers(np.empty((rows, n)), np.empty((rows, m)), np.empty((rows, m)),
                   np.empty((rows, ne)), np.empty((rows, m)), np.empty((rows, nd)))


# the entries of the metric accumulator ``acc`` (float64 array of length N_ACC)
(ACC_ISE, ACC_MAX_S, ACC_VIOL, ACC_VIOL_ALL, ACC_EFFORT, ACC_EFFORT_U0, ACC_UVIOL, ACC_LOST,
 ACC_PHI_SUP, ACC_A2, ACC_CLIPPED, ACC_EXCESS, ACC_EXCESS_T, ACC_OUT_T, ACC_PHI_BAD,
 ACC_PHI_BAD_T) = range(16)
N_ACC = 16
PHI_HUGE = 1.0e154  # ||phi||^2 above this (rare): phi is checked component by component


def new_accumulator() -> np.ndarray:
    """``acc`` before the first step: zeros, no step lost (-1), A2 margin -inf, no box excess
    (time -1), no step above the settling threshold (time -1)."""
    acc = np.zeros(N_ACC)
    acc[ACC_LOST] = -1.0
    acc[ACC_A2] = -np.inf
    acc[ACC_EXCESS_T] = -1.0
    acc[ACC_OUT_T] = -1.0
    acc[ACC_PHI_BAD_T] = -1.0
    return acc


def fine_steps(plant, ism, lim, dist, buf, acc, x, int_u0, u0, tau, t, alpha, phi, noise, dpre,
               tcols, j0, rec) -> int:
    """Advance ``x`` and ``int_u0`` in place over len(alpha) fine steps.

    ``plant`` is the data of a :class:`~mmctl.core.plants.Plant` (the compiled kernel is bound
    to its ``step`` as ``plant_step``), ``ism`` an :class:`ISMArgs`, ``lim`` :class:`Limits`,
    ``dist`` :class:`DisturbanceArgs`, ``buf`` :class:`Buffers`. Per step j of the chunk:
    ``t[j]`` its time, ``alpha[j]`` the active model, ``phi[j]`` the precomputed phi (the
    expressions in t alone), ``noise[j]`` the noise added to phi (``noise`` has 0 rows: no
    noise), ``dpre[j]`` the precomputed unmatched d, ``tcols[j]`` the t-only sub-expressions
    of the state-dependent ones (:class:`~mmctl.core.disturbance.Program`). Steps j = j0,
    j0 + rec, ... are written
    to the rows of the buffers (state, sliding variable, u1, applied phi and d, and the
    plant's extras at the start of the step). ``acc`` accumulates the run metrics over every
    step: acc[ACC_ISE] += ||x||^2 tau, acc[ACC_MAX_S] = max |s_i|, acc[ACC_VIOL] = max
    violation of the active model's box (lo[alpha], hi[alpha]), acc[ACC_VIOL_ALL] = max
    violation of the box (lo_all, hi_all), acc[ACC_EFFORT] += ||u0 + u1||^2 tau (input effort;
    that of u0 alone, acc[ACC_EFFORT_U0], is ||u0||^2 tau per step, added by the caller),
    acc[ACC_UVIOL] = max violation of the input box (ulo, uhi) by u = u0 + u1, acc[ACC_LOST] =
    the index j (in this call) of the first step at which max |s_i| over the run exceeds
    ``slim`` (sliding mode lost; checked only when the maximum grows), left as it is when it
    was set before this call (>= 0) or no step exceeds it (-1); acc[ACC_PHI_SUP] = max
    ||phi||^2 of the applied phi, acc[ACC_A2] = max of ||phi|| - (gamma ||x|| + delta) (Assumption A2
    holds at every step iff it is <= 0), acc[ACC_CLIPPED] += 1 per step whose phi was clipped,
    acc[ACC_EXCESS] = max over components of the active model's box violation beyond x0's own
    (x_k outside [lo, hi] of model alpha by more than ``lim.v0[alpha, k]``) and
    acc[ACC_EXCESS_T] the time of that maximum (-1: none above 0), acc[ACC_OUT_T] = the time
    of the last step whose ||x||^2 exceeds ``lim.settle2`` (-1: none), acc[ACC_PHI_BAD] += 1
    per step whose phi (expression plus noise) is not finite and acc[ACC_PHI_BAD_T] the time of
    the first (-1: none): such a step sets acc[ACC_PHI_SUP] and acc[ACC_A2] to NaN (no max
    ||phi|| and no A2 margin exist) and is not clipped (nothing finite to clip to). A finite
    phi whose squared norm overflows is measured and clipped with its norm taken scaled by
    its largest component.

    Returns -1, or the index of the first step whose state is not finite or exceeds
    ``lim.bound`` in absolute value (the loop stops there, before recording that step).

    Written as scalar loops so that the interpreted and the compiled version perform the
    same floating-point operations in the same order (their traces are bit-identical).
    """
    n = x.shape[0]
    m = u0.shape[0]
    ne = buf.E.shape[1]
    nd = dist.d_prog.shape[0]
    X = buf.X
    S = buf.S
    U1 = buf.U1
    E = buf.E
    PHI = buf.PHI
    D = buf.D
    Bp = ism.Bp
    x0 = ism.x0
    lo = lim.lo
    hi = lim.hi
    lo_all = lim.lo_all
    hi_all = lim.hi_all
    ulo = lim.ulo
    uhi = lim.uhi
    slim = lim.slim
    bound = lim.bound
    v0 = lim.v0
    settle2 = lim.settle2
    ops = dist.ops
    consts = dist.consts
    phi_prog = dist.phi_prog
    d_prog = dist.d_prog
    stack = dist.stack
    gamma = dist.gamma
    delta = dist.delta
    clip = dist.clip
    # with gamma = 0 the bound is delta: the A2 margin is sqrt(max ||phi||^2) - delta, and a
    # square root is only taken (to decide a clip exactly) when ||phi||^2 is near delta^2
    per_step = gamma != 0.0
    near = delta * delta * (1.0 - 1e-12)
    has_noise = noise.shape[0] > 0
    has_prog = ops.shape[0] > 0  # some expression depends on the state
    s = np.empty(m)
    u1v = np.empty(m)
    v = np.empty(m)
    ph = np.empty(m)
    dv = np.empty(nd)
    xn = np.empty(n)
    e = np.zeros(ne)
    ise = acc[ACC_ISE]
    effort = acc[ACC_EFFORT]
    smax = acc[ACC_MAX_S]
    vmax = acc[ACC_VIOL]
    vmax_all = acc[ACC_VIOL_ALL]
    umax = acc[ACC_UVIOL]
    lost = acc[ACC_LOST]
    ppmax = acc[ACC_PHI_SUP]  # max ||phi||^2 (sqrt is monotone: its root is max ||phi||)
    a2max = acc[ACC_A2]
    clipped = acc[ACC_CLIPPED]
    excess = acc[ACC_EXCESS]
    excess_t = acc[ACC_EXCESS_T]
    out_t = acc[ACC_OUT_T]
    bad_phi = acc[ACC_PHI_BAD]
    bad_phi_t = acc[ACC_PHI_BAD_T]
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
            if viol - v0[a, k] > excess:
                excess = viol - v0[a, k]
                excess_t = t[j]
            viol = max(xk - hi_all[k], lo_all[k] - xk)
            if viol > vmax_all:
                vmax_all = viol
        ise += xx * tau
        if xx > settle2:
            out_t = t[j]
        # the matched disturbance of the step: expression (precomputed or run here) + noise,
        # clipped onto ||phi|| <= gamma ||x|| + delta when asked (Assumption A2)
        pp = 0.0
        for i in range(m):
            if has_prog and phi_prog[i, 0] < phi_prog[i, 1]:
                p = run_program(ops, consts, phi_prog[i, 0], phi_prog[i, 1], t[j], x, tcols, j,
                                stack)
            else:
                p = phi[j, i]
            if has_noise:
                p = p + noise[j, i]
            ph[i] = p
            pp += p * p
        finite = True
        nbig = 0.0  # ||phi|| taken scaled, when pp overflowed (0: not needed)
        if not pp <= PHI_HUGE:  # rare: a huge or non-finite phi (also NaN)
            big = 0.0
            for i in range(m):
                if not abs(ph[i]) <= 1.7976931348623157e308:
                    finite = False
                elif abs(ph[i]) > big:
                    big = abs(ph[i])
            if not finite:
                bad_phi += 1.0
                if bad_phi_t < 0.0:
                    bad_phi_t = t[j]
                ppmax = np.nan
                a2max = np.nan
            elif pp > 1.7976931348623157e308:
                q2 = 0.0
                for i in range(m):
                    q = ph[i] / big
                    q2 += q * q
                nbig = big * np.sqrt(q2)
        if finite and (per_step or (clip and pp > near)):
            a2 = gamma * np.sqrt(xx) + delta if per_step else delta
            nphi = nbig if nbig > 0.0 else np.sqrt(pp)
            if clip and nphi > a2:
                c = a2 / nphi
                for _ in range(8):  # the scaled norm may exceed a2 by a few ulps: shrink
                    pp = 0.0
                    for i in range(m):
                        q = ph[i] * c
                        pp += q * q
                    if np.sqrt(pp) <= a2:
                        break
                    c = c * (1.0 - 2.2e-16)
                pp = 0.0
                for i in range(m):
                    ph[i] = ph[i] * c
                    pp += ph[i] * ph[i]
                nphi = np.sqrt(pp)
                clipped += 1.0
            if per_step and nphi - a2 > a2max:
                a2max = nphi - a2
        if pp > ppmax:  # (never once ppmax is NaN: a non-finite phi stays the answer)
            ppmax = pp
        for k in range(nd):
            if d_prog[k, 0] < d_prog[k, 1]:
                dv[k] = run_program(ops, consts, d_prog[k, 0], d_prog[k, 1], t[j], x, tcols, j,
                                    stack)
            else:
                dv[k] = dpre[j, k]
        ism_u1_into(xx, s, ss, ism.gain, ism.offset, ism.beta_max, ism.enabled, u1v)
        record = countdown == 0
        uu = 0.0
        for i in range(m):
            u1 = u1v[i]
            ui = u0[i] + u1
            uu += ui * ui
            viol = max(ui - uhi[i], ulo[i] - ui)
            if viol > umax:
                umax = viol
            v[i] = ui + ph[i]
            if record:
                S[r, i] = s[i]
                U1[r, i] = u1
                PHI[r, i] = ph[i]
        effort += uu * tau
        plant_step(plant, x, v, dv, a, tau, xn, e)
        if record:
            for k in range(n):
                X[r, k] = x[k]
            for k in range(ne):
                E[r, k] = e[k]
            for k in range(nd):
                D[r, k] = dv[k]
            r += 1
            countdown = rec
        countdown -= 1
        for q in range(n):
            x[q] = xn[q]
        for i in range(m):
            int_u0[i] += u0[i] * tau
    acc[ACC_ISE] = ise
    acc[ACC_MAX_S] = smax
    acc[ACC_VIOL] = vmax
    acc[ACC_VIOL_ALL] = vmax_all
    acc[ACC_EFFORT] = effort
    acc[ACC_UVIOL] = umax
    acc[ACC_LOST] = lost
    acc[ACC_PHI_SUP] = ppmax
    phisup = np.sqrt(ppmax)
    if not per_step and phisup - delta > a2max:  # max_j sqrt(pp_j) - delta, exactly
        a2max = phisup - delta
    acc[ACC_A2] = a2max
    acc[ACC_PHI_BAD] = bad_phi
    acc[ACC_PHI_BAD_T] = bad_phi_t
    acc[ACC_CLIPPED] = clipped
    acc[ACC_EXCESS] = excess
    acc[ACC_EXCESS_T] = excess_t
    acc[ACC_OUT_T] = out_t
    return stop


def plant_step(p, x, v, d, a, tau, xn, e) -> None:
    """Placeholder: every kernel :func:`get_kernel` returns binds this to a plant's step."""
    raise NotImplementedError("fine_steps runs bound to a plant: use get_kernel(plant)")


_COMPILED: dict[str, Kernel] = {}


def _bind(fn, name: str | None = None, njit=None, **callees):
    """A copy of ``fn`` whose globals named in ``callees`` are those functions instead of the
    module's, compiled with ``njit`` when given (named ``name``: numba's cache file)."""
    ns = dict(fn.__globals__)
    ns.update(callees)
    copy = types.FunctionType(fn.__code__, ns, fn.__name__, fn.__defaults__, fn.__closure__)
    copy.__qualname__ = name or fn.__qualname__
    copy.__doc__ = fn.__doc__
    return copy if njit is None else njit(copy)


def _sources_digest(*modules: types.ModuleType) -> str:
    """A short digest of the source files of ``modules`` (their bytes, in the order given)."""
    h = hashlib.sha256()
    for mod in modules:
        with open(mod.__file__, "rb") as f:
            h.update(hashlib.sha256(f.read()).digest())
    return h.hexdigest()[:16]


def compile_kernel(plant: Plant) -> Kernel:
    """:func:`fine_steps` compiled by numba for ``plant`` (with the ISM helpers and the stack
    machine it calls).

    numba's cache only checks the source file of the function it compiles, not those of the
    functions it calls (numba documents this limitation). The kernel's name, which names its
    cache file, therefore carries a digest of the callees' source files
    (``fine_steps_<plant>_<digest>``): when one of them changes, the kernel is looked up under
    a new name, compiled and cached afresh (the stale entry is left where numba keeps its
    cache). Only numba's public ``njit(cache=True)`` is used; where the cache goes (next to the
    sources, the user-wide directory when they are read-only, or ``NUMBA_CACHE_DIR``) is
    numba's choice.
    """
    import numba  # lazy: the compiler (numba, llvmlite) is heavy; --help must not import it

    njit = numba.njit(cache=True, fastmath=False, nogil=True)
    beta = _bind(ism.ism_beta, njit=njit)
    step_module = sys.modules[plant.step.__module__]
    digest = _sources_digest(ism, program, step_module)
    machine = _bind(program.run_program, njit=numba.njit(cache=True, fastmath=False,
                                                         nogil=True, inline="always"),
                    unary=njit(program.unary), power=njit(program.power),
                    divide=njit(program.divide))
    return _bind(
        fine_steps, f"fine_steps_{plant.name}_{digest}", njit,
        sliding_variable_into=_bind(ism.sliding_variable_into, njit=njit),
        ism_u1_into=_bind(ism.ism_u1_into, njit=njit, ism_beta=beta),
        # a step may run the stack machine too (the equations plant): the compiled one
        plant_step=_bind(plant.step, njit=njit, run_program=machine),
        run_program=machine,
    )


def get_kernel(plant: Plant, jit: bool | None = None) -> tuple[Kernel, str]:
    """The kernel for ``plant``: compiled when ``jit`` (default: numba is available and
    MMCTL_JIT is not 0), else :func:`fine_steps` interpreted (bound to the plant's step)."""
    if jit is None:
        jit = os.environ.get("MMCTL_JIT", "1") != "0"
    if jit:
        if plant.name not in _COMPILED:
            try:
                _COMPILED[plant.name] = compile_kernel(plant)
            except ImportError:
                jit = False
        if jit:
            return _COMPILED[plant.name], "numba"
    step = _bind(plant.step, run_program=program._interpreted)
    return _bind(fine_steps, plant_step=step, run_program=program._interpreted), "python"
