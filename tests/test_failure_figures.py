"""Figures and tables that show failures (issue 18, items 10-14): metric plots that draw the
runs that are not ok, each group's own U0 in the ensemble figure, a compact summarize, short
numbers in run names and messages, ensembles that grow and several sweep folders merged.
Real sweeps (the tiny config of test_sweep), real HDF5, the real CLI."""

from __future__ import annotations

import csv
from pathlib import Path

import h5py
import numpy as np
import pytest
import yaml
from conftest import TINY, summary_rows
from typer.testing import CliRunner

import mmctl
from mmctl.cli import app
from mmctl.plots import ensemble_plot, metric_plot
from mmctl.study.ensemble import read_ensemble
from mmctl.study.spec import build_sweep, short_names
from mmctl.study.table import row_for

runner = CliRunner()


@pytest.fixture
def tiny(tmp_path) -> Path:
    p = tmp_path / "tiny.yaml"
    p.write_text(yaml.safe_dump(TINY))
    return p


def sweep(cfg: Path, out: Path, *args: str) -> str:
    res = runner.invoke(app, ["sweep", str(cfg), *args, "--out", str(out), "--no-plots"])
    assert res.exit_code in (0, 1), res.output
    return res.output


# ------------------------------------------------------------------------------ item 10
def _row(x: str, hue: str, status: str, ise: str) -> dict:
    return {"run_id": x + hue, "name": f"k={x},h={hue}", "dir": "", "k": x, "h": hue,
            "status": status, "ise": ise}


METRIC_ROWS = [_row("1", "a", "ok", "1.0"), _row("2", "a", "degraded", "5.0"),
               _row("3", "a", "diverged at t = 2.5", "40.0"), _row("1", "b", "ok", "2.0"),
               _row("2", "b", "failed: boom", ""), _row("3", "b", "ok", "3.0")]


def _points(fig, marker: str) -> set[tuple[float, float]]:
    ax = fig.axes[0]
    out = set()
    for line in ax.get_lines():
        if line.get_marker() == marker:
            out |= {(float(a), float(b)) for a, b in zip(line.get_xdata(), line.get_ydata(),
                                                         strict=True)}
    return out


def test_metric_plot_draws_the_runs_that_are_not_ok_with_a_legend_per_status():
    fig = metric_plot(METRIC_ROWS, "k", "ise", "h")
    assert _points(fig, "o") == {(1.0, 1.0), (1.0, 2.0), (3.0, 3.0)}
    assert _points(fig, "D") == {(2.0, 5.0)}  # degraded: drawn where it is
    assert _points(fig, "X") == {(3.0, 40.0)}  # diverged
    failed = _points(fig, "v")  # no value: on the bottom edge, in axes coordinates
    assert failed == {(2.0, 0.02)}
    # the line of a hue group goes through every run with a value, the not-ok ones included
    lines = [ln for ln in fig.axes[0].get_lines() if ln.get_label() == "h = a"]
    assert [float(v) for v in lines[0].get_ydata()] == [1.0, 5.0, 40.0]
    labels = [t.get_text() for t in fig.axes[0].get_legend().get_texts()]
    assert labels[:2] == ["h = a", "h = b"]
    assert "degraded (1)" in labels and "diverged (1)" in labels and "ok (3)" in labels
    assert any(t.startswith("failed (1; no value") for t in labels)
    assert "not shown" not in fig.axes[0].get_title()
    assert fig.axes[0].get_yscale() == "linear"  # 1..40: not two decades


def test_metric_plot_ok_only_hides_them_and_says_so():
    fig = metric_plot(METRIC_ROWS, "k", "ise", "h", ok_only=True)
    assert _points(fig, "D") == _points(fig, "X") == _points(fig, "v") == set()
    assert _points(fig, "o") == {(1.0, 1.0), (1.0, 2.0), (3.0, 3.0)}
    assert "(3 runs not ok, not shown)" in fig.axes[0].get_title()
    ok = [r for r in METRIC_ROWS if r["status"] == "ok"]
    legend = fig.axes[0].get_legend()
    assert [t.get_text() for t in legend.get_texts()] == ["h = a", "h = b"]
    assert metric_plot(ok, "k", "ise").axes[0].get_legend() is None  # all ok: no status legend


def test_plot_ok_only_from_the_cli(tiny, tmp_path):
    out = tmp_path / "s"
    sweep(tiny, out, "-p", "ism.beta_max=0.05,1.0", "-p", "mpc.Np=2,0")
    res = runner.invoke(app, ["plot", str(out), "--x", "mpc.Np", "--metric", "ise", "--hue",
                              "ism.beta_max"])
    assert res.exit_code == 0, res.output
    res = runner.invoke(app, ["plot", str(out), "--x", "mpc.Np", "--metric", "ise", "--ok-only",
                              "--out", str(tmp_path / "ok")])
    assert res.exit_code == 0 and (tmp_path / "ok" / "ise_vs_mpc.Np.png").is_file(), res.output
    res = runner.invoke(app, ["plot", str(out), "--ensemble", "--ok-only"])
    assert res.exit_code == 2 and "--ok-only" in res.output and len(res.output.splitlines()) == 1


# ------------------------------------------------------------------------------ item 11
def _trace(path: Path, lower: list[float], upper: list[float], scale: float) -> None:
    path.parent.mkdir(parents=True)
    t = np.linspace(0.0, 1.0, 11)
    with h5py.File(path, "w") as f:
        f["t"] = t
        f["x"] = scale * np.exp(-t)[:, None] * np.ones((1, 2))
        f["u0"] = np.zeros((11, 1))
        f["s"] = np.zeros((11, 1))
        f.attrs["u0_lower"] = lower
        f.attrs["u0_upper"] = upper


def _u0_lines(fig) -> list[tuple[float, str]]:
    from matplotlib.colors import to_hex

    ax = fig.axes[1]  # the u0 panel
    return sorted((float(ln.get_ydata()[0]), to_hex(ln.get_color())) for ln in ax.get_lines()
                  if ln.get_linestyle() == "--")


def test_ensemble_draws_each_groups_own_u0(tmp_path):
    summary = []
    for i, (ism, box) in enumerate([("true", 2.0), ("true", 2.0), ("false", 3.0), ("false", 3.0)]):
        d = f"{i:04d}"
        _trace(tmp_path / d / "traces.h5", [-box], [box], 1.0 + i)
        summary.append({"run_id": d, "name": d, "dir": d, "ism.enabled": ism, "seed": str(i % 2),
                        "status": "ok"})
    ens = read_ensemble(tmp_path, summary, points=11)
    assert [g.u0_upper.tolist() for g in ens.groups] == [[2.0], [3.0]]
    assert [g.u0_lower.tolist() for g in ens.groups] == [[-2.0], [-3.0]]
    fig = ensemble_plot(ens)
    got = _u0_lines(fig)
    colours = [ln.get_color() for ln in fig.axes[0].get_lines()]  # the groups' medians
    from matplotlib.colors import to_hex

    c = [to_hex(v) for v in colours]
    assert got == sorted([(-2.0, c[0]), (2.0, c[0]), (-3.0, c[1]), (3.0, c[1])])
    assert "each group's U₀" in fig._suptitle.get_text()
    # one group's box for all: one red pair, as before
    same = read_ensemble(tmp_path, [r for r in summary if r["ism.enabled"] == "true"], points=11)
    assert _u0_lines(ensemble_plot(same)) == [(-2.0, "#ff0000"), (2.0, "#ff0000")]


def test_ensemble_of_a_real_ism_on_off_sweep_has_two_u0(tiny, tmp_path):
    out = tmp_path / "s"
    sweep(tiny, out, "-p", "ism.enabled=true,false")
    ens = mmctl.ensemble_bands(out)
    on, off = ens.groups
    assert off.u0_upper.tolist() == [3.0]  # ISM off: U0 is U
    assert on.u0_upper[0] < 3.0  # ISM on: U shrunk by beta_max


# ------------------------------------------------------------------------------ item 13
def test_short_names_keep_distinct_values_distinct():
    assert short_names([6.779554061750642, 3.0]) == {"6.779554061750642": "6.78", "3.0": "3"}
    got = short_names([1.00001, 1.00002, 2.5])
    assert got == {"1.00001": "1.00001", "1.00002": "1.00002", "2.5": "2.5"}
    assert short_names([1, 1.0]) == {"1": "1", "1.0": "1.0"}  # no %g keeps them apart
    assert short_names([[0.123456789, 1], "a", True]) == {
        "[0.123456789, 1]": "[0.1235, 1]", "a": "a", "true": "true"}


def test_random_draws_get_short_distinct_names_and_folders():
    random = {"samples": 30, "seed": 1, "params": {"ism.gain": {"uniform": [3.0, 3.001]}}}
    spec = build_sweep(TINY, {}, random)
    names = [r.name for r in spec.runs]
    assert len(set(names)) == 30 and len({r.dirname for r in spec.runs}) == 30
    assert all(len(n) <= len("ism.gain=") + 8 for n in names), names  # not 17 digits
    values = {format(r.overrides["ism.gain"], ".17g") for r in spec.runs}
    assert len(values) == 30


def test_diverged_status_is_written_with_g_precision():
    spec = build_sweep(TINY, {"mpc.Np": [2]}, None)
    row = row_for(spec, spec.runs[0], {"status": "diverged", "diverged_at": 25.339000000000002})
    assert row["status"] == "diverged at t = 25.339"


def _header(output: str) -> list[str]:
    line = next(ln for ln in output.splitlines() if ln.startswith("┃"))
    return [c.strip() for c in line.strip("┃").split("┃")]


def test_summarize_compact_columns_all(tiny, tmp_path):
    out = tmp_path / "s"
    sweep(tiny, out, "-p", "mpc.Np=2,3", "--seeds", "2")
    res = runner.invoke(app, ["summarize", str(out)])
    assert res.exit_code == 0, res.output
    head = _header(res.output)
    assert head[:4] == ["name", "status", "why", "ise"] and head[-2:] == ["mpc.Np", "seed"]
    assert "wall_time" not in head and "run_id" not in head and len(head) <= 10
    assert max(map(len, res.output.splitlines())) <= 140  # readable, one line per run
    assert len([ln for ln in res.output.splitlines() if "mpc.Np=" in ln]) == 4
    res = runner.invoke(app, ["summarize", str(out), "--all"])
    assert res.exit_code == 0 and {"run_id", "wall_time", "warnings"} <= set(_header(res.output))
    res = runner.invoke(app, ["summarize", str(out), "--columns", "seed,ise", "--sort", "ise"])
    assert res.exit_code == 0 and _header(res.output) == ["seed", "ise"], res.output
    for args, named in ((["--columns", "nope"], "--columns"), (["--columns", "ise", "--all"],
                        "--columns"), (["--stats", "--all"], "--stats")):
        res = runner.invoke(app, ["summarize", str(out), *args])
        assert res.exit_code == 2 and named in res.output and len(res.output.splitlines()) == 1


# ------------------------------------------------------------------------------ item 14
def test_an_ensemble_grows_on_resume(tiny, tmp_path):
    out = tmp_path / "s"
    sweep(tiny, out, "-p", "mpc.Np=2,3", "--seeds", "2")
    before = {r["run_id"]: r["dir"] for r in summary_rows(out)}
    stamps = {p: p.stat().st_mtime_ns for p in out.glob("*/traces.h5")}
    text = sweep(tiny, out, "-p", "mpc.Np=2,3", "--seeds", "3", "--resume")
    assert "2 run now, 4 already done" in text, text
    after = summary_rows(out)
    assert len(after) == 6 and all(r["status"] == "ok" for r in after)
    assert [r["seed"] for r in after] == ["0", "1", "2"] * 2
    assert {r["run_id"]: r["dir"] for r in after if r["run_id"] in before} == before
    assert len({r["dir"] for r in after}) == 6
    assert stamps == {p: p.stat().st_mtime_ns for p in stamps}  # kept, not rerun
    meta = yaml.safe_load((out / "sweep.yaml").read_text())
    assert meta["grid"]["seed"] == [0, 1, 2] and len(meta["runs"]) == 6
    # a value of a grid key added: grows too; nothing to do the second time
    text = sweep(tiny, out, "-p", "mpc.Np=2,3,4", "--seeds", "3", "--resume")
    assert "3 run now, 6 already done" in text, text
    text = sweep(tiny, out, "-p", "mpc.Np=2,3,4", "--seeds", "3", "--resume")
    assert "0 run now, 9 already done" in text, text
    # a run left out (a seed, a value) or changed (the base) is not a growth
    for args in (["-p", "mpc.Np=2,3,4", "--seeds", "1:3"], ["-p", "mpc.Np=2,3", "--seeds", "3"],
                 ["-p", "mpc.Np=2,3,4", "--seeds", "4", "--set", "mpc.R=0.2"]):
        res = runner.invoke(app, ["sweep", str(tiny), *args, "--out", str(out), "--no-plots",
                                  "--resume"])
        assert res.exit_code == 2 and "definition changed" in res.output, res.output
        assert "not runs of the new definition" in res.output
    assert len(summary_rows(out)) == 9


def test_a_grown_sweep_still_verifies_the_runs_it_keeps(tiny, tmp_path):
    out = tmp_path / "s"
    sweep(tiny, out, "--seeds", "2")
    run0 = out / summary_rows(out)[0]["dir"]
    (run0 / "traces.h5").write_bytes(b"not hdf5")
    text = sweep(tiny, out, "--seeds", "3", "--resume")
    assert "2 run now, 1 already done; 1 damaged, rerun" in text, text
    assert all(r["status"] == "ok" for r in summary_rows(out))


def test_several_sweep_folders_merge(tiny, tmp_path):
    a, b = tmp_path / "a", tmp_path / "b"
    sweep(tiny, a, "--seeds", "2")
    sweep(tiny, b, "--seeds", "2:5")
    res = runner.invoke(app, ["summarize", str(a), str(b), "--columns", "sweep,seed"])
    assert res.exit_code == 0, res.output
    body = [ln for ln in res.output.splitlines() if ln.startswith("│")]
    assert [ln.split("│")[1:3] for ln in body] == [[f" {d:<5} ", f" {s:<4} "] for d, s in
                                                    [("a", 0), ("a", 1), ("b", 2), ("b", 3),
                                                     ("b", 4)]]
    # one ensemble: the same base config in both folders
    ens = mmctl.ensemble_bands([a, b])
    assert [(g.label, g.runs) for g in ens.groups] == [("all runs", 5)]
    ens = mmctl.ensemble_bands([a, b], by="sweep")
    assert [(g.label, g.runs) for g in ens.groups] == [("sweep=a", 2), ("sweep=b", 3)]
    res = runner.invoke(app, ["plot", str(a), str(b), "--ensemble", "--out", str(tmp_path / "f")])
    assert res.exit_code == 0 and (tmp_path / "f" / "ensemble.png").is_file(), res.output
    res = runner.invoke(app, ["summarize", str(a), str(b), "--stats", "--out", str(tmp_path / "st")])
    assert res.exit_code == 0 and "5 runs: ok 100.0 %" in res.output, res.output
    st = list(csv.DictReader(open(tmp_path / "st" / "stats.csv", newline="")))
    assert {r["runs"] for r in st} == {"5"}
    # other base configs: grouped by folder
    c = tmp_path / "c"
    sweep(tiny, c, "--seeds", "2", "--set", "ism.enabled=false")
    ens = mmctl.ensemble_bands([a, c])
    assert [(g.label, g.runs) for g in ens.groups] == [("sweep=a", 2), ("sweep=c", 2)]
    for args, named in ((["plot", str(a), str(b), "--ensemble"], "--out"),
                        (["summarize", str(a), str(b), "--stats"], "--out"),
                        (["summarize", str(a), str(a)], "SWEEP_DIR")):
        res = runner.invoke(app, args)
        assert res.exit_code == 2 and named in res.output and len(res.output.splitlines()) == 1


# ------------------------------------------------------------------------------ item 12
@pytest.fixture(scope="module")
def paper_trace():
    """45 s of the paper run (the disturbance of the config, the paper's sliding variable),
    in memory."""
    from conftest import PAPER_CONFIG, short_paper

    from mmctl.config import read_yaml

    return mmctl.simulate(short_paper(read_yaml(PAPER_CONFIG))).trace


def _drawn(fig):
    from matplotlib.backends.backend_agg import FigureCanvasAgg

    FigureCanvasAgg(fig).draw()
    return fig.canvas.get_renderer()


def test_fig1_zoom_hides_no_data(paper_trace):
    from mmctl.plots import fig1

    fig = fig1(paper_trace)
    _drawn(fig)
    phi, zoom = fig.axes[-2], fig.axes[-1]
    assert phi.get_ylabel() == zoom.get_ylabel() == "φₘ"
    assert zoom.get_xlim()[1] <= 2.5 and phi.get_xlim()[1] >= 40  # the zoom: the first 2 s
    # the zoom's axes (title included) lie below the phi panel's tick labels and x label
    top = zoom.get_tightbbox().y1
    assert top < phi.get_tightbbox().y0 - 1, (top, phi.get_tightbbox())
    for ax in fig.axes[:-1]:
        assert not ax.child_axes  # no inset over any panel
    assert all(ax.get_tightbbox().y0 >= 0 for ax in fig.axes)


def test_fig2_axis_labels_are_not_clipped(paper_trace):
    from mmctl.plots import fig2

    fig = fig2(paper_trace)
    renderer = _drawn(fig)
    ax = fig.axes[-1]
    assert float(np.abs(paper_trace["s"]).max()) < 1e-2  # small s: what clipped its label
    assert ax.yaxis.label.get_window_extent(renderer).x0 >= 0
    for a in fig.axes:
        assert a.get_tightbbox(renderer).x0 >= 0, a.get_ylabel()
    # the offset (1e-4) carries the scale: short tick labels
    assert max(len(t.get_text()) for t in ax.get_yticklabels()) <= 5


def _diverging_pair():
    import copy

    bad = copy.deepcopy(TINY)
    bad["plant"]["A"] = [[[5.0, 0.5, 0.0], [0.0, -2.0, 0.3], [0.1, 0.0, -1.5]]] * 2
    bad["mpc"]["u_bounds"] = {"lower": -0.01, "upper": 0.01}
    bad["mpc"]["x_bounds"] = {"lower": -100, "upper": 100}
    bad["ism"]["enabled"] = False
    return mmctl.simulate(TINY).trace, mmctl.simulate(bad).trace


def test_overlays_use_symlog_when_one_run_diverges():
    from mmctl.plots import compare_plot, overlay_plot, robust_linthresh

    good, bad = _diverging_pair()
    assert float(np.abs(bad["x"][:, 0]).max()) > 1000 * float(np.abs(good["x"][:, 0]).max())
    fig = overlay_plot([good, bad], ["tiny", "unstable"], "x")
    assert fig.axes[0].get_yscale() == "symlog"
    lin = fig.axes[0].yaxis.get_transform().linthresh
    assert lin == pytest.approx(float(np.abs(good["x"][:, 0]).max()))  # the bounded run: linear
    assert compare_plot([good, bad], ["tiny", "unstable"]).axes[0].get_yscale() == "symlog"
    # bounded runs only: linear, as before
    assert overlay_plot([good, good], ["a", "b"], "x").axes[0].get_yscale() == "linear"
    assert robust_linthresh([1.0, 2.0, 50.0]) is None
    assert robust_linthresh([1.0, 2.0, 1e4, 2e4]) == 2.0
    assert robust_linthresh([float("nan"), 0.0, 3.0]) is None


def test_total_input_is_labelled_u0_plus_u1():
    from mmctl.plots import overlay_plot

    good, _ = _diverging_pair()
    fig = overlay_plot([good], ["tiny"], "u")
    assert fig.axes[0].get_ylabel() == "u₀,₁ + u₁,₁"
    assert "u = u₀ + u₁" in fig.axes[0].get_title()
