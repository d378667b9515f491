"""The tables of a sweep: short distinct run names and folders, numbers in g precision, summarize
compact / --columns / --all, several sweep folders merged."""

from __future__ import annotations

import csv

from conftest import TINY, sweep_cli
from typer.testing import CliRunner

import mmctl
from mmctl.cli import app
from mmctl.study.spec import build_sweep, short_names
from mmctl.study.table import row_for

runner = CliRunner()


def _header(output: str) -> list[str]:
    line = next(ln for ln in output.splitlines() if ln.startswith("┃"))
    return [c.strip() for c in line.strip("┃").split("┃")]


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


def test_summarize_compact_columns_all(tiny, tmp_path):
    out = tmp_path / "s"
    sweep_cli(tiny, out, "-p", "mpc.Np=2,3", "--seeds", "2")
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


def test_several_sweep_folders_merge(tiny, tmp_path):
    a, b = tmp_path / "a", tmp_path / "b"
    sweep_cli(tiny, a, "--seeds", "2")
    sweep_cli(tiny, b, "--seeds", "2:5")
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
    sweep_cli(tiny, c, "--seeds", "2", "--set", "ism.enabled=false")
    ens = mmctl.ensemble_bands([a, c])
    assert [(g.label, g.runs) for g in ens.groups] == [("sweep=a", 2), ("sweep=c", 2)]
    for args, named in ((["plot", str(a), str(b), "--ensemble"], "--out"),
                        (["summarize", str(a), str(b), "--stats"], "--out"),
                        (["summarize", str(a), str(a)], "SWEEP_DIR")):
        res = runner.invoke(app, args)
        assert res.exit_code == 2 and named in res.output and len(res.output.splitlines()) == 1
