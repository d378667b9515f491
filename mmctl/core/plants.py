"""What the fine-step kernel needs of a plant: its data and one numba-compatible step.

A :class:`Plant` provides a namedtuple of arrays and scalars (``data``), a ``step`` function
written as scalar loops (compiled with the kernel by numba, interpreted with ``MMCTL_JIT=0``)
and the names and widths of the extra per-step quantities it records (``extras``). The
kernel (:mod:`mmctl.core.kernel`) is compiled once per plant kind, with ``plant_step`` bound
to that plant's ``step``; adding a plant touches this module only.

``step(p, x, v, d, a, tau, xn, e)``: from the state ``x`` (deviation variables), the input
``v = u0 + u1 + phi`` and the unmatched disturbance ``d`` (n values in state unit per second,
or an empty array: none) held over the step, with ``a`` the 0-based index of the active
model, write the next state into ``xn`` and the extras of the step (at its start) into ``e``.
A plant that takes no unmatched disturbance ignores ``d`` (it is then always empty).
"""

from __future__ import annotations

import inspect
from typing import NamedTuple, Protocol

import numpy as np

from mmctl.core.discretize import zoh
from mmctl.core.models import MultiModel, NonlinearFourTank
from mmctl.core.program import run_program
from mmctl.errors import DesignError

STEP_ARGUMENTS = ("p", "x", "v", "d", "a", "tau", "xn", "e")  # the kernel's call of a step


class Plant(Protocol):
    name: str  # a Python identifier: names the compiled kernel (and its numba cache file)
    extras: tuple[tuple[str, int], ...]  # (trace name, width) of each recorded extra

    @property
    def data(self) -> tuple: ...

    @staticmethod
    def step(p, x, v, d, a, tau, xn, e) -> None: ...


class LinearData(NamedTuple):
    Ad: np.ndarray  # (N, n, n) exact ZOH matrices of every model over one fine step
    Bd: np.ndarray  # (N, n, m)
    Ed: np.ndarray  # (N, n, n): int_0^tau e^{A s} ds of every model (N, n, 0: no d)


def linear_step(p, x, v, d, a, tau, xn, e) -> None:
    """x+ = Ad[a] x + Bd[a] v + Ed[a] d: exact for x' = A x + B v + d under a zero-order hold
    of v and d over the step (Ed = int_0^tau e^{A s} ds); without d (an empty array) the
    loop over it is empty and the step is x+ = Ad[a] x + Bd[a] v, as it always was."""
    Ad = p.Ad
    Bd = p.Bd
    Ed = p.Ed
    n = x.shape[0]
    m = v.shape[0]
    nd = d.shape[0]
    for q in range(n):
        xq = 0.0
        for k in range(n):
            xq += Ad[a, q, k] * x[k]
        for i in range(m):
            xq += Bd[a, q, i] * v[i]
        for k in range(nd):
            xq += Ed[a, q, k] * d[k]
        xn[q] = xq


class LinearPlant:
    """The switched linear multi-model (3), discretised exactly over the fine step tau;
    ``unmatched``: with the ZOH matrix Ed = int_0^tau e^{A s} ds of an unmatched input d."""

    name = "linear"
    extras: tuple[tuple[str, int], ...] = ()
    step = staticmethod(linear_step)

    def __init__(self, model: MultiModel, tau: float, unmatched: bool = False) -> None:
        disc = [zoh(model.A[a], model.B, tau) for a in range(model.N)]
        n = model.n
        if unmatched:
            Ed = np.stack([zoh(model.A[a], np.eye(n), tau)[1] for a in range(model.N)])
        else:
            Ed = np.zeros((model.N, n, 0))
        self.data = LinearData(np.stack([d[0] for d in disc]), np.stack([d[1] for d in disc]),
                               np.ascontiguousarray(Ed))


class TankData(NamedTuple):
    area: np.ndarray  # (n,) cross sections, m^2
    aout: np.ndarray  # (n,) a sqrt(2 g)
    drain: np.ndarray  # (n,) int64: the tank each one drains into (-1: out of the process)
    G: np.ndarray  # (n, m) valve split times the flow scale
    href: np.ndarray  # (n,) reference levels, m
    qref: np.ndarray  # (m,) reference flows (input unit)
    qlo: np.ndarray  # (m,) pump limits (input unit)
    qhi: np.ndarray
    fscale: float  # input unit -> m^3/s
    fin: np.ndarray  # (n,) scratch: inflows of the step
    qv: np.ndarray  # (m,) scratch: pump flows of the step


def tank_step(p, x, v, d, a, tau, xn, e) -> None:
    """The nonlinear tank cascade, explicit Euler on the levels h = href + x.

    The pump flows q = clip(qref + v, qlo, qhi) (input unit) enter tank k at the rate (G q)_k
    (m^3/s); tank k loses aout_k sqrt(h_k), never more than it holds plus what enters it during
    the step, into tank drain[k] (or out of the process when -1; drain[k] < k); then
    h_k += tau (inflow_k - outflow_k) / area_k, so the volume of every tank changes by exactly
    tau times its net flow (mass balance). Extras: levels h (m), pump flows q and outflows
    (input unit), at the start of the step.

    An unmatched disturbance d (n values, m/s: a rate of the level deviation x_k, i.e. an
    extra inflow area_k d_k in m^3/s, which may be negative) is added to each tank's inflow
    when given (d non-empty); the outflow cap then counts it, and a negative d empties a tank
    at most (its level is kept at 0).
    """
    n = x.shape[0]
    m = v.shape[0]
    nd = d.shape[0]
    qv = p.qv
    fin = p.fin
    for i in range(m):
        qi = p.qref[i] + v[i]
        if qi < p.qlo[i]:
            qi = p.qlo[i]
        if qi > p.qhi[i]:
            qi = p.qhi[i]
        qv[i] = qi
    for k in range(n):
        f = 0.0
        for i in range(m):
            f += p.G[k, i] * qv[i]
        fin[k] = f
    for k in range(nd):
        fin[k] += p.area[k] * d[k]
    for kk in range(n):
        k = n - 1 - kk
        hk = p.href[k] + x[k]
        out = 0.0
        if hk > 0.0:
            out = p.aout[k] * np.sqrt(hk)
            cap = p.area[k] * hk / tau + fin[k]
            if out > cap:
                out = cap if cap > 0.0 else 0.0  # cap <= 0 only with a draining d
        e[n + m + k] = out / p.fscale
        if p.drain[k] >= 0:
            fin[p.drain[k]] += out
        xk = x[k] + tau * (fin[k] - out) / p.area[k]
        if p.href[k] + xk < 0.0:  # by rounding (the outflow is capped), or a draining d
            xk = -p.href[k]
        xn[k] = xk
        e[k] = hk
    for i in range(m):
        e[n + i] = qv[i]


class FourTankPlant:
    """The physical quadruple-tank process of :class:`~mmctl.core.models.NonlinearFourTank`."""

    name = "four_tank"
    step = staticmethod(tank_step)

    def __init__(self, tank: NonlinearFourTank) -> None:
        pp = tank.params
        n, m = len(tank.h_ref), len(tank.q_ref)
        self.extras = (("h", n), ("q", m), ("q_out", n))
        self.data = TankData(
            area=np.full(n, float(pp.S)),
            aout=np.asarray(pp.a, dtype=float) * np.sqrt(2.0 * pp.g),
            drain=np.array(tank.DRAIN, dtype=np.int64),
            G=np.ascontiguousarray(tank.split * pp.flow_scale),
            href=np.asarray(tank.h_ref, dtype=float),
            qref=np.asarray(tank.q_ref, dtype=float),
            qlo=np.zeros(m),
            qhi=np.asarray(tank.q_max, dtype=float),
            fscale=float(pp.flow_scale),
            fin=np.zeros(n),
            qv=np.zeros(m),
        )


class EquationsData(NamedTuple):
    ops: np.ndarray  # (L, 2) int64 stack-machine code of f_1..f_n (mmctl.core.program)
    consts: np.ndarray  # (C,) its constants
    ranges: np.ndarray  # (n, 2) int64 [start, stop) of each f_k
    stack: np.ndarray  # (depth,) scratch of the stack machine
    tcols: np.ndarray  # (1, 0): f has no sub-expression in t
    z: np.ndarray  # (n + m,) scratch: the absolute state, then the absolute input
    xref: np.ndarray  # (n,) the state the deviations x are taken from
    uref: np.ndarray  # (m,) the input the deviations u are taken from
    ulo: np.ndarray  # (m,) input limits (absolute; -inf/inf: none)
    uhi: np.ndarray


def equations_step(p, x, v, d, a, tau, xn, e) -> None:
    """x+ = x + tau (f(xref + x, clip(uref + v, ulo, uhi)) + d): explicit Euler of the
    declared equations (the four-tank's step is explicit Euler too), f run by the stack
    machine from the state at the start of the step. A sqrt or log of an invalid argument
    gives NaN (IEEE, libm), which reaches the state and stops the run as ``diverged``.
    Extras: the absolute state and the applied (saturated) absolute input, at the start of
    the step."""
    n = x.shape[0]
    m = v.shape[0]
    nd = d.shape[0]
    z = p.z
    for k in range(n):
        z[k] = p.xref[k] + x[k]
    for i in range(m):
        ui = p.uref[i] + v[i]
        if ui < p.ulo[i]:
            ui = p.ulo[i]
        if ui > p.uhi[i]:
            ui = p.uhi[i]
        z[n + i] = ui
    for k in range(n):
        fk = run_program(p.ops, p.consts, p.ranges[k, 0], p.ranges[k, 1], 0.0, z, p.tcols, 0,
                         p.stack)
        if k < nd:
            fk = fk + d[k]
        xn[k] = x[k] + tau * fk
        e[k] = z[k]
    for i in range(m):
        e[n + i] = z[n + i]


class EquationsPlant:
    """The nonlinear plant of :class:`~mmctl.core.equations.Equations`, integrated on the fine
    step (:func:`equations_step`).

    Parameters
    ----------
    equations
        f and its names (with the parameters of the reference point folded in).
    x_ref, u_ref
        The absolute state and input the deviations x, u are taken from.
    u_lower, u_upper
        The absolute input limits the applied input is saturated to (+-inf: none).
    """

    name = "equations"
    step = staticmethod(equations_step)

    def __init__(self, equations, x_ref: np.ndarray, u_ref: np.ndarray, u_lower: np.ndarray,
                 u_upper: np.ndarray) -> None:
        prog = equations.program()
        n, m = equations.n, equations.m
        self.equations = equations
        self.x_ref = np.asarray(x_ref, dtype=float)
        self.u_ref = np.asarray(u_ref, dtype=float)
        self.u_lower = np.asarray(u_lower, dtype=float)
        self.u_upper = np.asarray(u_upper, dtype=float)
        self.extras = (("x_abs", n), ("u_abs", m))
        self.data = EquationsData(
            ops=np.ascontiguousarray(prog.ops), consts=np.ascontiguousarray(prog.consts),
            ranges=np.ascontiguousarray(prog.ranges), stack=np.zeros(max(prog.depth, 1)),
            tcols=np.zeros((1, 0)), z=np.zeros(n + m), xref=self.x_ref.copy(),
            uref=self.u_ref.copy(), ulo=self.u_lower.copy(), uhi=self.u_upper.copy())


def as_plant(model: MultiModel, tau: float, plant: NonlinearFourTank | MultiModel | Plant | None,
             unmatched: bool = False) -> Plant:
    """The kernel's plant: the linear ``model`` by default, else ``plant`` (a
    :class:`MultiModel` with other matrices: the simulated models of a mismatch study).
    ``unmatched``: the linear plant takes an unmatched input d (its Ed matrices).

    Raises
    ------
    DesignError
        When ``plant``'s ``step`` does not take the kernel's eight arguments.
    """
    if plant is None:
        return LinearPlant(model, tau, unmatched)
    if isinstance(plant, MultiModel):  # a linear plant other than the controller's models
        return LinearPlant(plant, tau, unmatched)
    if isinstance(plant, NonlinearFourTank):
        return FourTankPlant(plant)
    k = len(inspect.signature(plant.step).parameters)
    if k != len(STEP_ARGUMENTS):
        raise DesignError(f"the step of plant {plant.name} takes {k} arguments; expected "
                          f"{len(STEP_ARGUMENTS)}: step({', '.join(STEP_ARGUMENTS)})")
    return plant
