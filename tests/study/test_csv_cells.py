"""Issue 20, item 19: summary.csv's cells. A swept key ``name`` no longer takes over the
run-name column (it is written as ``swept:name``), and text a spreadsheet would evaluate as a
formula (``=``, ``+``, ``-``, ``@``, tab, CR) is written with a leading ``'``, numbers as they
are; every table reads back through mmctl's reader as it was written."""

from __future__ import annotations

import csv
import math

import pytest
import yaml
from conftest import TINY
from typer.testing import CliRunner

from mmctl.cli import app
from mmctl.study.spec import build_sweep
from mmctl.study.stats import ensemble_stats, swept_keys
from mmctl.study.table import escape_cell, load_rows, row_for, unescape_cell, write_csv

HOSTILE = ["=1+1", "+cmd|' /C calc'!A0", "-2+3+cmd|' /C calc'!A0", "@SUM(A1:A2)",
           "\t=1", "\r=1", "'quoted", "=HYPERLINK(\"http://x\",\"y\")", "-", "+", "-inf", "--1"]
NUMBERS = ["-0.5", "+3", "-1e-05", "1e+300", "0", "-.5", "5.", "-12"]


def raw_cells(path) -> list[list[str]]:
    with open(path, newline="", encoding="utf-8") as fh:
        return list(csv.reader(fh))


def test_formula_cells_are_escaped_and_numbers_kept(tmp_path):
    rows = [{"name": t, "status": "ok", "v": n}
            for t, n in zip(HOSTILE, [*NUMBERS, *NUMBERS], strict=False)]
    rows += [{"name": "plain", "status": "ok", "v": x} for x in (-0.5, -1e-300, 3, None, math.nan)]
    write_csv(tmp_path / "summary.csv", rows)
    cells = raw_cells(tmp_path / "summary.csv")[1:]
    for (name, _, v), r in zip(cells, rows, strict=True):
        if r["name"] in HOSTILE:
            assert name == "'" + r["name"], name
        if isinstance(r["v"], str):  # a number as text: written as it is
            assert v == r["v"]
    assert [c[2] for c in cells[-5:]] == ["-0.5", "-1e-300", "3", "", ""]
    for name, *_ in cells:  # no cell a spreadsheet would evaluate
        assert not name.startswith(("=", "+", "-", "@", "\t", "\r")), name
    back = load_rows(tmp_path)
    assert [r["name"] for r in back] == [r["name"] for r in rows]
    assert [float(r["v"]) for r in back[:len(HOSTILE)]] == \
        [float(x) for x in [*NUMBERS, *NUMBERS][:len(HOSTILE)]]


@pytest.mark.parametrize("text", [*HOSTILE, *NUMBERS, "", "a", "''", "x=-1"])
def test_escaping_round_trips(text):
    assert unescape_cell(escape_cell(text)) == text


def test_the_header_is_escaped_too(tmp_path):
    write_csv(tmp_path / "summary.csv", [{"name": "a", "=evil": "x", "status": "ok"}])
    assert raw_cells(tmp_path / "summary.csv")[0] == ["name", "'=evil", "status"]
    assert list(load_rows(tmp_path)[0]) == ["name", "=evil", "status"]


def test_a_swept_key_name_does_not_take_over_the_run_name(tmp_path):
    spec = build_sweep(dict(TINY), {"name": ["=1+1", "b"], "mpc.Np": [4]}, None)
    rows = [row_for(spec, r, None) for r in spec.runs]
    for row, r in zip(rows, spec.runs, strict=True):
        assert row["name"] == r.name  # the run's name, as in its folder's
        assert row["swept:name"] == r.overrides["name"]
    write_csv(tmp_path / "summary.csv", rows)
    header = raw_cells(tmp_path / "summary.csv")[0]
    assert header[:5] == ["run_id", "name", "dir", "swept:name", "mpc.Np"]
    back = load_rows(tmp_path)
    assert swept_keys(list(back[0])) == ["swept:name", "mpc.Np"]
    assert [r["swept:name"] for r in back] == ["=1+1", "b"]
    assert [r["name"] for r in back] == [r.name for r in spec.runs]
    stats = ensemble_stats(back, ["swept:name"])
    assert {s["swept:name"] for s in stats} == {"=1+1", "b"}


def test_a_grouping_key_named_as_a_statistic_keeps_its_own_column():
    rows = [{"run_id": "1", "name": "a", "dir": "d", "count": "7", "status": "ok", "ise": "1.0"}]
    (s,) = ensemble_stats(rows, ["count"])
    assert s["count"] == 1 and s["swept:count"] == "7"


def test_a_sweep_over_name_and_a_hostile_value_end_to_end(tmp_path):
    """The real CLI: a sweep over the config key ``name`` with a formula-looking value;
    summary.csv escapes it, summarize prints it as it is, --stats groups by it."""
    cfg = tmp_path / "tiny.yaml"
    cfg.write_text(yaml.safe_dump(TINY))
    out = tmp_path / "S"
    r = CliRunner().invoke(app, ["sweep", str(cfg), "-p", "name==1+1,plain", "--no-plots",
                                 "--out", str(out)])
    assert r.exit_code in (0, 1), r.output
    cells = raw_cells(out / "summary.csv")
    assert cells[0][3] == "swept:name"
    assert [c[3] for c in cells[1:]] == ["'=1+1", "plain"]
    assert [c[1] for c in cells[1:]] == ["name==1+1", "name=plain"]  # the run names
    assert all((out / c[2] / "traces.h5").is_file() for c in cells[1:])
    r = CliRunner().invoke(app, ["summarize", str(out), "--columns", "name,swept:name"])
    assert r.exit_code == 0 and "=1+1" in r.output and "'=1+1" not in r.output, r.output
    r = CliRunner().invoke(app, ["summarize", str(out), "--stats", "--by", "swept:name"])
    assert r.exit_code == 0, r.output
    stats = raw_cells(out / "stats.csv")
    assert stats[0][:3] == ["group", "swept:name", "metric"]
    assert {c[1] for c in stats[1:]} == {"'=1+1", "plain"}
    assert not any(c.startswith(("=", "@")) for row in stats for c in row)
