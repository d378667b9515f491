"""Regenerate docs/results.md and its figures (docs/img/results/) from fresh runs.

    python scripts/make_results.py [--workers 2] [--out docs] [--work DIR] [--quick]

Nothing in docs/results.md is written by hand: every number and figure comes from the runs
this script makes (about two minutes on two cores; --quick shortens every run for tests).
Sections: the paper's controller and its baselines on the paper's example; the exact
constrained min-max against the paper's two-stage method along one trajectory; the linear
against the nonlinear plant; the payoff of the reduction (17)-(22) for N = 2..32 models; the
paper's controller against scenario MPC with and without ISM (and do-mpc on the same problem);
the Monte Carlo study configs/sweeps/monte_carlo.yaml (summarize --stats, plot --ensemble).
"""

from __future__ import annotations

import argparse
import copy
import os
import platform
import shutil
import statistics
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from mmctl import __version__  # noqa: E402
from mmctl.config import read_yaml, uses_ism, validate  # noqa: E402
from mmctl.runs.provenance import _git_commit  # noqa: E402
from mmctl.study.compare import markdown_table, run_compare  # noqa: E402

PAPER = ROOT / "configs" / "four_tank.yaml"
NONLINEAR = ROOT / "configs" / "four_tank_nonlinear.yaml"
COMMAND = "python scripts/make_results.py"
# section 1: the paper's controller and its min-max/nominal baselines (scenario MPC: section 5)
PAPER_KINDS = ("ism_minmax", "ism_minmax_full", "ism_minmax_exact", "minmax", "ism_nominal",
               "nominal")
SCENARIO_KINDS = ("ism_minmax", "multistage", "ism_multistage", "minmax")


def fmt(v: float, spec: str = ".3g") -> str:
    return format(v, spec) if np.isfinite(v) else "n/a"


def shorten(raw: dict, quick: bool) -> dict:
    raw = copy.deepcopy(raw)
    if quick:
        raw["simulation"]["duration"] = 150.0
        if raw.get("switching"):
            raw["switching"] = {"times": [0, 75], "models": [1, 3]}
    return raw


# ------------------------------------------------------------------------ 1. all controllers
def section_controllers(work: Path, img: Path, workers: int, quick: bool) -> tuple[str, Path]:
    from mmctl.trace import read_trace

    out = work / "compare_paper"
    res = run_compare(shorten(read_yaml(PAPER), quick), list(PAPER_KINDS), out, str(PAPER),
                      workers=workers, stream=open(os.devnull, "w"))
    for sig in ("x", "u0", "s", "J"):
        shutil.copy(out / f"compare_{sig}.png", img / f"paper_compare_{sig}.png")
    rows = {r["controller"]: r for r in res.rows}
    tr = {k: read_trace(out / r["dir"] / "traces.h5") for k, r in rows.items()}
    du_full = np.abs(tr["ism_minmax"].mpc["u0"][0] - tr["ism_minmax_full"].mpc["u0"][0]).max()
    du_full_all = np.abs(tr["ism_minmax"].mpc["u0"] - tr["ism_minmax_full"].mpc["u0"]).max()

    def ratio(a: str, b: str, key: str = "ise") -> str:
        return fmt(float(rows[a][key]) / float(rows[b][key]), ".3g")

    def rel(a: str, b: str, key: str) -> float:
        return abs(float(rows[a][key]) / float(rows[b][key]) - 1.0)

    floor = min(float(r["max_state_violation_all_models"]) for r in res.rows
                if r.get("max_state_violation_all_models") not in (None, ""))
    rungs = list(tr["ism_minmax_exact"].mpc["rung"])
    retries = rungs.count("retry")
    others = len([r for r in rungs if r and r != "retry"])
    ex_ise = rel("ism_minmax_exact", "ism_minmax", "ise")
    fin_ex = fmt(float(rows["ism_minmax_exact"]["final_norm_x"]))
    fin_paper = fmt(float(rows["ism_minmax"]["final_norm_x"]))

    text = f"""## 1. The paper's controller and its baselines on the paper's example

`mmctl compare configs/four_tank.yaml --controllers {",".join(PAPER_KINDS)}`: the same
plant (the switched linear multi-model, alpha = 1, 3, 2, 4, 1), disturbance, x0, weights and
boxes for all. Without an ISM (`minmax`, `nominal`) the MPC predicts with the plant models
A^alpha and meets the matched disturbance unaided; `ism_nominal` and `nominal` use model
{validate(read_yaml(PAPER)).cfg.controller.nominal_model} only.

{markdown_table(res.rows)}
ISE = int ||x||^2 dt, input effort = int ||u0 + u1||^2 dt (effort of u0: the MPC's part), both
over every fine step; max violation against the active model's box (and against every model's
box: x0 itself lies outside model 3's, so that column is at least {fmt(floor)} for every
controller);
max abs(s) only where an ISM runs; time per sample = mean controller wall time per MPC sample.

Read from the table:
- the ISM pays: ISE without it is {ratio("minmax", "ism_minmax")} times larger with the
  min-max MPC and {ratio("nominal", "ism_nominal")} times with the nominal MPC; final norm(x)
  {fmt(float(rows["ism_minmax"]["final_norm_x"]))} with ISM, {fmt(float(rows["minmax"]["final_norm_x"]))}
  without: the min-max MPC on the four plant models does not model the disturbance, whose
  mean is not zero, and leaves an offset;
- the multi-model pays too, once the ISM has removed the disturbance: ISE of `ism_nominal` /
  `ism_minmax` = {ratio("ism_nominal", "ism_minmax")};
- `ism_minmax_full` (nN = 16 extended states) and `ism_minmax` (reduced, 10) give the same
  first move: |delta u0(0)| = {fmt(du_full)}; over the whole closed loop the moves differ by at
  most {fmt(du_full_all)} (the chattering ISM makes trajectories sensitive at the 1e-6 level);
- the exact min-max costs {ratio("ism_minmax_exact", "ism_minmax", "time_per_sample_ms")} times
  the paper's method per sample (one Clarabel SOCP against mu° by Newton + one piqp QP); its
  closed loop differs from the paper's by {ex_ise:.1e} in ISE (relative), and its final norm(x)
  is {fin_ex} against {fin_paper}, both at the level the chattering ISM leaves (section 2
  says why the plans agree); {retries} of
  its samples needed the retry rung (Clarabel first ended "AlmostSolved"), {others} a later
  rung of the fallback ladder.

![states](img/results/paper_compare_x.png)
![MPC input](img/results/paper_compare_u0.png)
![sliding variable](img/results/paper_compare_s.png)
![cost](img/results/paper_compare_J.png)
"""
    return text, out / rows["ism_minmax"]["dir"] / "traces.h5"


# ------------------------------------------------------------------------ 2. exact vs paper
def _active(ctrl, st, x: np.ndarray, U: np.ndarray, m: int) -> bool:
    """Whether a state bound (of some model, some stage) or the U0 box is active in plan U."""
    pred = ctrl.predict(x, U)  # (N, Np, n)
    tol = 1e-6 * max(1.0, float(np.abs(pred).max()))
    lo, hi = st.x_lower[:, None, :], st.x_upper[:, None, :]
    u = U.reshape(-1, m)
    return bool(np.any(pred >= hi - tol) or np.any(pred <= lo + tol)
                or np.any(u >= st.u0_upper - 1e-7) or np.any(u <= st.u0_lower + 1e-7))


def _pair(paper, exact, st, x: np.ndarray, m: int) -> dict:
    sp, se = paper.step(x), exact.step(x)
    Jp, Je = float(sp.J_models.max()), float(se.J_models.max())  # worst-case cost of each plan
    return {"du": float(np.linalg.norm(se.u0 - sp.u0)), "excess": (Jp - Je) / Je,
            "active": _active(exact, st, x, se.U, m) or _active(paper, st, x, sp.U, m),
            # the same single worst model in both plans (mu one-hot on the same model)
            "same": int((se.mu > 1e-6).sum()) == 1 and int((sp.mu > 1e-6).sum()) == 1
            and int(np.argmax(se.mu)) == int(np.argmax(sp.mu)),
            "dmu": float(np.abs(sp.mu - se.mu).max()), "ok": se.status != "failed"}


def _stats(rows: list[dict], key: str, low: bool = False) -> str:
    v = np.array([r[key] for r in rows])
    if v.size == 0:
        return "- | - | -" if low else "- | -"
    cells = [float(np.median(v)), float(v.max())]
    if low:
        cells.insert(0, float(v.min()))
    return " | ".join(fmt(c) for c in cells)


def section_exact(trace_path: Path, img: Path, quick: bool) -> str:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from mmctl.build import build
    from mmctl.core.controller import MinMaxMPC, MPCSettings, design
    from mmctl.core.exact import ExactMinMaxMPC
    from mmctl.core.models import MultiModel
    from mmctl.trace import read_trace

    # (a) the paper's example, at the states of its own closed loop
    cfg = validate(shorten(read_yaml(PAPER), quick))
    exp = build(cfg)
    d = design(exp.model, exp.mpc)
    paper, exact = MinMaxMPC(d), ExactMinMaxMPC(d)
    tr = read_trace(trace_path)
    tk = tr.mpc["t"]
    along = [_pair(paper, exact, exp.mpc, x, exp.model.m) for x in tr.mpc["x"]]
    one_hot = all(r["same"] for r in along)
    worst = sorted({int(np.argmax(mu)) + 1 for mu in tr.mpc["mu"]})
    # (b) random multi-models where several models tie and constraints bind
    rng = np.random.default_rng(1)
    N, n, m, Np = 3, 4, 2, 6
    cases = []
    for _ in range(2 if quick else 5):
        A = []
        for _ in range(N):
            M = rng.standard_normal((n, n))
            A.append(M - (np.linalg.norm(M, 2) + 0.2) * np.eye(n))
        B = rng.standard_normal((n, m))
        st = MPCSettings(Np=Np, Ts=0.2, Q=np.stack([np.eye(n)] * N),
                         R=np.stack([0.1 * np.eye(m)] * N), x_lower=np.full((N, n), -1.0),
                         x_upper=np.full((N, n), 1.0), u0_lower=np.full(m, -1.0),
                         u0_upper=np.full(m, 1.0))
        dd = design(MultiModel(np.array(A), B), st)
        P, E = MinMaxMPC(dd), ExactMinMaxMPC(dd)
        for _ in range(10 if quick else 40):
            P.reset()
            E.reset()
            cases.append(_pair(P, E, st, 0.8 * rng.standard_normal(n), m))
    classes = [
        ("no constraint active", [r for r in cases if not r["active"]]),
        ("constraints active, the same single worst model in both",
         [r for r in cases if r["active"] and r["same"]]),
        ("constraints active, the worst model changes or several tie",
         [r for r in cases if r["active"] and not r["same"]]),
    ]
    fig, (a1, a2) = plt.subplots(1, 2, figsize=(10, 4))
    a1.semilogy(tk, [max(r["du"], 1e-16) for r in along], "o-", ms=3, label=r"$\|\Delta u_0\|$")
    a1.semilogy(tk, [max(abs(r["excess"]), 1e-16) for r in along], "s-", ms=3,
                label="rel. worst-case cost excess")
    a1.set_xlabel("t [s]")
    a1.set_title("(a) paper example, along its closed loop", fontsize="medium")
    a1.legend(fontsize="small")
    for (label, rs), mk in zip(classes, ("o", "s", "^"), strict=True):
        if rs:
            a2.loglog([max(r["du"], 1e-16) for r in rs], [max(abs(r["excess"]), 1e-16) for r in rs],
                      mk, ms=4, alpha=0.7, label=f"{label} ({len(rs)})")
    a2.set_xlabel(r"$\|u_0^{exact} - u_0^{paper}\|$")
    a2.set_ylabel("rel. worst-case cost excess of the paper's plan")
    a2.set_title("(b) random multi-models (N = 3), random states", fontsize="medium")
    a2.legend(fontsize="x-small", loc="lower left")
    fig.tight_layout()
    fig.savefig(img / "exact_vs_paper.png", dpi=130)
    plt.close(fig)
    lines = ["| states | count | norm(delta u0), median | max | rel. cost excess, min | median | "
             "max |", "|---|---|---|---|---|---|---|",
             f"| (a) paper example, its {len(along)} samples | {len(along)} | {_stats(along, 'du')} | "
             f"{_stats(along, 'excess', low=True)} |"]
    for label, rs in classes:
        lines.append(f"| (b) {label} | {len(rs)} | {_stats(rs, 'du')} | "
                     f"{_stats(rs, 'excess', low=True)} |")
    lowest = min(r["excess"] for r in along + cases)
    table = "\n".join(lines)
    n_act = sum(r["active"] for r in along)
    big = classes[2][1]
    verdict = (f"In the paper's example mu° is one-hot at every sample (on model "
               f"{', '.join(map(str, worst))}) in both methods: the constraints do not change which "
               "model is worst, so both solve the same QP and agree to solver accuracy" if one_hot
               else "In the paper's example the worst model is not always the same in both; see (a)")
    return f"""## 2. The exact constrained min-max against the paper's two-stage method

The paper fixes mu° from the unconstrained problem (27) and then solves the constrained QP
(24)-(25) with that mu°. `ism_minmax_exact` solves the constrained problem
min_U max_alpha J_alpha(U) itself (epigraph SOCP, Clarabel); its worst-case cost is never
higher beyond the solvers' tolerance (the lowest excess below, {fmt(lowest)}, is that
tolerance: a negative excess means the exact plan cost that much more). Both are evaluated at
the same states: (a) the sampled states of the paper
controller's closed loop of section 1 ({n_act} of {len(along)} with a constraint active);
(b) random states on random stable multi-models (N = 3, n = 4, m = 2, Np = 6, boxes
-1 <= x <= 1 and -1 <= u0 <= 1), each solved from a cold start. Cost excess =
(max_a J_a(U_paper) - max_a J_a(U_exact)) / max_a J_a(U_exact), without the slack penalty.

{table}

{verdict}. The two differ when constraints bind and change which model, or which mixture of
models, is worst: the unconstrained mu° is then not the multiplier of the constrained
problem, and the paper's plan is worse in the worst case (last class: up to
{fmt(max([r["excess"] for r in big], default=float("nan")))} relative, moves apart by up to
{fmt(max([r["du"] for r in big], default=float("nan")))}). Otherwise the differences are the
solvers' tolerance and the slack trade-off (an interior point is accurate in the cost to its
tolerance but in the move only to about its square root).

![exact vs paper](img/results/exact_vs_paper.png)
"""


# ------------------------------------------------------------------------ 3. linear vs nonlinear
def section_nonlinear(work: Path, img: Path, quick: bool) -> str:
    from mmctl.plots import overlay_plot, save
    from mmctl.runs.pipeline import run
    from mmctl.trace import read_trace

    lin = shorten(read_yaml(PAPER), quick)
    nl = shorten(read_yaml(NONLINEAR), quick)
    fixed = copy.deepcopy(lin)
    fixed["switching"] = {"times": [0], "models": [4]}
    table4 = copy.deepcopy(nl)
    table4["plant"]["reference_levels"] = "table"
    table1 = copy.deepcopy(nl)
    table1["plant"].update(reference=1, reference_levels="table")
    noism = copy.deepcopy(nl)
    noism["controller"] = {"kind": "minmax"}
    cases = [
        ("linear, alpha = 1,3,2,4,1 (section 1)", lin),
        ("linear, alpha = 4 throughout", fixed),
        ("nonlinear, around the equilibrium of row 4", nl),
        ("nonlinear, around row 4's printed levels", table4),
        ("nonlinear, around row 1's printed levels", table1),
        ("nonlinear, row 4 equilibrium, minmax without ISM", noism),
    ]
    lines = ["| plant | controller | ISE | final norm(x) | max abs(s) | max violation | input effort "
             "| time per sample [ms] |", "|---|---|---|---|---|---|---|---|"]
    traces, labels, cfgs = [], [], []
    for i, (label, raw) in enumerate(cases):
        cfg = validate(raw)
        cfgs.append(cfg)
        o = run(cfg, work / f"plant_{i}", plots=False).summary
        kind = cfg.cfg.controller.kind
        s_txt = fmt(o["max_abs_s"]) if uses_ism(kind) else "n/a"
        lines.append(f"| {label} | {kind} | {fmt(o['ise'], '.4g')} | {fmt(o['final_norm_x'])} | "
                     f"{s_txt} | {fmt(o['max_state_violation'])} | "
                     f"{fmt(o['input_effort'], '.4g')} | {1e3 * o['time_per_sample']:.2f} |")
        if i in (1, 2, 3):
            traces.append(read_trace(work / f"plant_{i}" / "traces.h5"))
            labels.append(label)
    save(overlay_plot(traces, labels, "x"), img / "linear_vs_nonlinear_x", ("png",))
    save(overlay_plot(traces[1:], labels[1:], "h"), img / "nonlinear_levels", ("png",))
    drift1, drift4 = cfgs[4].simulated_plant.drift()[0], cfgs[3].simulated_plant.drift()[0]  # matched parts
    from mmctl.core.models import four_tank_equilibrium

    params = cfgs[3].plant_spec.details["parameters"]
    gaps = [float(np.abs(four_tank_equilibrium(params, op.q_s) - np.array(op.h_s)).max())
            for op in cfgs[3].plant_spec.details["points"]]
    gap_txt = ", ".join(f"{g:.3f} m (row {i + 1})" for i, g in enumerate(gaps))
    table = "\n".join(lines)
    return f"""## 3. The linear multi-model against the nonlinear plant

`plant.simulate: nonlinear` (configs/four_tank_nonlinear.yaml) integrates the tank equations
(Torricelli outflows, pumps saturated to [0, q_max] = [0, 3.26] x [0, 4] m^3/h, levels >= 0)
while the controller keeps the four linear models of Table I. The deviations x = h - h_ref,
u = q - q_s are taken around one operating point (a physical plant has no switching signal;
its linearisation follows its levels).

{table}

- With the printed parameters the rows of Table I are not equilibria of the tank equations:
  the levels at which q_s holds the plant at rest differ from the printed h_s by up to
  {gap_txt}; only row 4 (the nominal point of the benchmark the data come from) is close.
  Around the equilibrium levels of row 4 the paper's controller regulates the physical plant
  as it does the linear model with alpha = 4 fixed.
- Around row 4's printed levels x = 0 is not an equilibrium: the drift there has a matched
  part B+ f = {np.round(drift4, 4).tolist()} m^3/h, which the ISM rejects with the disturbance,
  and an unmatched part that no input in the range of B cancels, so the loop settles at an
  offset (final norm(x) in the table).
- Around row 1's printed levels the matched drift is {np.round(drift1, 3).tolist()} m^3/h; with
  the disturbance (up to 0.25) it exceeds the ISM amplitude beta = 3.51 norm(x) + 0.24 near
  x = 0, the sliding mode is lost (max abs(s) in the table) and x settles where beta covers
  it. A larger `ism.offset` restores it; the paper's gain was chosen for the linear
  multi-model, where the only matched term is phi.

![linear vs nonlinear](img/results/linear_vs_nonlinear_x.png)
![levels](img/results/nonlinear_levels.png)
"""


# ------------------------------------------------------------------------ 4. reduction payoff
def section_reduction(img: Path, quick: bool) -> str:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from mmctl.core.controller import MinMaxMPC, MPCSettings, design
    from mmctl.core.minmax import project_simplex
    from mmctl.core.models import FourTankParameters, MultiModel, four_tank_A, four_tank_B
    from mmctl.core.riccati import riccati_recursion

    Ns = [2, 4, 8] if quick else [2, 4, 8, 16, 32]
    steps = 5 if quick else 20
    p = FourTankParameters(S=0.06, a=(1.31e-4, 1.51e-4, 9.27e-5, 8.82e-5), g=9.81, gamma_a=0.3,
                           gamma_b=0.4)
    rng = np.random.default_rng(0)
    x0 = np.array([0.032, 0.033, 0.032, 0.033])
    res: dict[tuple[int, str], dict] = {}

    def settings(hs: np.ndarray, form: str) -> MPCSettings:
        N = hs.shape[0]
        return MPCSettings(Np=6, Ts=15.0, Q=np.stack([np.eye(4)] * N),
                           R=np.stack([0.01 * np.eye(2)] * N), x_lower=p.S * (0.2 - hs),
                           x_upper=p.S * (1.2 - hs), u0_lower=np.array([-0.5, -0.6]),
                           u0_upper=np.array([0.8, 0.6]), formulation=form)

    hw = np.random.default_rng(99).uniform(0.25, 0.9, size=(2, 4))
    for form in ("reduced", "full"):  # first-call costs (imports, caches) out of the timings
        MinMaxMPC(design(MultiModel(np.stack([four_tank_A(p, h) for h in hw]), four_tank_B(p)),
                         settings(hw, form))).step(x0)
    for N in Ns:
        hs = rng.uniform(0.25, 0.9, size=(N, 4))  # N four-tank operating points
        A = np.stack([four_tank_A(p, h) for h in hs])
        model = MultiModel(A, four_tank_B(p))
        for form in ("reduced", "full"):
            st = settings(hs, form)
            designs = []
            for _ in range(3):  # the offline design, best of three
                t0 = time.perf_counter()
                d = design(model, st)
                ctrl = MinMaxMPC(d)
                designs.append(time.perf_counter() - t0)
            t_design = min(designs)
            per, mu_t, qp_t, U0 = [], [], [], []
            for k in range(steps):
                s = ctrl.step(x0 * 0.85**k)
                per.append(s.solve_time)
                mu_t.append(s.mu_time)
                qp_t.append(s.qp_time)
                U0.append(s.u0)
            mu = project_simplex(rng.random(N))
            ext = d.ext
            reps = []
            for _ in range(5):
                t0 = time.perf_counter()
                riccati_recursion(d.Ad_ext, d.Bd_ext, ext.stack(d.Qd, mu), ext.stack_cross(d.Md, mu),
                                  np.tensordot(mu, d.Rd, axes=1), ext.stack(d.Pw, mu), st.Np)
                reps.append(time.perf_counter() - t0)
            res[N, form] = {
                "ne": ext.ne, "vars": ctrl.nu + ctrl.ns, "rows": ctrl.constraints.G.shape[0],
                "sparse_vars": st.Np * (ext.ne + 2), "design": t_design,
                "sample": statistics.median(per), "mu": statistics.median(mu_t),
                "qp": statistics.median(qp_t), "ric": min(reps), "u0": np.array(U0),
            }
    lines = ["| N | extended state full / reduced | condensed QP variables, rows (both) | "
             "non-condensed QP variables full / reduced | design [ms] full / reduced | "
             "time per sample [ms] full / reduced (mu°, QP) | Riccati (28) [ms] full / reduced | "
             "max abs(delta u0) |", "|---|---|---|---|---|---|---|---|"]
    for N in Ns:
        f, r = res[N, "full"], res[N, "reduced"]
        du = float(np.abs(f["u0"] - r["u0"]).max())
        lines.append(
            f"| {N} | {f['ne']} / {r['ne']} | {r['vars']}, {r['rows']} | {f['sparse_vars']} / "
            f"{r['sparse_vars']} | {1e3 * f['design']:.1f} / {1e3 * r['design']:.1f} | "
            f"{1e3 * f['sample']:.2f} ({1e3 * f['mu']:.2f}, {1e3 * f['qp']:.2f}) / "
            f"{1e3 * r['sample']:.2f} ({1e3 * r['mu']:.2f}, {1e3 * r['qp']:.2f}) | "
            f"{1e3 * f['ric']:.2f} / {1e3 * r['ric']:.2f} | {du:.1e} |")
    fig, ax = plt.subplots(figsize=(7, 4))
    from matplotlib.ticker import NullFormatter

    for form, mk in (("full", "s--"), ("reduced", "o-")):
        for key, label, color in (("sample", "time per sample", "C0"),
                                  ("ric", "Riccati recursion (28)", "C1"),
                                  ("design", "offline design", "C2")):
            ax.loglog(Ns, [1e3 * res[N, form][key] for N in Ns], mk, color=color,
                      label=f"{label}, {form}")
    ax.set_xlabel("number of models N")
    ax.set_ylabel("ms")
    ax.set_xticks(Ns, [str(N) for N in Ns])
    ax.xaxis.set_minor_formatter(NullFormatter())
    ax.legend(fontsize="x-small")
    ax.grid(alpha=0.3, which="both")
    ax.set_title("payoff of the reduction (four-tank models, n = 4, m = 2, Np = 6)")
    fig.tight_layout()
    fig.savefig(img / "reduction.png", dpi=130)
    plt.close(fig)
    Nl = Ns[-1]
    f, r = res[Nl, "full"], res[Nl, "reduced"]
    d_ratio = [res[N, "full"]["design"] / res[N, "reduced"]["design"] for N in Ns]
    lo_d, hi_d = min(d_ratio), max(d_ratio)
    table = "\n".join(lines)
    return f"""## 4. The payoff of the reduction

N random four-tank operating points (levels uniform in [0.25, 0.9] m, seed 0), the paper's
B, Q = I, R = 0.01 I, Np = 6, Ts = 15 s, the paper's state-box formula per model; the
controller steps through {steps} states x0 0.85^k (median times).

{table}

- The reduction shrinks the extended state from nN to (n-m)N+m ({f['ne']} -> {r['ne']} at N = {Nl}).
- mmctl condenses the QP (inputs and one slack per stage and state component are the only
  variables), so the QP the solver sees has the same size in both forms and the time per
  sample is the same: the reduction changes the prediction matrices, not the optimisation.
  The same holds for mu° (computed from the condensed costs).
- Where the extended state is a decision variable - the paper's Riccati recursion (28) for
  V(mu), and a non-condensed (sparse) QP - the reduction pays: the recursion is
  {f['ric'] / r['ric']:.1f}x faster at N = {Nl}, and a sparse QP would have
  {f['sparse_vars']} instead of {r['sparse_vars']} variables. The offline design (best of three,
  dominated by condensing, which works on each model's own n states) takes {lo_d:.2f} to
  {hi_d:.2f} times as long in the full form as in the reduced one.
- Full and reduced give the same moves (last column; the difference is solver tolerance).

![reduction](img/results/reduction.png)
"""


# ------------------------------------------------------------------------ 5. scenario MPC
def section_scenario(work: Path, img: Path, workers: int, quick: bool) -> str:
    from mmctl.study.compare import COLUMNS

    base = shorten(read_yaml(PAPER), quick)
    out = work / "compare_scenario"
    res = run_compare(base, list(SCENARIO_KINDS), out, str(PAPER), workers=workers,
                      stream=open(os.devnull, "w"))
    for sig in ("x", "u0", "J"):
        shutil.copy(out / f"compare_{sig}.png", img / f"scenario_compare_{sig}.png")
    worst = copy.deepcopy(base)
    worst["controller"] = {"scenario_cost": "max"}
    out_max = work / "compare_scenario_max"
    res_max = run_compare(worst, ["multistage", "ism_multistage"], out_max, str(PAPER),
                          workers=workers, stream=open(os.devnull, "w"))
    rows = {r["controller"]: r for r in res.rows}
    for r in res_max.rows:
        rows[f"{r['controller']} (max)"] = {**r, "controller": f"{r['controller']} (max)"}
    order = ["ism_minmax", "ism_multistage", "ism_multistage (max)", "minmax", "multistage",
             "multistage (max)"]
    table = markdown_table([rows[k] for k in order])
    assert [c[0] for c in COLUMNS][:2] == ["controller", "status"]

    def val(k: str, key: str = "ise") -> float:
        return float(rows[k][key])

    def ratio(a: str, b: str) -> str:
        return fmt(val(a) / val(b), ".4g")

    def ms(k: str) -> str:
        return fmt(val(k, "time_per_sample_ms"), ".2f")

    from mmctl.trace import read_trace

    mu_p = read_trace(out / rows["ism_minmax"]["dir"] / "traces.h5").mpc["mu"]
    mu_s = read_trace(out_max / rows["ism_multistage (max)"]["dir"] / "traces.h5").mpc["mu"]
    same_worst = int((mu_p.argmax(axis=1) == mu_s.argmax(axis=1)).sum())
    n_samples = len(mu_p)
    worst_models = sorted({int(i) + 1 for i in mu_p.argmax(axis=1)})

    def qp_samples(k: str) -> int:
        folder = out_max if k.endswith("(max)") else out
        st = read_trace(folder / rows[k]["dir"] / "traces.h5").mpc["qp_status"]
        return int(sum(str(q) != "unconstrained" for q in st))

    binding = ", ".join(f"`{k}` {qp_samples(k)}" for k in order) + f" of {n_samples}"
    close = max(abs(val("ism_multistage") / val("ism_minmax") - 1),
                abs(val("multistage") / val("minmax") - 1),
                abs(val("ism_multistage (max)") / val("ism_minmax") - 1),
                abs(val("multistage (max)") / val("minmax") - 1))
    verdict = ("regulates as" if close < 0.01 else "comes within 5 % of" if close < 0.05
               else "differs by more than 5 % in ISE from")

    peer = _peer_line(quick)
    cfg = validate(base)
    m, N, Np = cfg.m, cfg.N, cfg.cfg.mpc.Np
    return f"""## 5. The paper's controller against scenario MPC

`mmctl compare configs/four_tank.yaml --controllers {",".join(SCENARIO_KINDS)}`, and the
two scenario kinds again with `--set controller.scenario_cost=max`: the same plant, disturbance,
schedule, x0, weights and boxes (the paper's exact cost and CARE terminal for all). The scenario
MPC is do-mpc's robust multi-stage MPC with robust horizon 1 (the first move shared by the four
scenarios, each scenario its own moves after it; docs/paper-notes.md, "Scenario MPC"):
`mean` weighs the scenarios equally (do-mpc's), `max` takes the worst one. Without ISM
(`minmax`, `multistage`) the MPC predicts with the plant models A^alpha and meets the matched
disturbance unaided; with ISM it predicts with the sliding dynamics Abar^alpha.

{table}
Columns as in section 1 (ISE = int ||x||^2 dt and the efforts over every fine step, the
violations of the active model's box and of every model's box, time per sample = mean
controller wall time per MPC sample).

Read from the table:
- with the ISM: ISE of `ism_multistage` / `ism_minmax` = {ratio("ism_multistage", "ism_minmax")}
  (mean) and {ratio("ism_multistage (max)", "ism_minmax")} (max); without it, `multistage` /
  `minmax` = {ratio("multistage", "minmax")} (mean) and {ratio("multistage (max)", "minmax")}
  (max). On this example the scenario MPC {verdict} the paper's min-max. The worst scenario of
  `max` is the paper's worst model at {same_worst} of {n_samples} samples (mu one-hot on model
  {", ".join(map(str, worst_models))} in both): letting each scenario its own tail after the
  first move then changes the first move little;
- the ISM pays as much for the scenario MPC as for the min-max: ISE without / with ISM is
  {ratio("multistage", "ism_multistage")} for the scenario MPC (mean), {ratio("minmax", "ism_minmax")}
  for the min-max; neither MPC models the matched disturbance, whose mean is not zero (final
  norm(x) {fmt(val("multistage", "final_norm_x"))} without ISM,
  {fmt(val("ism_multistage", "final_norm_x"))} with);
- time per sample: the scenario QP has the shared move and every scenario's tail as variables
  ({m + N * m * (Np - 1)} instead of {m * Np} on the example), and `max` is an epigraph problem
  solved by SQP (a few QPs where a limit binds). `ism_multistage`: {ms("ism_multistage")} ms (max:
  {ms("ism_multistage (max)")} ms), the paper's controller {ms("ism_minmax")} ms; without ISM
  `multistage` {ms("multistage")} ms (max: {ms("multistage (max)")} ms), `minmax` {ms("minmax")}
  ms. Samples at which a limit binds (a QP is solved; the others take the unconstrained
  solution): {binding}.
{peer}

Over 50 seeds of random switching, noise within A2 and 5 % model mismatch the same four kinds
are compared in section 6 ("The paper's controller against scenario MPC over the ensemble").

![states](img/results/scenario_compare_x.png)
![MPC input](img/results/scenario_compare_u0.png)
![cost](img/results/scenario_compare_J.png)
"""


def _peer_line(quick: bool) -> str:
    """do-mpc on the scenario problem (mmctl/study/peers.py), when it is installed."""
    try:
        import warnings

        warnings.filterwarnings("ignore")
        from mmctl.build import build
        from mmctl.study.peers import (
            comparable_controller,
            dompc_controller,
            peer_config,
            run_states,
            timed_first_moves,
        )
    except ImportError:
        return "- do-mpc is not installed: its comparison is not part of this document."
    raw = peer_config(samples=20)
    exp = build(validate(raw))
    states = run_states(raw)
    ours, theirs = comparable_controller(exp), dompc_controller(exp)
    err, t_ours, t_theirs = timed_first_moves(ours, theirs, states)
    import do_mpc

    return f"""- checked against do-mpc {do_mpc.__version__} on the discrete-time form of the same
  problem (`multistage` with `mpc.cost_discretization: sampled`, `mpc.terminal: stage`, no state
  bounds; tests/study/test_peers.py): at the 20 sampled states of that run the first moves agree to
  {max(err):.1e} (relative), and a sample takes {1e3 * statistics.median(t_ours):.3f} ms in mmctl
  against {1e3 * statistics.median(t_theirs):.2f} ms in do-mpc's `make_step` (IPOPT), medians
  (`python benchmarks/bench_peers.py` times it properly, with the states where U0 binds)."""


MONTE_CARLO = ROOT / "configs" / "sweeps" / "monte_carlo.yaml"  # the ensemble study
MONTE_CARLO_PEERS = ROOT / "configs" / "sweeps" / "monte_carlo_peers.yaml"  # kinds x seeds
UNCERTAIN = ROOT / "configs" / "four_tank_uncertain.yaml"  # its base: the example under uncertainty
ENSEMBLE_METRICS = ("ise", "max_abs_s", "max_state_violation", "final_norm_x")


def _ensemble(work: Path, img: Path, workers: int, quick: bool, sweep_file: Path,
              name: str) -> tuple[int, float, str]:
    """Run the study of ``sweep_file`` on configs/four_tank_uncertain.yaml into work/name, write
    its stats and img/name.png; (runs, seconds, markdown table of ENSEMBLE_METRICS)."""
    from mmctl.api import ensemble_bands, stats
    from mmctl.plots import ensemble_plot, save
    from mmctl.study.grammar import add_seeds, load_sweep_file, sweep_file_sections
    from mmctl.study.spec import build_sweep
    from mmctl.study.sweep import run_sweep

    grid, random, seeds = sweep_file_sections(load_sweep_file(sweep_file))
    if seeds is not None:
        grid = add_seeds(grid, seeds[:4] if quick else seeds)
    spec = build_sweep(shorten(read_yaml(UNCERTAIN), quick), grid, random)
    out = work / name
    t0 = time.perf_counter()
    run_sweep(spec, out, str(sweep_file), workers=workers, plots=False, stream=open(os.devnull, "w"))
    took = time.perf_counter() - t0
    table = stats(out, write=True)
    save(ensemble_plot(ensemble_bands(out)), img / name, ["png"])
    lines = ["| group | runs | ok / degraded / diverged / failed | metric | mean | std | 5 % | median "
             "| 95 % |", "|---|---:|---|---|---:|---:|---:|---:|---:|"]
    for _, r in table[table["metric"].isin(ENSEMBLE_METRICS)].iterrows():
        shares = " / ".join(f"{100 * r[f'frac_{c}']:.0f} %" for c in ("ok", "degraded", "diverged", "failed"))
        lines.append(f"| {r['group']} | {r['runs']} | {shares} | {r['metric']} | {fmt(r['mean'])} | "
                     f"{fmt(r['std'])} | {fmt(r['q05'])} | {fmt(r['q50'])} | {fmt(r['q95'])} |")
    return len(spec.runs), took, "\n".join(lines)


def section_ensemble(work: Path, img: Path, workers: int, quick: bool,
                     sweep_file: Path = MONTE_CARLO, peers_file: Path = MONTE_CARLO_PEERS) -> str | None:
    """6. The Monte Carlo study (``sweep_file``: grid, random and/or seeds) on
    configs/four_tank_uncertain.yaml: the statistics of summarize --stats and the bands of plot
    --ensemble; then the paper's controller against the scenario MPC over an ensemble
    (``peers_file``, when it exists). None (no section) while the study's sweep file does not
    exist. ``quick``: short runs, at most 4 seeds a group."""
    if not sweep_file.is_file():
        return None
    runs, took, table = _ensemble(work, img, workers, quick, sweep_file, "ensemble")
    rel = sweep_file.relative_to(ROOT) if sweep_file.is_relative_to(ROOT) else sweep_file.name
    text = f"""## 6. Monte Carlo: the paper example under uncertainty

`configs/four_tank_uncertain.yaml`: the paper example with a random switching signal (dwell
times uniform in 50-300 s), band-limited noise added to the matched disturbance and the sum
clipped to the bound delta of A2, and the simulated models perturbed by 5 % (the controller
keeps Table I's); every element drawn from the run's seed.
`mmctl sweep configs/four_tank_uncertain.yaml --sweep-file {rel} --no-plots --workers {workers}`, then
`mmctl summarize --stats` and `mmctl plot --ensemble`: {runs} runs in {took:.0f} s on
{workers} workers. Statistics over the runs with results; std with ddof = 1, numpy's linear
quantiles.

{table}

![ensemble](img/results/ensemble.png)
"""
    if peers_file.is_file():
        runs, took, table = _ensemble(work, img, workers, quick, peers_file, "ensemble_peers")
        rel = peers_file.relative_to(ROOT) if peers_file.is_relative_to(ROOT) else peers_file.name
        text += f"""
### The paper's controller against scenario MPC over the ensemble

`mmctl sweep configs/four_tank_uncertain.yaml --sweep-file {rel} --no-plots --workers {workers}`:
{runs} runs in {took:.0f} s, the same seeds (so the same switching, noise and mismatch) for
every controller kind (section 5 compares them on the example's one run).

{table}

![ensemble of the controller kinds](img/results/ensemble_peers.png)
"""
    return text


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--out", type=Path, default=ROOT / "docs", help="where results.md and img/results go")
    ap.add_argument("--work", type=Path, default=None, help="folder for the runs (default: temporary)")
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--quick", action="store_true", help="short runs (for tests), not for the docs")
    args = ap.parse_args()
    commit = _git_commit() or "unknown"  # before this script rewrites tracked files
    img = args.out / "img" / "results"
    img.mkdir(parents=True, exist_ok=True)
    tmp = None
    if args.work is None:
        tmp = tempfile.TemporaryDirectory(prefix="mmctl-results-")
        work = Path(tmp.name)
    else:
        work = args.work
        work.mkdir(parents=True, exist_ok=True)
    t0 = time.perf_counter()
    try:
        s1, paper_trace = section_controllers(work, img, args.workers, args.quick)
        s2 = section_exact(paper_trace, img, args.quick)
        s3 = section_nonlinear(work, img, args.quick)
        s4 = section_reduction(img, args.quick)
        s5 = section_scenario(work, img, args.workers, args.quick)
        s6 = section_ensemble(work, img, args.workers, args.quick)
    finally:
        if tmp is not None:
            tmp.cleanup()
    took = time.perf_counter() - t0
    head = f"""# Results

Generated by `{COMMAND}`{" --quick (short runs: not the published numbers)" if args.quick else ""}
in {took:.0f} s; do not edit by hand. mmctl {__version__}, commit {commit},
Python {platform.python_version()}, {platform.platform()}, {os.cpu_count()} CPUs. Times are
wall-clock on that machine and move by 10-30 % between runs; every other number is
reproducible to the digits shown (the chattering ISM moves the last digits of final norm(x)).

"""
    sections = [s1, s2, s3, s4, s5] + ([s6] if s6 else [])
    (args.out / "results.md").write_text(head + "\n".join(sections), encoding="utf-8")
    print(f"wrote {args.out / 'results.md'} and {img} in {took:.0f} s")


if __name__ == "__main__":
    main()
