"""Issue 20, item 5 and its "Also": crafted and damaged HDF5 traces.

A seeded battery of crafted files (made from a real trace with h5py): every one is refused by
``mmctl plot F``, ``mmctl plot --compare r0 F`` and ``mmctl.open_trace`` with one TraceError
line (exit 2), never a traceback or a MemoryError; bytes altered on disk are found by the
Fletcher32 checksums on read and by ``--resume``'s verification.
"""

from __future__ import annotations

import copy
import os
import shutil
from pathlib import Path

import h5py
import numpy as np
import pytest
from conftest import TINY
from typer.testing import CliRunner

import mmctl
from mmctl.cli import app
from mmctl.errors import TraceError
from mmctl.study.resume import verify_run
from mmctl.trace import read_trace

runner = CliRunner()
SEED = 20  # the battery's choices (rows, values, offsets) are drawn from it


@pytest.fixture(scope="module")
def real_run(tmp_path_factory) -> Path:
    """A real run folder of the TINY config (its trace written by mmctl)."""
    out = tmp_path_factory.mktemp("real") / "r0"
    raw = copy.deepcopy(TINY)
    mmctl.run(raw, out, plots=False)
    return out


def _replace(f: h5py.File, name: str, **kw) -> None:
    del f[name]
    f.create_dataset(name, **kw)


# Each crafting takes the open copy of the real trace, a seeded generator and the folder (for
# the side files of external storage and virtual datasets).
def mpc_as_dataset(f, rng, d):
    del f["mpc"]
    f["mpc"] = rng.standard_normal(3)


def x_as_strings(f, rng, d):
    rows = f["t"].shape[0]
    _replace(f, "x", data=np.array([f"s{i}" for i in range(rows)], dtype=object),
             dtype=h5py.string_dtype())


def x_three_d(f, rng, d):
    rows, n = f["x"].shape
    _replace(f, "x", data=rng.standard_normal((rows, n, 2)))


def x_lower_text(f, rng, d):
    f.attrs["x_lower"] = "not a box"


def x_lower_wrong_shape(f, rng, d):
    f.attrs["x_lower"] = rng.standard_normal(int(rng.integers(5, 9)))


def u_fewer_rows(f, rng, d):
    rows, m = f["u"].shape
    _replace(f, "u", data=rng.standard_normal((rows - int(rng.integers(1, rows)), m)))


def mpc_mu_fewer_rows(f, rng, d):
    s, N = f["mpc/mu"].shape
    _replace(f, "mpc/mu", data=np.full((s - 1, N), 1.0 / N))


def mpc_x_other_states(f, rng, d):
    s, n = f["mpc/x"].shape
    _replace(f, "mpc/x", data=rng.standard_normal((s, n + 2)))


def x_declared_huge(f, rng, d):  # 3.2 TB declared in a file of a few hundred KB
    n = f["x"].shape[1]
    _replace(f, "x", shape=(10**11, n), maxshape=(None, n), dtype="f8", chunks=(8192, n))


def mpc_u_declared_huge(f, rng, d):
    hu = f["mpc/U"].shape[1]
    _replace(f, "mpc/U", shape=(10**10, hu), maxshape=(None, hu), dtype="f8",
             chunks=(256, hu))


def mpc_u_not_a_horizon_of_inputs(f, rng, d):
    s = f["mpc/t"].shape[0]
    m = f["u"].shape[1]
    _replace(f, "u", data=rng.standard_normal((f["t"].shape[0], m + 1)))
    _replace(f, "mpc/u0", data=rng.standard_normal((s, m + 1)))


def external_storage_text_file(f, rng, d):
    text = d / "passwd.txt"
    text.write_text("root:x:0:0:root:/root:/bin/bash\n" * 4000)
    rows, n = f["x"].shape
    _replace(f, "x", shape=(rows, n), dtype="f8", external=[(str(text), 0, rows * n * 8)])


def virtual_dataset_non_hdf5(f, rng, d):
    other = d / "not_hdf5.bin"
    other.write_bytes(rng.bytes(4096))
    rows, n = f["x"].shape
    layout = h5py.VirtualLayout(shape=(rows, n), dtype="f8")
    layout[:] = h5py.VirtualSource(str(other), "x", shape=(rows, n))
    del f["x"]
    f.create_virtual_dataset("x", layout, fillvalue=0.0)


def soft_link_loop(f, rng, d):
    del f["x"]
    f["x"] = h5py.SoftLink("/x")


def soft_link_cycle_through_group(f, rng, d):
    del f["mpc/t"]
    f["mpc/t"] = h5py.SoftLink("/mpc/loop")
    f["mpc/loop"] = h5py.SoftLink("/mpc/t")


def external_link(f, rng, d):
    del f["u"]
    f["u"] = h5py.ExternalLink(str(d / "elsewhere.h5"), "/u")


def hard_link_cycle(f, rng, d):
    f["mpc"]["again"] = f["mpc"]  # the group inside itself


def missing_mpc_group(f, rng, d):
    del f["mpc"]


def missing_x(f, rng, d):
    del f["x"]


def missing_mpc_t(f, rng, d):
    del f["mpc/t"]


def plant_as_dataset(f, rng, d):
    f["plant"] = np.zeros(4)


def alpha_out_of_range(f, rng, d):
    a = f["alpha"][()]
    a[int(rng.integers(len(a)))] = 99
    f["alpha"][...] = a


def alpha_as_floats(f, rng, d):
    _replace(f, "alpha", data=rng.standard_normal(f["alpha"].shape[0]))


def future_format_version(f, rng, d):
    f.attrs["format_version"] = 99


def config_as_numbers(f, rng, d):
    f.attrs["config"] = rng.standard_normal(3)


def units_as_numbers(f, rng, d):
    f["x"].attrs["units"] = np.arange(3)


def mpc_status_as_numbers(f, rng, d):
    _replace(f, "mpc/status", data=np.zeros(f["mpc/t"].shape[0]))


def mpc_u0_lower_wrong_shape(f, rng, d):
    f["mpc"].attrs["u0_lower"] = np.zeros((2, 2, 2))


def chunks_too_large(f, rng, d):
    rows, n = f["x"].shape
    _replace(f, "x", data=rng.standard_normal((rows, n)), chunks=(2**24, n), maxshape=(None, n),
             compression="gzip")  # 400 MB chunks, deflated to a few KB


def compound_x(f, rng, d):
    rows = f["t"].shape[0]
    _replace(f, "x", data=np.zeros(rows, dtype=[("a", "f8"), ("b", "i4")]))


CRAFTED = [mpc_as_dataset, x_as_strings, x_three_d, x_lower_text, x_lower_wrong_shape,
           u_fewer_rows, mpc_mu_fewer_rows, mpc_x_other_states, x_declared_huge,
           mpc_u_declared_huge, mpc_u_not_a_horizon_of_inputs, external_storage_text_file,
           virtual_dataset_non_hdf5, soft_link_loop, soft_link_cycle_through_group,
           external_link, hard_link_cycle, missing_mpc_group, missing_x, missing_mpc_t,
           plant_as_dataset, alpha_out_of_range, alpha_as_floats, future_format_version,
           config_as_numbers, units_as_numbers, mpc_status_as_numbers, mpc_u0_lower_wrong_shape,
           chunks_too_large, compound_x]


def _crafted(real_run: Path, tmp_path: Path, craft) -> Path:
    run = tmp_path / "crafted"
    shutil.copytree(real_run, run)
    rng = np.random.default_rng([SEED, CRAFTED.index(craft)])
    with h5py.File(run / "traces.h5", "r+") as f:
        craft(f, rng, tmp_path)
    return run / "traces.h5"


def _one_trace_error(res) -> str:
    assert res.exit_code == 2, res.output
    assert "Traceback" not in res.output and "MemoryError" not in res.output
    lines = res.output.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("mmctl: trace error: "), res.output
    return lines[0]


def test_the_battery_has_at_least_24_crafted_files():
    assert len(CRAFTED) >= 24


def test_a_real_trace_passes_the_checks(real_run):
    tr = mmctl.open_trace(real_run / "traces.h5")
    assert tr.rows > 0 and tr.samples > 0
    res = runner.invoke(app, ["plot", str(real_run), "--fig", "1"])
    assert res.exit_code == 0, res.output


@pytest.mark.parametrize("craft", CRAFTED, ids=lambda c: c.__name__)
def test_a_crafted_trace_is_one_trace_error_everywhere(real_run, tmp_path, craft):
    bad = _crafted(real_run, tmp_path, craft)
    size = bad.stat().st_size
    line = _one_trace_error(runner.invoke(app, ["plot", str(bad)]))
    assert str(bad) in line
    _one_trace_error(runner.invoke(app, ["plot", "--compare", str(real_run), str(bad),
                                         "--out", str(tmp_path / "cmp")]))
    for lazy in (False, True):
        with pytest.raises(TraceError) as info:
            mmctl.open_trace(bad, lazy=lazy)
        assert "\n" not in str(info.value)
    ok, why = verify_run(bad.parent, {})
    assert not ok and why.startswith("traces.h5 ")
    if craft in (x_declared_huge, mpc_u_declared_huge):
        assert size < 2_000_000 and "declares shape" in line
    if craft in (external_storage_text_file, virtual_dataset_non_hdf5):
        assert "stored in this file" in line


@pytest.mark.parametrize("content", ["text", "truncated", "fifo", "directory"])
def test_what_is_not_an_hdf5_trace_file_is_one_trace_error(real_run, tmp_path, content):
    bad = tmp_path / "traces.h5"
    if content == "text":
        bad.write_text("not hdf5\n")
    elif content == "truncated":
        data = (real_run / "traces.h5").read_bytes()
        bad.write_bytes(data[: len(data) // 2])
    elif content == "fifo":
        os.mkfifo(bad)
    else:
        bad.mkdir()
    res = runner.invoke(app, ["plot", "--compare", str(real_run), str(bad), "--out",
                              str(tmp_path / "c")])
    _one_trace_error(res)
    if content == "fifo":  # the reader itself checks the file before h5py sees it
        with pytest.raises(TraceError, match="got a FIFO"):
            read_trace(bad)


def test_every_numeric_dataset_of_a_written_trace_has_a_fletcher32_checksum(real_run):
    with h5py.File(real_run / "traces.h5", "r") as f:
        sets = []
        f.visititems(lambda n, o: sets.append(o) if isinstance(o, h5py.Dataset) else None)
        numeric = [ds for ds in sets if h5py.check_string_dtype(ds.dtype) is None]
        assert len(numeric) >= 20
        assert all(ds.fletcher32 for ds in numeric), [ds.name for ds in numeric
                                                      if not ds.fletcher32]


def _zero_4k_inside(path: Path, dataset: str, rng) -> None:
    """Zero 4 KB of the bytes of a chunk of ``dataset`` that hold its rows (a chunk is
    allocated whole: its tail beyond the last row is already zeros), as a disk fault would."""
    with h5py.File(path, "r") as f:
        ds = f[dataset]
        k = int(rng.integers(ds.id.get_num_chunks()))
        info = ds.id.get_chunk_info(k)
        row_bytes = int(np.prod(ds.shape[1:], dtype=int)) * ds.dtype.itemsize
        rows = min(ds.chunks[0], ds.shape[0] - info.chunk_offset[0])
        used = min(info.size, rows * row_bytes)
        start = info.byte_offset + int(rng.integers(0, max(used - 1024, 1)))
    with open(path, "r+b") as fh:
        fh.seek(start)
        assert fh.read(4096).strip(b"\0"), "the zeroed bytes must hold data"
        fh.seek(start)
        fh.write(b"\0" * 4096)


@pytest.mark.parametrize(("dataset", "drawn"), [("x", True), ("u", False), ("mpc/U", True)])
def test_4kb_zeroed_inside_a_dataset_fails_its_checksum_on_read_and_on_resume(real_run, tmp_path,
                                                                               dataset, drawn):
    run = tmp_path / "r"
    shutil.copytree(real_run, run)
    ok, why = verify_run(run, {})
    assert ok, why
    _zero_4k_inside(run / "traces.h5", dataset, np.random.default_rng([SEED, len(dataset)]))
    ok, why = verify_run(run, {})
    assert not ok and "Fletcher32" in why
    with pytest.raises(TraceError, match="Fletcher32"):
        mmctl.open_trace(run)
    if drawn:  # the figures read it (lazily: a signal they do not draw is not read)
        res = runner.invoke(app, ["plot", str(run), "--out", str(tmp_path / "figs")])
        line = _one_trace_error(res)
        assert "fails its Fletcher32 checksum" in line


def test_nan_written_into_x_of_a_run_that_did_not_diverge(real_run, tmp_path):
    """Decision (docs/trace-format.md): a NaN written through HDF5 (its checksum recomputed)
    still reads - a figure shows the gap - but --resume's verification refuses the run, as
    mmctl records only finite times and states (a diverged run stops before)."""
    run = tmp_path / "r"
    shutil.copytree(real_run, run)
    rng = np.random.default_rng(SEED)
    with h5py.File(run / "traces.h5", "r+") as f:
        row = int(rng.integers(f["x"].shape[0]))
        f["x"][row, 0] = np.nan
    assert np.isnan(mmctl.open_trace(run)["x"][row, 0])
    ok, why = verify_run(run, {})
    assert not ok and f"non-finite x at row {row}" in why
