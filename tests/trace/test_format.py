"""The trace format (docs/trace-format.md): units and descriptions, dimension scales read by
xarray, strings as str, one Trace type for files and in-memory runs, older traces."""


from __future__ import annotations

import dataclasses
import sys
from pathlib import Path

import h5py
import matplotlib.pyplot as plt
import numpy as np
import pytest
import xarray as xr
import yaml
from conftest import DATA, ROOT, linear_raw, random_multimodel, short_paper
from typer.testing import CliRunner

from mmctl import plots
from mmctl.build import build
from mmctl.cli import app
from mmctl.config import read_yaml, validate
from mmctl.core.controller import ControllerStep
from mmctl.core.simulate import MemoryRecorder
from mmctl.errors import MissingExtra, MmctlError
from mmctl.trace import (
    FORMAT_VERSION,
    MPC_CHUNK,
    MPC_SIGNALS,
    PLANTS,
    Trace,
    TraceWriter,
    open_trace,
    read_trace,
)

runner = CliRunner()


V1 = DATA / "trace_v1.h5"


TIMES = ("solve_time", "mu_time", "qp_time")


NONLINEAR_CONFIG = ROOT / "configs" / "four_tank_nonlinear.yaml"


def _cli_run(tmp_path_factory, name: str, raw: dict) -> tuple[Path, dict]:
    d = tmp_path_factory.mktemp(name)
    cfg = d / "c.yaml"
    cfg.write_text(yaml.safe_dump(raw), encoding="utf-8")
    out = d / "run"
    res = runner.invoke(app, ["run", str(cfg), "--out", str(out), "--no-plots"])
    assert res.exit_code == 0, res.output
    return out / "traces.h5", raw


@pytest.fixture(scope="module")
def paper_trace(tmp_path_factory, paper_raw):
    return _cli_run(tmp_path_factory, "paper", short_paper(paper_raw, 45.0, 0.005))


@pytest.fixture(scope="module")
def nonlinear_trace(tmp_path_factory):
    return _cli_run(tmp_path_factory, "nonlinear", short_paper(read_yaml(NONLINEAR_CONFIG), 30.0, 0.005))


@pytest.fixture(scope="module")
def linear_trace(tmp_path_factory):
    A, B = random_multimodel(np.random.default_rng(7), 3, 2, 2)
    return _cli_run(tmp_path_factory, "linear", linear_raw(A, B))


def _datasets(f: h5py.File) -> dict[str, h5py.Dataset]:
    out = {}

    def visit(name: str, obj: object) -> None:  # returning a value would stop the visit
        if isinstance(obj, h5py.Dataset):
            out[name] = obj

    f.visititems(visit)
    return out


def _memory_trace(raw: dict) -> Trace:
    cfg = validate(raw)
    exp = build(cfg)
    rec = MemoryRecorder()
    result = exp.run(rec, exp.controller())
    return Trace.from_memory(rec, config=cfg, status=result.status)


def _assert_same(a: np.ndarray, b: np.ndarray, key: str) -> None:
    assert a.dtype == b.dtype and a.shape == b.shape, key
    if a.dtype.kind in "fc":
        np.testing.assert_allclose(a, b, rtol=1e-9, atol=1e-12, err_msg=key)
    else:
        np.testing.assert_array_equal(a, b, err_msg=key)


def _draws(fig: plt.Figure) -> bool:
    return any(len(line.get_xdata()) > 1 for ax in fig.axes for line in ax.get_lines())


def _fine_block(k: int, n: int, m: int, rows: int = 10) -> dict[str, np.ndarray]:
    return {"t": k + np.arange(rows) / rows, "x": np.zeros((rows, n)), "u": np.zeros((rows, m)),
            "u0": np.zeros((rows, m)), "u1": np.zeros((rows, m)), "s": np.zeros((rows, m)),
            "phi": np.zeros((rows, m)), "alpha": np.ones(rows)}


def test_every_ControllerStep_field_has_units_and_a_description():
    names = {f.name for f in dataclasses.fields(ControllerStep)}
    assert names <= set(MPC_SIGNALS), names - set(MPC_SIGNALS)
    assert set(MPC_SIGNALS) - names == {"t", "x"}  # no stale entry
    for name, (dims, units, desc) in MPC_SIGNALS.items():
        assert dims[0] == "t" and isinstance(units, str) and desc, name


@pytest.mark.parametrize("which", ["paper_trace", "nonlinear_trace", "linear_trace"])
def test_every_dataset_of_a_cli_trace_has_units_and_description(request, which):
    path, _ = request.getfixturevalue(which)
    with h5py.File(path) as f:
        assert f.attrs["format_version"] == FORMAT_VERSION == 2
        ds = _datasets(f)
        assert {"t", "x", "alpha", "mpc/t", "mpc/U", "mpc/status"} <= set(ds)
        for name, d in ds.items():
            assert isinstance(d.attrs.get("units"), str), name
            assert isinstance(d.attrs.get("description"), str) and d.attrs["description"], name
        # the mpc datasets are t, x and the fields of ControllerStep, nothing listed by hand
        assert set(f["mpc"]) == {"t", "x"} | {f.name for f in dataclasses.fields(ControllerStep)}
        units = {k: d.attrs["units"] for k, d in ds.items()}
        assert units["t"] == units["mpc/t"] == units["mpc/solve_time"] == "s"
        assert units["alpha"] == units["mpc/mu"] == "1"
        assert "1-based" in f["alpha"].attrs["description"]
        U = f["mpc/U"]
        assert U.attrs["Np"] * U.attrs["m"] == U.shape[1] and "u_{Np-1}" in U.attrs["layout"]
        if which == "linear_trace":  # a linear plant declares no units
            assert units["x"] == units["mpc/slack"] == "state unit"
            assert units["u"] == units["mpc/U"] == "input unit"
            assert f.attrs["state_unit"] == "state unit"
        else:
            assert units["x"] == units["mpc/x"] == "m" and f.attrs["state_unit"] == "m"
            assert units["u"] == units["u0"] == units["phi"] == units["mpc/U"] == "m3/h"
            assert units["s"] == "(m3/h) s"
        if which == "nonlinear_trace":
            assert units["plant/h"] == "m" and units["plant/q"] == units["plant/q_out"] == "m3/h"
            assert f["plant/h"].dims[0][0].name == "/t"
        else:
            assert "plant" not in f


@pytest.mark.parametrize("which", ["paper_trace", "nonlinear_trace"])
def test_xarray_reads_t_as_the_coordinate_of_root_and_mpc(request, which):
    path, _ = request.getfixturevalue(which)
    tr = read_trace(path)
    with xr.open_dataset(path, engine="h5netcdf") as ds:
        assert "t" in ds.coords and ds["t"].dims == ("t",)
        np.testing.assert_array_equal(ds["t"].values, tr["t"])
        assert ds["t"].attrs["units"] == "s" and ds["x"].attrs["units"] == "m"
        assert ds["x"].dims == ("t", "state") and ds["u"].dims == ("t", "input")
        assert ds["alpha"].dims == ("t",)
        np.testing.assert_array_equal(ds["model"].values, np.arange(1, 5))
        np.testing.assert_array_equal(ds["x"].values, tr["x"])
    with xr.open_dataset(path, engine="h5netcdf", group="mpc") as dm:
        assert "t" in dm.coords and dm["t"].dims == ("t",) and dm["t"].attrs["units"] == "s"
        np.testing.assert_array_equal(dm["t"].values, tr.mpc["t"])
        assert dm["mu"].dims == ("t", "model") and dm["U"].dims == ("t", "horizon_input")
        assert dm["x"].dims == ("t", "state") and dm["u0"].dims == ("t", "input")
        assert dm["J"].attrs["description"]
        assert all(type(s) is not bytes and isinstance(s, str) for s in dm["status"].values)
        assert list(dm["status"].values) == list(tr.mpc["status"])
    if which == "nonlinear_trace":
        with xr.open_dataset(path, engine="h5netcdf", group="plant") as dp:
            assert dp["h"].dims == ("t", "state") and dp["h"].attrs["units"] == "m"


def test_strings_read_back_as_str(paper_trace):
    tr = open_trace(paper_trace[0])
    for k in ("status", "qp_status", "rung"):
        assert tr.mpc[k].dtype.kind == "U", k
        assert all(isinstance(s, str) for s in tr.mpc[k]), k
    assert tr.mpc["status"][0] == "softened"  # x0 outside models 3/4 boxes
    for k in ("status", "config", "mmctl_version", "provenance", "state_unit", "controller_kind"):
        assert type(tr.attrs[k]) is str, k
    assert tr.attrs["complete"] is True and tr.mpc["mu_converged"].dtype == bool
    assert yaml.safe_load(tr.attrs["config"])["name"] == "four_tank_paper"
    with h5py.File(paper_trace[0]) as f:  # stored as variable-length UTF-8
        assert h5py.check_string_dtype(f["mpc/status"].dtype).encoding == "utf-8"


def test_to_xarray_one_dataset_with_coordinates_and_units(paper_trace, tmp_path):
    tr = open_trace(paper_trace[0])
    ds = tr.to_xarray()
    assert {"t", "sample", "sample_t", "state", "input", "model", "horizon_input"} <= set(ds.coords)
    assert ds.sizes["t"] == len(tr["t"]) and ds.sizes["sample"] == tr.samples == 3
    assert ds["x"].dims == ("t", "state") and ds["mpc_x"].dims == ("sample", "state")
    assert ds["mpc_U"].dims == ("sample", "horizon_input") and ds.sizes["horizon_input"] == 12
    assert ds["mpc_mu"].dims == ("sample", "model") and ds["x_lower"].dims == ("model", "state")
    np.testing.assert_array_equal(ds["sample_t"].values, tr.mpc["t"])
    np.testing.assert_array_equal(ds["mpc_J_models"].values, tr.mpc["J_models"])
    assert ds["x"].attrs["units"] == "m" and ds["sample_t"].attrs["units"] == "s"
    assert ds["mpc_U"].attrs["units"] == "m3/h" and ds["u0_lower"].attrs["units"] == "m3/h"
    for name, var in ds.variables.items():
        assert "units" in var.attrs and var.attrs.get("description"), name
    assert ds.attrs["format_version"] == 2 and ds.attrs["config"] == tr.attrs["config"]
    assert ds.attrs["state_unit"] == "m" and ds.attrs["seed"] == 0
    assert list(ds["mpc_status"].values) == ["softened", "solved", "solved"]
    # the active model's box: alpha is 1-based, so it selects the model coordinate directly
    box = ds["x_lower"].sel(model=ds["alpha"])
    np.testing.assert_array_equal(box.values, np.asarray(tr.attrs["x_lower"])[tr["alpha"] - 1])
    ds.to_netcdf(tmp_path / "again.nc", engine="h5netcdf")  # a valid netCDF dataset
    with xr.open_dataset(tmp_path / "again.nc", engine="h5netcdf") as back:
        np.testing.assert_array_equal(back["mpc_mu"].values, tr.mpc["mu"])


def test_samples_frame_one_row_per_sample(paper_trace):
    tr = open_trace(paper_trace[0])
    df = tr.samples_frame()
    assert len(df) == tr.samples == 3 and df.index.name == "sample"
    expected = {"t", "status", "qp_status", "rung", "slack", "J", "V", "gap", "iterations",
                "mu_iterations", "mu_converged", *TIMES, "u0_1", "u0_2",
                *(f"mu_{a}" for a in range(1, 5)), *(f"J_models_{a}" for a in range(1, 5)),
                *(f"x_{i}" for i in range(1, 5)),
                *(f"U_{k}_{j}" for k in range(6) for j in (1, 2))}
    assert set(df.columns) == expected
    np.testing.assert_array_equal(df["t"], tr.mpc["t"])
    np.testing.assert_array_equal(df["mu_3"], tr.mpc["mu"][:, 2])
    np.testing.assert_array_equal(df["U_1_2"], tr.mpc["U"][:, 3])  # u_{1,2} = U[1*m + 1]
    np.testing.assert_array_equal(df[["U_0_1", "U_0_2"]].to_numpy(), tr.mpc["u0"])
    assert list(df["status"]) == ["softened", "solved", "solved"]


@pytest.mark.parametrize("which", ["paper_trace", "nonlinear_trace"])
def test_memory_and_file_traces_of_one_run_are_the_same(request, which):
    path, raw = request.getfixturevalue(which)
    disk, mem = read_trace(path), _memory_trace(raw)
    assert type(disk) is type(mem) is Trace
    assert disk.data.keys() == mem.data.keys() and list(disk.mpc) == list(mem.mpc)
    for k in disk.data:
        _assert_same(disk[k], mem[k], k)
    for k in disk.mpc:
        if k not in TIMES:
            _assert_same(disk.mpc[k], mem.mpc[k], f"mpc/{k}")
    assert set(disk.attrs) - set(mem.attrs) == {"provenance"}  # the CLI's own
    for k, v in mem.attrs.items():
        _assert_same(np.asarray(disk.attrs[k]), np.asarray(v), k)
    assert disk.mpc_attrs.keys() == mem.mpc_attrs.keys() == {"u0_lower", "u0_upper"}
    assert disk.plant_attrs.keys() == mem.plant_attrs.keys()
    assert disk.var_attrs == mem.var_attrs
    assert disk.nonlinear == mem.nonlinear == (which == "nonlinear_trace")
    for tr in (disk, mem):
        draw = [plots.fig1, plots.fig2, plots.fig3, plots.fig4] + ([plots.fig5] if tr.nonlinear else [])
        for fig_fn in draw:
            fig = fig_fn(tr)
            assert _draws(fig), fig_fn.__name__
            plt.close(fig)
    xd, xm = disk.to_xarray(), mem.to_xarray()
    assert xd.sizes == xm.sizes and set(xd.variables) == set(xm.variables)


def test_an_empty_memory_run_is_a_trace():
    tr = Trace.from_memory(MemoryRecorder(), {"state_unit": "m"})
    assert tr.samples == 0 and tr["t"].shape == (0,) and tr.attrs["complete"] is True
    assert tr.var_attrs["x"]["units"] == "m" and tr.format_version == 2


def test_a_trace_of_format_1_still_reads():
    tr = open_trace(V1)
    assert "format_version" not in tr.attrs and tr.format_version == 1
    assert tr.samples == 3 and tr["x"].shape == (45, 4)
    assert list(tr.mpc["status"]) == ["softened", "solved", "solved"]
    assert all(type(s) is not bytes for s in tr.mpc["qp_status"])
    assert tr.attrs["complete"] is True and isinstance(tr.attrs["config"], str)
    # version 1 stored no units: they are inferred from the config the trace carries
    assert tr.units("x") == "m" and tr.units("mpc/U") == "m3/h"
    ds = tr.to_xarray()
    assert ds.attrs["format_version"] == 1 and ds["x"].attrs["units"] == "m"
    assert ds["mpc_U"].dims == ("sample", "horizon_input")
    assert len(tr.samples_frame()) == 3
    for fig_fn in (plots.fig1, plots.fig2, plots.fig3, plots.fig4):
        fig = fig_fn(tr)
        assert _draws(fig)
        plt.close(fig)


@pytest.mark.parametrize(("module", "call"), [("xarray", "to_xarray"), ("pandas", "samples_frame")])
def test_missing_analysis_extra_is_an_mmctl_error(monkeypatch, module, call):
    tr = open_trace(V1)
    monkeypatch.setitem(sys.modules, module, None)  # import now raises ImportError
    with pytest.raises(MissingExtra, match=r'pip install "mmctl\[analysis\]"') as info:
        getattr(tr, call)()
    assert isinstance(info.value, MmctlError) and module in str(info.value)


def test_streamed_trace_in_many_chunks_keeps_its_scales(tmp_path):
    """Several flushes of both buffers, then an incomplete close: the partial file reads."""
    n, m, N, Np = 3, 2, 2, 4
    w = TraceWriter(tmp_path / "traces.h5", n=n, m=m, N=N, Np=Np, config_yaml="name: x\n",
                    chunk=64)
    step = ControllerStep(u0=np.ones(m), U=np.arange(m * Np, dtype=float), mu=np.array([0.5, 0.5]),
                          J=1.0, J_models=np.ones(N), V=1.0, gap=0.0, mu_iterations=2,
                          mu_converged=True, status="solved", slack=0.0, iterations=3, rung="",
                          qp_status="ünïcode", solve_time=1e-3, mu_time=1e-4, qp_time=1e-4)
    samples = MPC_CHUNK + 44
    for k in range(samples):
        w.sample(float(k), np.zeros(n), step)
        t = k + np.arange(10) / 10
        w.fine({"t": t, "x": np.zeros((10, n)), "u": np.zeros((10, m)), "u0": np.zeros((10, m)),
                "u1": np.zeros((10, m)), "s": np.zeros((10, m)), "phi": np.zeros((10, m)),
                "alpha": np.full(10, 2)})
    partial = w.close(complete=False, status="interrupted: KeyboardInterrupt")
    assert partial.name == "traces.h5.partial"
    with xr.open_dataset(partial, engine="h5netcdf") as ds:
        assert ds.sizes["t"] == 10 * samples and ds["x"].dims == ("t", "state")
        np.testing.assert_allclose(ds["t"].values[:12], [*np.arange(10) / 10, 1.0, 1.1])
    with xr.open_dataset(partial, engine="h5netcdf", group="mpc") as dm:
        assert dm.sizes["t"] == samples and dm["U"].shape == (samples, m * Np)
        assert dm["qp_status"].values[-1] == "ünïcode"
    tr = open_trace(partial)
    assert tr.attrs["complete"] is False and tr.attrs["status"].startswith("interrupted")
    assert tr.mpc["qp_status"][0] == "ünïcode" and tr.mpc["mu_converged"].all()
    assert tr.units("x") == "state unit" and tr.units("mpc/iterations") == "1"


def test_a_plant_declares_its_trace_signals_in_one_line(tmp_path, monkeypatch):
    """A plant's signals are one entry of PLANTS: the writer creates them in the group plant
    (dims, units, description from the entry), the reader and Trace.from_memory give them
    back, to_xarray names their dims; nothing is hard-coded to the four-tank's h, q, q_out."""
    monkeypatch.setitem(PLANTS, "toy_cstr", {
        "temperature": (("t", "state"), "K", "reactor temperature"),
        "coolant": (("t", "input"), "{u}", "coolant flow")})
    n, m, N, Np = 2, 1, 2, 3
    step = ControllerStep(u0=np.ones(m), U=np.zeros(m * Np), mu=np.array([0.5, 0.5]), J=1.0,
                          J_models=np.ones(N), V=1.0, gap=0.0, mu_iterations=2,
                          mu_converged=True, status="solved", slack=0.0, iterations=3, rung="",
                          qp_status="solved", solve_time=0.0, mu_time=0.0, qp_time=0.0)
    rows = [{**_fine_block(k, n, m), "temperature": np.full((10, n), 300.0 + k),
             "coolant": np.full((10, m), -k)} for k in range(3)]
    config_yaml = "plant: {kind: toy_cstr}\n"
    w = TraceWriter(tmp_path / "traces.h5", n=n, m=m, N=N, Np=Np, config_yaml=config_yaml,
                    attrs={"input_unit": "L/min"}, plant={"volume": 2.0},
                    plant_kind="toy_cstr")
    rec = MemoryRecorder()
    for k, block in enumerate(rows):
        for r in (w, rec):
            r.sample(float(k), np.zeros(n), step)
            r.fine(block)
    path = w.close(complete=True)
    with h5py.File(path) as f:
        assert sorted(f["plant"]) == ["coolant", "temperature"]
        assert f["plant/temperature"].attrs["units"] == "K"
        assert f["plant/coolant"].attrs["units"] == "L/min"
        assert f["plant"].attrs["volume"] == 2.0
    disk = open_trace(path)
    mem = Trace.from_memory(rec, {"input_unit": "L/min"}, config_yaml=config_yaml,
                            plant={"volume": 2.0}, plant_kind="toy_cstr")
    for tr in (disk, mem):
        assert list(tr.data)[-2:] == ["temperature", "coolant"]
        np.testing.assert_array_equal(tr["temperature"][10:20], 301.0)
        assert tr.units("plant/coolant") == "L/min"
        assert tr.var_attrs["plant/temperature"]["description"] == "reactor temperature"
        ds = tr.to_xarray()
        assert ds["temperature"].dims == ("t", "state") and ds["coolant"].dims == ("t", "input")
        assert ds.attrs["plant_volume"] == 2.0
    with pytest.raises(KeyError, match="PLANTS"):
        TraceWriter(tmp_path / "other.h5", n=n, m=m, N=N, Np=Np, config_yaml="",
                    plant={}, plant_kind="no_such_plant")


def test_docs_list_every_dataset_and_attribute(nonlinear_trace):
    doc = (ROOT / "docs" / "trace-format.md").read_text(encoding="utf-8")
    with h5py.File(nonlinear_trace[0]) as f:
        names = set(_datasets(f)) | set(f.attrs) | set(f["mpc"].attrs) | set(f["plant"].attrs)
        names |= set(f["mpc/U"].attrs) - {"units", "description", "DIMENSION_LIST"}
    missing = sorted(n for n in names if f"`{n}`" not in doc)
    assert not missing, missing
    assert f"**{FORMAT_VERSION}**" in doc
