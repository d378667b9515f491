"""The nonlinear four-tank plant (plant.simulate: nonlinear): equations, mass balance, limits."""


from __future__ import annotations

import copy

import h5py
import numpy as np
import pytest
from conftest import ROOT, with_each_kernel
from scipy.integrate import solve_ivp
from typer.testing import CliRunner

from mmctl.build import build
from mmctl.cli import app
from mmctl.config import read_yaml, validate
from mmctl.core.controller import ControllerStep
from mmctl.core.ism import ISMLaw, left_inverse
from mmctl.core.models import (
    NonlinearFourTank,
    four_tank_A,
    four_tank_B,
    four_tank_equilibrium,
)
from mmctl.core.simulate import MemoryRecorder, Schedule, SimulationSettings, simulate

NL_CONFIG = ROOT / "configs" / "four_tank_nonlinear.yaml"


EPS = np.finfo(float).eps


@pytest.fixture(scope="module")
def nl_raw() -> dict:
    return read_yaml(NL_CONFIG)


def short(raw: dict, duration: float = 30.0, record_every: int = 1, **plant) -> dict:
    d = copy.deepcopy(raw)
    d["simulation"].update(duration=duration, record_every=record_every)
    d["plant"].update(plant)
    return d


def run_memory(raw: dict):
    exp = build(validate(raw))
    rec = MemoryRecorder()
    res = exp.run(rec)
    return exp, rec, res


def test_jacobian_of_tank_equations_is_the_linear_multimodel(nl_raw):
    """The A^alpha, B of Section IV are the Jacobians of the tank equations at each row's h_s
    (so the physical plant and the controller's models describe the same process)."""
    cfg = validate(nl_raw)
    p = cfg.plant_spec.details["parameters"]
    for op in cfg.plant_spec.details["points"]:
        h, q = np.array(op.h_s), np.array(op.q_s)
        tank = NonlinearFourTank(p, h, q, np.array([3.26, 4.0]))
        d = 1e-6
        J_h = np.column_stack([(tank.rhs(h + d * e, q) - tank.rhs(h - d * e, q)) / (2 * d)
                               for e in np.eye(4)])
        J_q = np.column_stack([(tank.rhs(h, q + d * e) - tank.rhs(h, q - d * e)) / (2 * d)
                               for e in np.eye(2)])
        assert np.allclose(J_h, four_tank_A(p, op.h_s), rtol=1e-7, atol=1e-12)
        assert np.allclose(J_q, four_tank_B(p), rtol=1e-7, atol=1e-14)


def test_equilibrium_levels_hold_the_plant_at_rest(nl_raw):
    cfg = validate(nl_raw)
    p = cfg.plant_spec.details["parameters"]
    for op in cfg.plant_spec.details["points"]:
        h = four_tank_equilibrium(p, op.q_s)
        tank = NonlinearFourTank(p, h, np.array(op.q_s), np.array([3.26, 4.0]))
        assert np.all(h > 0)
        assert np.max(np.abs(tank.rhs(h, op.q_s))) < 1e-15


def test_table_rows_are_not_equilibria_except_near_row_4(nl_raw):
    """Documented finding: with the printed parameters only row 4 is close to an equilibrium."""
    cfg = validate(nl_raw)
    p = cfg.plant_spec.details["parameters"]
    gaps = [np.max(np.abs(four_tank_equilibrium(p, op.q_s) - np.array(op.h_s)))
            for op in cfg.plant_spec.details["points"]]
    assert gaps[3] < 0.016
    assert min(gaps[:3]) > 0.03


def test_levels_integrate_inflow_minus_outflow(nl_raw):
    """From the recorded trace alone (every fine step): each tank's volume changes by tau times
    its inflow minus its outflow, the total volume by the pumped flow minus what leaves tanks
    1 and 2; outflows are Torricelli's a sqrt(2 g h); pump flows are the saturated
    q_ref + u + phi."""
    raw = short(nl_raw, duration=30.0)
    exp, rec, res = run_memory(raw)
    assert res.status == "complete"
    p = exp.config.plant_spec.details["parameters"]
    tank = exp.config.simulated_plant
    c, S, tau = p.flow_scale, p.S, exp.sim.step
    h, q, qo = rec["h"], rec["q"], rec["q_out"]
    assert h.shape == (res.fine_steps, 4) and q.shape == (res.fine_steps, 2)
    assert np.allclose(h, tank.h_ref + rec["x"], rtol=0, atol=4 * EPS)
    # the flows, from the recorded signals (independent of the kernel's arithmetic)
    q_expect = np.clip(tank.q_ref + rec["u"] + rec["phi"], 0.0, tank.q_max)
    assert np.allclose(q, q_expect, rtol=0, atol=1e-12)
    assert np.allclose(qo * c, tank.outflows(h), rtol=1e-13, atol=0)
    inflow = q @ tank.split.T  # pump shares, input unit
    inflow[:, 0] += qo[:, 2]
    inflow[:, 1] += qo[:, 3]
    dV = S * np.diff(h, axis=0)
    net = tau * c * (inflow - qo)[:-1]
    scale = S * np.abs(h).max()
    assert np.max(np.abs(dV - net)) < 8 * EPS * scale
    total = S * (h[-1] - h[0]).sum()
    pumped = tau * c * (q[:-1].sum() - qo[:-1, :2].sum())
    assert abs(total - pumped) < 1e-12 * S
    assert abs(total) > 1e-4 * S  # the check is not vacuous: the volume does change


class PumpsOff:
    """A stand-in controller that commands q = 0 (u0 = -q_ref)."""

    def __init__(self, q_ref: np.ndarray, N: int) -> None:
        self.u0 = -np.asarray(q_ref, dtype=float)
        self.N = N

    def step(self, x: np.ndarray) -> ControllerStep:
        nan = float("nan")
        return ControllerStep(u0=self.u0, U=self.u0, mu=np.full(self.N, 1 / self.N), J=nan,
                              J_models=np.full(self.N, nan), V=nan, gap=nan, mu_iterations=0,
                              mu_converged=True, status="solved", slack=0.0, iterations=0,
                              rung="", qp_status="stub", solve_time=0.0, mu_time=0.0,
                              qp_time=0.0)


def drain(nl_raw, duration: float, step: float, record_every: int = 1, h0=None):
    cfg = validate(nl_raw)
    tank = cfg.simulated_plant
    rec = MemoryRecorder()
    ism = ISMLaw(left_inverse(cfg.B), 0.0, 0.0, 1.0, False)
    settings = SimulationSettings(duration=duration, step=step, Ts=1.0, record_every=record_every)
    x0 = cfg.x0 if h0 is None else np.asarray(h0, dtype=float) - tank.h_ref
    res = simulate(build(cfg).model, ism, PumpsOff(tank.q_ref, cfg.N), x0,
                   Schedule(np.array([0.0]), np.array([3])), lambda t: np.zeros((t.size, 2)),
                   settings, rec, cfg.x_lower, cfg.x_upper, plant=tank)
    return cfg, rec, res


def test_tanks_drain_like_torricelli_and_never_go_below_zero(nl_raw):
    """Pumps off: the upper tanks follow h(t) = (sqrt(h0) - a/S sqrt(g/2) t)^2 and empty in
    finite time; no level ever goes negative and the outflow of an empty tank is zero."""
    cfg, rec, _res = drain(nl_raw, duration=1200.0, step=0.01, record_every=10)
    p = cfg.plant_spec.details["parameters"]
    t, h, qo = rec["t"], rec["h"], rec["q_out"]
    assert np.all(h >= 0.0)
    assert np.all(rec["q"] == 0.0)  # saturated at the lower pump limit
    h0 = cfg.simulated_plant.h_ref + cfg.x0
    k = np.array(p.a) / p.S * np.sqrt(p.g / 2)
    for i in (2, 3):  # tanks 3 and 4 receive nothing
        t_empty = np.sqrt(h0[i]) / k[i]
        assert t_empty < 1000.0  # they do empty within the run
        exact = np.maximum(np.sqrt(h0[i]) - k[i] * t, 0.0) ** 2
        assert np.max(np.abs(h[:, i] - exact)) < 2e-4  # explicit Euler, O(tau)
        assert np.all(h[t > t_empty + 1.0, i] == 0.0)
        assert np.all(qo[t > t_empty + 1.0, i] == 0.0)


def test_outflows_are_torricelli_capped_by_what_the_tank_holds(nl_raw):
    """Every recorded outflow is min(a sqrt(2 g h), S h / tau + inflow), the inflow including
    what the upper tank sends down in the same step; the cap binds here (nearly empty lower
    tanks under full upper ones, a coarse step), and every step still conserves volume."""
    cfg = validate(nl_raw)
    p, tank = cfg.plant_spec.details["parameters"], cfg.simulated_plant
    tau = 0.5
    _, rec, _ = drain(nl_raw, duration=600.0, step=tau, h0=[1e-6, 2e-6, 0.6, 0.5])
    h, q, qo = rec["h"], rec["q"], rec["q_out"] * p.flow_scale  # m^3/s
    assert np.all(h >= 0.0)
    inflow = q @ tank.split.T * p.flow_scale
    inflow[:, 0] += qo[:, 2]
    inflow[:, 1] += qo[:, 3]
    torricelli = tank.outflows(h)
    cap = p.S * h / tau + inflow
    assert np.allclose(qo, np.minimum(torricelli, cap), rtol=1e-12, atol=1e-18)
    capped = torricelli > cap * (1 + 1e-9)
    assert capped[:, :2].any()  # the check is not vacuous: the cap binds on tanks 1 and 2
    dV = p.S * np.diff(h, axis=0)
    assert np.max(np.abs(dV - tau * (inflow - qo)[:-1])) < 8 * EPS * p.S


def test_pump_flows_saturate_at_the_pump_limits(nl_raw):
    """Levels below the reference drive u0 to its upper bound; with u1 and phi on top the pumps
    saturate at q_max, and the recorded flows are exactly clip(q_ref + u + phi, 0, q_max)."""
    raw = short(nl_raw, duration=30.0, q_max=[2.5, 2.7])
    raw["x0"] = [-0.032, -0.033, -0.032, -0.033]
    exp, rec, _ = run_memory(raw)
    tank = exp.config.simulated_plant
    q = rec["q"]
    assert np.allclose(q, np.clip(tank.q_ref + rec["u"] + rec["phi"], 0.0, tank.q_max), rtol=0,
                       atol=1e-12)
    assert np.any(q == tank.q_max)  # saturation does happen
    assert np.all(q <= tank.q_max) and np.all(q >= 0.0)


def test_euler_integration_converges_at_first_order(nl_raw):
    """Against an independent solver (RK45 at rtol 1e-12), pumps off: halving tau halves the
    error (explicit Euler), and the error is small at the step the paper uses."""
    cfg = validate(nl_raw)
    tank = cfg.simulated_plant
    h0 = tank.h_ref + cfg.x0
    T = 100.0
    ref = solve_ivp(lambda t, h: tank.rhs(h, np.zeros(2)), (0.0, T), h0, rtol=1e-12,
                    atol=1e-14).y[:, -1]
    errs = []
    for step in (0.02, 0.01):
        _, _rec, res = drain(nl_raw, duration=T, step=step, record_every=10**6)
        errs.append(np.max(np.abs(cfg.simulated_plant.h_ref + res.x_final - ref)))
    assert 1.8 < errs[0] / errs[1] < 2.2
    assert errs[1] < 1e-5


def test_nonlinear_closed_loop_regulates_to_the_equilibrium(nl_raw):
    """ISM + min-max MPC on the physical plant, around the equilibrium of row 4."""
    exp, rec, res = run_memory(short(nl_raw, duration=1200.0, record_every=100))
    assert res.status == "complete"
    assert np.linalg.norm(res.x_final) < 1e-5
    assert res.max_abs_s < 2 * exp.ism.beta_max * exp.sim.step
    assert np.all(rec["alpha"] == 4)  # the reference operating point labels the trace
    assert np.all(rec["q"] >= 0) and np.all(rec["q"] <= exp.config.simulated_plant.q_max)


def test_table_levels_leave_the_offset_of_the_unmatched_drift(nl_raw):
    """Around row 4's printed levels x = 0 is not an equilibrium: the loop settles away from it."""
    _exp, _, res = run_memory(short(nl_raw, duration=600.0, record_every=1000,
                                   reference_levels="table"))
    assert res.status == "complete"
    assert np.linalg.norm(res.x_final) > 1e-3


def test_cli_run_records_levels_and_flows_in_physical_units(nl_raw, tmp_path):
    raw = short(nl_raw, duration=30.0, record_every=100)
    path = tmp_path / "nl.yaml"
    from mmctl.config import to_yaml

    path.write_text(to_yaml(raw))
    res = CliRunner().invoke(app, ["run", str(path), "--out", str(tmp_path / "run")])
    assert res.exit_code == 0, res.output
    with h5py.File(tmp_path / "run" / "traces.h5") as f:
        g = f["plant"]
        assert g["h"].shape == (f["t"].shape[0], 4)
        assert g["q"].shape == (f["t"].shape[0], 2)
        assert g.attrs["flow_unit"] == "m3/h" and g.attrs["h_unit"] == "m"
        assert np.allclose(g["h"][()], g.attrs["h_ref"] + f["x"][()], atol=1e-15)
    assert (tmp_path / "run" / "fig5.png").stat().st_size > 10_000
    import json

    s = json.loads((tmp_path / "run" / "summary.json").read_text())
    assert s["plant"] == "nonlinear" and s["input_effort"] > 0 and s["input_effort_u0"] > 0


@pytest.mark.parametrize(
    ("sets", "key"),
    [
        (["plant.kind=linear", "plant.S=", "plant.a=", "plant.gamma=", "plant.operating_points=",
          "plant.reference=", "plant.q_max=", "plant.reference_levels=",
          "plant.A=[[[-1,0,0,0],[0,-1,0,0],[0,0,-1,0],[0,0,0,-1]]]",
          "plant.B=[[1,0],[0,1],[0,0],[0,0]]"], "plant.simulate"),
        (["plant.reference=null"], "plant.reference"),
        (["plant.reference=7"], "plant.reference"),
        (["plant.q_max=null"], "plant.q_max"),
        (["plant.q_max=[1.0, 4.0]"], "plant.q_max"),  # below the reference flow q_s
        (["x0=[-0.7, 0, 0, 0]"], "x0"),
        (["switching.times=[0]", "switching.models=[1]"], "switching"),
        (["plant.simulate=linear"], "plant.reference"),
        (["plant.reference_levels=steady"], "plant.reference_levels"),
        (["plant.reference=true"], "plant.reference"),
        (["plant.q_max=[1.7, 2.1]"], "mpc.u0_bounds"),  # U0 beyond what the pumps deliver
        (["plant.simulate=linear", "plant.reference=", "plant.q_max="], "plant.reference_levels"),
    ],
)
def test_bad_nonlinear_configs_exit_2_naming_the_key(sets, key):
    args = ["validate", str(NL_CONFIG)]
    for s in sets:
        args += ["--set", s]
    res = CliRunner().invoke(app, args)
    assert res.exit_code == 2, res.output
    assert key in res.output
    assert "Traceback" not in res.output


def test_compiled_nonlinear_kernel_is_bit_identical_to_interpreted(nl_raw, monkeypatch):
    recs = [r[1] for r in with_each_kernel(
        monkeypatch, lambda: run_memory(short(nl_raw, duration=15.0, record_every=7)))]
    for k in ("x", "s", "u1", "h", "q", "q_out"):
        assert np.array_equal(recs[0][k], recs[1][k]), k


def test_fig5_only_for_nonlinear_traces(nl_raw, paper_raw, tmp_path):
    from conftest import short_paper

    from mmctl.config import to_yaml

    lin = tmp_path / "lin.yaml"
    lin.write_text(to_yaml(short_paper(paper_raw, duration=15.0)))
    assert CliRunner().invoke(app, ["run", str(lin), "--out", str(tmp_path / "lin")]).exit_code == 0
    assert not (tmp_path / "lin" / "fig5.png").exists()
    res = CliRunner().invoke(app, ["plot", str(tmp_path / "lin"), "--fig", "5"])
    assert res.exit_code == 2 and "--fig" in res.output


@pytest.mark.parametrize("kind", ["ism_minmax", "ism_minmax_full", "ism_minmax_exact", "minmax",
                                  "ism_nominal", "nominal"])
def test_every_controller_kind_runs_on_the_nonlinear_plant(nl_raw, kind):
    raw = short(nl_raw, duration=30.0, record_every=100)
    raw["controller"] = {"kind": kind, "nominal_model": 4}
    _, rec, res = run_memory(raw)
    assert res.status == "complete" and res.samples == 2
    assert np.all(np.isfinite(rec["h"])) and np.all(rec["h"] >= 0)
    assert res.status_counts.get("failed", 0) == 0
