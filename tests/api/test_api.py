"""The Python API end to end: load, simulate, run, open_trace, figures from both trace kinds,
xarray and pandas views, sweep and compare tables, the quickstart script and the notebook."""


from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import yaml
from conftest import PAPER_CONFIG, ROOT, short_paper

import mmctl

SHORT = {"simulation.duration": 60.0, "simulation.step": 0.01, "simulation.record_every": 10}


@pytest.fixture(scope="module")
def sim():
    return mmctl.simulate(mmctl.load_config(PAPER_CONFIG, SHORT))


def test_import_mmctl_is_light():
    code = ("import sys, mmctl; heavy = [m for m in ('numpy', 'scipy', 'matplotlib', 'h5py', "
            "'numba', 'piqp', 'pydantic') if m in sys.modules]; print(heavy)")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert out.stdout.strip() == "[]"


def test_public_names_resolve():
    for name in mmctl.__all__:
        assert getattr(mmctl, name) is not None
    with pytest.raises(AttributeError):
        mmctl.no_such_name  # noqa: B018


def test_load_config_from_every_kind_of_source(paper_raw):
    a = mmctl.load_config(PAPER_CONFIG)
    b = mmctl.load_config(str(PAPER_CONFIG))
    c = mmctl.load_config(PAPER_CONFIG.read_text())
    d = mmctl.load_config(paper_raw)
    assert a.raw == b.raw == c.raw == d.raw
    assert mmctl.load_config(a) is a
    e = mmctl.load_config(a, {"mpc.Np": 8, "mpc.x_bounds.2.upper": [0.05] * 4})
    assert e.cfg.mpc.Np == 8 and a.cfg.mpc.Np == 6  # the source is not changed
    assert np.all(e.x_upper[2] == 0.05)
    f = mmctl.load_config(PAPER_CONFIG, ["mpc.Np=9"])
    assert f.cfg.mpc.Np == 9
    assert paper_raw["mpc"]["Np"] == 6  # a mapping given is not changed either


@pytest.mark.parametrize(("source", "overrides", "key"), [
    ("name: x\n", None, "plant"),
    (PAPER_CONFIG, {"mpc.Np": 0}, "mpc.Np"),
    (PAPER_CONFIG, {"mpc.nope": 1}, "mpc.nope"),
    ("does/not/exist.yaml", None, "<file>"),
])
def test_load_config_errors_name_the_key(source, overrides, key):
    with pytest.raises(mmctl.ConfigError) as err:
        mmctl.load_config(source, overrides)
    assert key in str(err.value)


def test_simulate_writes_nothing_and_returns_the_run_summary(sim, tmp_path, monkeypatch):
    assert sim.out is None and sim.status == "ok"
    assert sim.summary["samples"] == 4 and sim.summary["status_counts"]["failed"] == 0
    json.dumps(sim.summary, allow_nan=False)  # strict JSON, as summary.json
    # the same keys and the same metrics as the CLI's summary.json of the same run
    monkeypatch.chdir(tmp_path)
    cfg_file = tmp_path / "c.yaml"
    cfg_file.write_text(yaml.safe_dump(short_paper(yaml.safe_load(PAPER_CONFIG.read_text()),
                                                   60.0, 0.01)))
    from typer.testing import CliRunner

    from mmctl.cli import app

    res = CliRunner().invoke(app, ["run", str(cfg_file), "--out", "r", "--no-plots"])
    assert res.exit_code == 0, res.output
    disk = json.loads((tmp_path / "r" / "summary.json").read_text())
    timing = {"import_time", "design_time", "controller_time", "fine_time", "time_per_sample",
              "time_per_fine_step", "write_time", "jit_time", "wall_time", "provenance",
              "name", "plot_time"}
    assert set(sim.summary) - timing == set(disk) - timing
    for k in ("ise", "final_norm_x", "max_abs_s", "status_counts", "samples", "fine_steps"):
        assert sim.summary[k] == pytest.approx(disk[k], rel=1e-9), k


def test_memory_and_file_traces_are_one_type_with_the_same_signals(sim, tmp_path):
    res = mmctl.run(mmctl.load_config(PAPER_CONFIG, SHORT), out=tmp_path / "run", plots=False)
    assert res.out == tmp_path / "run" and (res.out / "traces.h5").is_file()
    disk = mmctl.open_trace(res.out)
    assert type(disk) is type(sim.trace) is mmctl.Trace
    assert type(res.trace) is mmctl.Trace
    for key in ("t", "x", "u0", "alpha"):
        assert np.array_equal(sim.trace[key].shape, disk[key].shape)
    assert np.allclose(sim.trace["t"], disk["t"])
    assert np.allclose(sim.trace.mpc["u0"], disk.mpc["u0"], atol=1e-6)
    lazy = mmctl.open_trace(res.out / "traces.h5", lazy=True)
    assert np.array_equal(lazy["x"], disk["x"])


@pytest.mark.parametrize("content", [None, b"not an HDF5 file"])
def test_open_trace_refuses_what_is_not_a_trace_naming_the_path(tmp_path, content):
    path = tmp_path / "traces.h5"
    if content is not None:
        path.write_bytes(content)
    expected = r"^path: \S+ is not a (traces.h5 file|readable mmctl trace)"
    with pytest.raises(mmctl.MmctlError, match=expected) as info:
        mmctl.open_trace(path if content is not None else tmp_path / "missing")
    assert info.value.category == "trace error"


@pytest.mark.parametrize("which", ["memory", "file"])
def test_figures_draw_from_both_trace_kinds_and_write_nothing(sim, tmp_path, which, monkeypatch):
    import matplotlib

    matplotlib.use("Agg")
    monkeypatch.chdir(tmp_path)
    trace = sim.trace if which == "memory" else mmctl.run(
        mmctl.load_config(PAPER_CONFIG, SHORT), out=tmp_path / "r", plots=False).trace
    before = set(tmp_path.rglob("*"))
    for fig in (mmctl.plots.fig1, mmctl.plots.fig2, mmctl.plots.fig3, mmctl.plots.fig4):
        f = fig(trace)
        assert f.axes and any(ax.lines for ax in f.axes)
    assert set(tmp_path.rglob("*")) == before


def test_xarray_and_pandas_views(sim):
    ds = sim.trace.to_xarray()
    assert "t" in ds.coords and ds["x"].dims[0] == "t"
    assert ds["x"].attrs.get("units") and ds["x"].attrs.get("description")
    frame = sim.trace.samples_frame()
    assert len(frame) == sim.summary["samples"]
    assert {"t", "status"} <= set(frame.columns)


def test_sweep_and_compare_return_their_tables(tmp_path):
    base = mmctl.load_config(PAPER_CONFIG, SHORT)
    table = mmctl.sweep(base, {"mpc.Np": [4, 6]}, tmp_path / "sw")
    assert list(table["mpc.Np"]) == [4, 6] and set(table["status"]) == {"ok"}
    assert (tmp_path / "sw" / "summary.csv").is_file()
    cmp = mmctl.compare(base, ["ism_minmax", "minmax"], tmp_path / "cmp")
    assert len(cmp) == 2 and (tmp_path / "cmp" / "compare.md").is_file()


def test_quickstart_example_runs(tmp_path):
    out = subprocess.run([sys.executable, str(ROOT / "examples" / "quickstart.py"),
                          str(tmp_path / "figs")], capture_output=True, text=True, timeout=300,
                         env={**__import__("os").environ, "MPLBACKEND": "Agg"})
    assert out.returncode == 0, out.stderr
    assert "status ok" in out.stdout
    assert sorted(p.name for p in (tmp_path / "figs").iterdir()) == [f"fig{k}.png" for k in
                                                                      range(1, 5)]


def test_paper_notebook_executes():
    import nbclient  # the test extra installs them: the notebook cannot rot unnoticed
    import nbformat
    nb = nbformat.read(ROOT / "examples" / "paper.ipynb", as_version=4)
    client = nbclient.NotebookClient(nb, timeout=300, kernel_name="python3",
                                     resources={"metadata": {"path": str(ROOT / "examples")}})
    client.execute()
    images = [o for c in nb.cells if c.cell_type == "code" for o in c.get("outputs", [])
              if "image/png" in o.get("data", {})]
    assert len(images) >= 4  # Fig. 1-4 drawn
    assert not [o for c in nb.cells if c.cell_type == "code" for o in c.get("outputs", [])
                if o.get("output_type") == "error"]


def test_cli_run_is_the_api_run(monkeypatch, tmp_path):
    """`mmctl run` goes through mmctl.api.run (one code path)."""
    from typer.testing import CliRunner

    from mmctl import api
    from mmctl.cli import app

    calls = []
    real = api.run
    monkeypatch.setattr(api, "run", lambda *a, **k: calls.append(1) or real(*a, **k))
    res = CliRunner().invoke(app, ["run", str(PAPER_CONFIG), "--out", str(tmp_path / "r"),
                                   "--no-plots", "--set", "simulation.duration=30"])
    assert res.exit_code == 0, res.output
    assert calls == [1]


def test_examples_and_docs_exist():
    text = (ROOT / "docs" / "api.md").read_text()
    for name in ("load_config", "simulate", "run", "open_trace", "to_xarray", "samples_frame",
                 "sweep", "compare", "fig1"):
        assert name in text
    assert Path(ROOT / "examples" / "paper.ipynb").is_file()
