"""Sampled-data closed loop: MPC every Ts, ISM every fine step tau_i, switched plant (3).

At each sample t_k the controller sees x(t_k) and its first move u0 is held over
[t_k, t_k + Ts) (eq. (29)). Inside the interval the ISM term u1 = -beta(x) s/||s|| (6) is
recomputed at every fine step tau_i from s = B+(x - x0) - int u0 (5). Over one fine step the
plant x' = A^alpha x + B(u + phi) is integrated exactly under a zero-order hold of u and phi
(x+ = Ad x + Bd (u + phi(t_i))), so the only discretisation error is that of holding the
switching term and the disturbance for tau_i, which is the ISM's own sampling.

With a :class:`~mmctl.core.models.NonlinearFourTank` the plant is the physical tank cascade
instead (explicit Euler on the levels, flows saturated, levels kept >= 0); the controller and
the ISM are unchanged and see x = h - h_ref.

Uncertainty (not in the paper): phi may depend on the state, phi(t, x) (evaluated at every
fine step from the state at its start, and held over the step as before), seeded noise may be
added to it and the sum clipped to the bound of Assumption A2, and an unmatched term d(t, x)
(n components) may enter the plant, x' = A x + B (u + phi) + d, integrated exactly (linear
plant) under the same hold.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Protocol

import numpy as np

from mmctl.core.controller import STATUSES, ControllerStep
from mmctl.core.disturbance import Disturbance, Program, compile_program
from mmctl.core.ism import ISMLaw
from mmctl.core.kernel import (
    ACC_A2,
    ACC_CLIPPED,
    ACC_EFFORT,
    ACC_EFFORT_U0,
    ACC_EXCESS,
    ACC_EXCESS_T,
    ACC_ISE,
    ACC_LOST,
    ACC_MAX_S,
    ACC_OUT_T,
    ACC_PHI_BAD,
    ACC_PHI_BAD_T,
    ACC_PHI_SUP,
    ACC_UVIOL,
    ACC_VIOL,
    ACC_VIOL_ALL,
    N_ACC,
    DisturbanceArgs,
    ISMArgs,
    Limits,
    empty_buffers,
    get_kernel,
    new_accumulator,
)
from mmctl.core.models import MultiModel, NonlinearFourTank
from mmctl.core.plants import Plant, as_plant
from mmctl.core.settings import SimulationSettings, sliding_loss_threshold
from mmctl.core.uncertainty import NoiseGenerator
from mmctl.errors import Interrupted


class Controller(Protocol):
    def step(self, x: np.ndarray) -> ControllerStep: ...


CHUNK = 1 << 16  # fine steps handled at once (bounds the memory of one sample interval)


class Recorder(Protocol):
    """Receives the trace as it is produced (the core keeps no files)."""

    def fine(self, block: dict[str, np.ndarray]) -> None:
        """Recorded fine steps: t (K,), x (K,n), u, u0, u1 (K,m), s (K,m), phi (K,m) (the
        applied matched disturbance), alpha (K,); with an unmatched disturbance also d (K,n);
        with the nonlinear plant also h (K,n) levels, q (K,m) pump flows, q_out (K,n)
        outflows."""

    def sample(self, t: float, x: np.ndarray, step: ControllerStep) -> None:
        """One controller sample."""


@dataclass(frozen=True)
class Schedule:
    """Active model alpha(t): models[i] (0-based) on [times[i], times[i+1])."""

    times: np.ndarray
    models: np.ndarray

    def at(self, t: np.ndarray) -> np.ndarray:
        idx = np.searchsorted(self.times, t, side="right") - 1
        return self.models[np.clip(idx, 0, None)]


@dataclass
class SimulationResult:
    """Metrics accumulated over every fine step (not only the recorded ones)."""

    x_final: np.ndarray
    ise: float
    input_effort: float
    input_effort_u0: float
    max_abs_s: float
    max_violation: float
    max_violation_all: float
    status_counts: dict[str, int]
    samples: int
    fine_steps: int
    controller_time: float
    fine_time: float
    status: str = "complete"
    diverged_at: float | None = None
    max_input_violation: float = 0.0
    sliding_lost_at: float | None = None
    max_norm_phi: float = 0.0  # max ||phi|| of the applied phi over every fine step
    a2_margin: float = -np.inf  # max of ||phi|| - (gamma ||x|| + delta) over every fine step
    clipped_steps: int = 0  # fine steps whose phi was clipped to the A2 bound
    # fine steps whose phi (expression plus noise) was not finite, and the first one's time
    # (then max_norm_phi and a2_margin are NaN: there is no maximum of a NaN)
    phi_nonfinite_steps: int = 0
    phi_nonfinite_at: float | None = None
    # beyond x0's own violation: max over every fine step of how far x is outside the active
    # model's box (per component, less what x0 violated that box by), and when (None: never)
    max_box_excess: float = 0.0
    box_excess_at: float | None = None
    # the first time after which ||x|| <= settle ||x0|| up to the end (every fine step and
    # the final state; None: not settled, or x0 = 0); ||x0||
    settling_time: float | None = None
    norm_x0: float = 0.0
    ism_enabled: bool = True  # without an ISM there is no sliding variable (max_abs_s means nothing)
    extra: dict = field(default_factory=dict)



def simulate(
    model: MultiModel,
    ism: ISMLaw,
    controller: Controller,
    x0: np.ndarray,
    schedule: Schedule,
    disturbance: Callable[[np.ndarray], np.ndarray],
    settings: SimulationSettings,
    recorder: Recorder,
    x_lower: np.ndarray,
    x_upper: np.ndarray,
    stop: Callable[[], str | None] | None = None,
    plant: NonlinearFourTank | MultiModel | Plant | None = None,
    u_lower: np.ndarray | None = None,
    u_upper: np.ndarray | None = None,
    *,
    unmatched: Disturbance | None = None,
    noise: NoiseGenerator | None = None,
    bound: tuple[float, float] = (0.0, 0.0),
    clip: bool = False,
) -> SimulationResult:
    """Run the closed loop and stream the trace to ``recorder``.

    ``x_lower``/``x_upper`` (N, n) are only used for the violation metrics: ``max_violation``
    against the box of the active model, ``max_violation_all`` against every model's box,
    ``max_box_excess`` against the active model's box beyond what x0 itself violated it by
    (``box_excess_at``: when). ``settling_time``: the first time after which ||x|| stays at or
    below ``settings.regulation.settle`` ||x0|| to the end, over every fine step (the state
    at the start of each step, and the final state): the recorded rows may skip steps
    (``record_every``) and the samples every Ts would miss an excursion between them, so the
    kernel keeps the time of the last step above the threshold.
    ``stop`` is polled before every sample; when it returns a reason, :class:`Interrupted` is
    raised there, so that the recorder is never interrupted half-way through a write.
    ``plant``: simulate this nonlinear four-tank process (or any
    :class:`~mmctl.core.plants.Plant`) instead of the linear ``model`` (which the controller
    was designed on); ``schedule`` then only labels the trace.
    ``u_lower``/``u_upper`` (m,): the box U of the applied input u = u0 + u1, only used for
    ``max_input_violation`` (default: no box). ``sliding_lost_at`` is the time of the first
    fine step at which max |s_i| exceeds :func:`sliding_loss_threshold`.

    ``disturbance``: a :class:`~mmctl.core.disturbance.Disturbance` (its expressions in the
    state run in the kernel) or any function of the times returning (K, m). ``unmatched``:
    the n expressions of d (plant: a :class:`MultiModel` then simulates those matrices
    instead of ``model``'s). ``noise``: a fresh :class:`NoiseGenerator`, added to phi.
    ``bound`` = (gamma, delta) of Assumption A2: ``max_norm_phi`` and ``a2_margin`` (max over
    every fine step of ||phi|| - (gamma ||x|| + delta)) are measured against it, and with
    ``clip`` the applied phi is scaled onto it at every step where it exceeds it.
    """
    n, m = model.n, model.m
    tau = settings.step
    K = settings.steps_per_sample
    total = settings.total_steps
    rec = max(1, int(settings.record_every))
    nd = n if unmatched is not None and unmatched.exprs else 0
    kplant = as_plant(model, tau, plant, unmatched=nd > 0)
    pdata = kplant.data
    dist, program = _disturbance_args(disturbance, unmatched if nd else None, m, bound, clip)
    no_noise = np.zeros((0, m))
    extras = kplant.extras
    ne = sum(w for _, w in extras)
    x0 = np.asarray(x0, dtype=float)
    x = x0.copy()
    int_u0 = np.zeros(m)
    lo = np.ascontiguousarray(x_lower, dtype=float)
    hi = np.ascontiguousarray(x_upper, dtype=float)
    div_bound = float(settings.divergence_bound)
    # how far x0 itself is outside each model's box, per component (0 inside)
    v0 = np.ascontiguousarray(np.maximum(np.maximum(x0 - hi, lo - x0), 0.0))
    norm_x0 = float(np.linalg.norm(x0))
    settle = settings.regulation.settle * norm_x0
    lim = Limits(
        lo=lo, hi=hi,
        lo_all=np.ascontiguousarray(lo.max(axis=0)),  # the intersection of all boxes
        hi_all=np.ascontiguousarray(hi.min(axis=0)),
        ulo=np.full(m, -np.inf) if u_lower is None else np.ascontiguousarray(u_lower, dtype=float),
        uhi=np.full(m, np.inf) if u_upper is None else np.ascontiguousarray(u_upper, dtype=float),
        slim=float(sliding_loss_threshold(ism, tau)), bound=div_bound,
        v0=v0, settle2=settle * settle if norm_x0 > 0 else np.inf,
    )
    iargs = ISMArgs(np.ascontiguousarray(ism.Bplus, dtype=float), x0, float(ism.gain),
                    float(ism.offset), float(ism.beta_max), bool(ism.enabled))
    acc = new_accumulator()  # acc[ACC_LOST]: chunk-local index of the step the mode was lost
    lost_at = None
    counts = dict.fromkeys(STATUSES, 0)
    ctrl_time = 0.0
    fine_time = 0.0
    kernel, kernel_name = get_kernel(kplant)
    j0 = time.perf_counter()  # compile (or load from numba's cache) outside the timed loop
    kernel(pdata, iargs, lim._replace(bound=1.0), dist, empty_buffers(0, n, m, ne, nd),
           np.zeros(N_ACC), x.copy(), int_u0.copy(), np.zeros(m), tau, np.zeros(0),
           np.zeros(0, dtype=np.int64), np.zeros((0, m)), no_noise, np.zeros((0, nd)),
           np.zeros((0, len(program.columns))), 0, rec)
    status = "complete"
    diverged_at = None
    jit_time = time.perf_counter() - j0
    k = 0
    i0 = 0
    while i0 < total:
        if stop is not None and (reason := stop()):
            raise Interrupted(reason)
        tk = i0 * tau
        if not np.all(np.abs(x) <= div_bound):  # never hand a non-finite state to the controller
            status, diverged_at = "diverged", tk
            break
        c0 = time.perf_counter()
        step = controller.step(x)
        ctrl_time += time.perf_counter() - c0
        counts[step.status] = counts.get(step.status, 0) + 1
        recorder.sample(tk, x.copy(), step)
        u0 = np.ascontiguousarray(step.u0, dtype=float)
        u0_ok = bool(np.all(np.abs(u0) <= div_bound))  # also catches NaN; u0 is held all interval
        k += 1
        end = min(i0 + K, total)
        # the sample interval in chunks, so that memory stays bounded whatever Ts/step is
        while i0 < end and status == "complete":
            if stop is not None and (reason := stop()):  # chunk boundaries are safe too
                raise Interrupted(reason)
            nk = min(CHUNK, end - i0)
            t = np.arange(i0, i0 + nk) * tau
            if isinstance(disturbance, Disturbance):
                phi = disturbance.precompute(t)  # the expressions in t alone
            else:
                phi = np.ascontiguousarray(disturbance(t), dtype=float)
            alpha = np.ascontiguousarray(schedule.at(t), dtype=np.int64)
            nz = no_noise if noise is None else np.ascontiguousarray(noise.block(t))
            dpre = unmatched.precompute(t) if nd else np.zeros((nk, 0))
            tcols = program.tcols(t)  # the t-only parts of the state-dependent expressions
            first = (-i0) % rec  # index in this chunk of its first recorded step
            nrec = len(range(first, nk, rec))
            buf = empty_buffers(nrec, n, m, ne, nd)
            f0 = time.perf_counter()
            if not u0_ok:
                bad = 0
            else:
                bad = kernel(pdata, iargs, lim, dist, buf, acc, x, int_u0, u0, tau, t, alpha,
                             phi, nz, dpre, tcols, first, rec)
            fine_time += time.perf_counter() - f0
            if lost_at is None and acc[ACC_LOST] >= 0:  # set in this chunk (the kernel sets it once)
                lost_at = float(t[int(acc[ACC_LOST])])
            done = nk if bad < 0 else bad
            if done:
                acc[ACC_EFFORT_U0] += float(u0 @ u0) * tau * done  # effort of u0 (held over the steps)
            if bad >= 0:  # keep what was recorded before the state left the bound
                status, diverged_at = "diverged", float(t[bad])
                nrec = len(range(first, bad, rec))
                buf = type(buf)(*(b[:nrec] for b in buf))
            if nrec:
                sel = slice(first, first + rec * (nrec - 1) + 1, rec)
                U0 = np.broadcast_to(u0, (nrec, m))
                block = {
                    "t": t[sel],
                    "x": buf.X,
                    "u": U0 + buf.U1,
                    "u0": np.array(U0),
                    "u1": buf.U1,
                    "s": buf.S,
                    "phi": buf.PHI,
                    "alpha": alpha[sel] + 1,
                }
                if nd:
                    block["d"] = buf.D
                c = 0
                for name, w in extras:
                    block[name] = buf.E[:, c : c + w]
                    c += w
                recorder.fine(block)
            i0 += nk
        if status != "complete":
            break
    if status == "complete" and not np.all(np.abs(x) <= div_bound):  # the state after the last step
        status, diverged_at = "diverged", total * tau
    settling = None
    if status == "complete" and norm_x0 > 0 and float(x @ x) <= settle * settle:
        settling = 0.0 if acc[ACC_OUT_T] < 0 else float(acc[ACC_OUT_T]) + tau
    return SimulationResult(
        x_final=x, ise=float(acc[ACC_ISE]), input_effort=float(acc[ACC_EFFORT]),
        input_effort_u0=float(acc[ACC_EFFORT_U0]), max_abs_s=float(acc[ACC_MAX_S]),
        max_violation=float(acc[ACC_VIOL]), max_violation_all=float(acc[ACC_VIOL_ALL]),
        status_counts=counts, samples=k,
        fine_steps=total if diverged_at is None else round(diverged_at / tau),
        controller_time=ctrl_time, fine_time=fine_time, status=status, diverged_at=diverged_at,
        max_input_violation=float(acc[ACC_UVIOL]), sliding_lost_at=lost_at,
        max_norm_phi=float(np.sqrt(acc[ACC_PHI_SUP])), a2_margin=float(acc[ACC_A2]),
        clipped_steps=int(acc[ACC_CLIPPED]), phi_nonfinite_steps=int(acc[ACC_PHI_BAD]),
        phi_nonfinite_at=float(acc[ACC_PHI_BAD_T]) if acc[ACC_PHI_BAD_T] >= 0 else None,
        max_box_excess=float(acc[ACC_EXCESS]),
        box_excess_at=float(acc[ACC_EXCESS_T]) if acc[ACC_EXCESS_T] >= 0 else None,
        settling_time=settling, norm_x0=norm_x0, ism_enabled=bool(ism.enabled),
        extra={"kernel": kernel_name, "jit_time": jit_time},
    )


def _disturbance_args(matched, unmatched: Disturbance | None, m: int,
                      bound: tuple[float, float], clip: bool) -> tuple[DisturbanceArgs, Program]:
    """The kernel's :class:`DisturbanceArgs`: one stack program for the state-dependent
    expressions of phi (``matched``, if a Disturbance) and of d (``unmatched``); and that
    :class:`Program` (its t-only columns are evaluated per chunk)."""
    trees = [None] * m  # none: every phi_i precomputed
    if isinstance(matched, Disturbance) and matched.exprs:
        trees = matched.program_trees()
    dtrees = unmatched.program_trees() if unmatched is not None else []
    prog = compile_program(trees + dtrees)
    return DisturbanceArgs(
        ops=prog.ops, consts=prog.consts,
        phi_prog=np.ascontiguousarray(prog.ranges[:m]),
        d_prog=np.ascontiguousarray(prog.ranges[m:]).reshape(-1, 2),
        stack=np.zeros(prog.depth), gamma=float(bound[0]), delta=float(bound[1]),
        clip=bool(clip),
    ), prog


class MemoryRecorder:
    """Keeps the trace in memory (for tests and the Python API)."""

    def __init__(self) -> None:
        self._fine: list[dict[str, np.ndarray]] = []
        self.samples: list[tuple[float, np.ndarray, ControllerStep]] = []

    def fine(self, block: dict[str, np.ndarray]) -> None:
        self._fine.append({k: np.array(v) for k, v in block.items()})

    def sample(self, t: float, x: np.ndarray, step: ControllerStep) -> None:
        self.samples.append((t, x, step))

    def __getitem__(self, key: str) -> np.ndarray:
        return np.concatenate([b[key] for b in self._fine])
