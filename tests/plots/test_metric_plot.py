"""The metric plot of a sweep draws the runs that are not ok (a legend per status), or hides them
with --ok-only and says so."""

from __future__ import annotations

from conftest import sweep_cli
from typer.testing import CliRunner

from mmctl.cli import app
from mmctl.plots import metric_plot

runner = CliRunner()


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
    sweep_cli(tiny, out, "-p", "ism.beta_max=0.05,1.0", "-p", "mpc.Np=2,0")
    res = runner.invoke(app, ["plot", str(out), "--x", "mpc.Np", "--metric", "ise", "--hue",
                              "ism.beta_max"])
    assert res.exit_code == 0, res.output
    res = runner.invoke(app, ["plot", str(out), "--x", "mpc.Np", "--metric", "ise", "--ok-only",
                              "--out", str(tmp_path / "ok")])
    assert res.exit_code == 0 and (tmp_path / "ok" / "ise_vs_mpc.Np.png").is_file(), res.output
    res = runner.invoke(app, ["plot", str(out), "--ensemble", "--ok-only"])
    assert res.exit_code == 2 and "--ok-only" in res.output and len(res.output.splitlines()) == 1
