"""Resource bounds (issue 20, item 11): a seeds ensemble validated once per grid point, a
summarize that streams its table, a design-size budget checked before anything is built
(run, validate, mmctl.simulate), a trace that must fit in memory for mmctl.simulate, and a
cap on --workers. No wall time is asserted: the scaling is tested by counts and budgets
(docs/performance.md has the measurements)."""

from __future__ import annotations

import copy
import csv
import io
import json
import tracemalloc
from pathlib import Path

import pytest
from conftest import TINY
from typer.testing import CliRunner

from mmctl.cli import app
from mmctl.config import read_yaml, set_path, validate
from mmctl.study import spec as spec_mod
from mmctl.study.grammar import add_seeds, format_value, parse_seeds

runner = CliRunner()
ROOT = Path(__file__).resolve().parents[2]
UNCERTAIN = ROOT / "configs" / "four_tank_uncertain.yaml"


def _count_validations(monkeypatch) -> list[int]:
    calls = [0]
    real = spec_mod.validate

    def counting(raw):
        calls[0] += 1
        return real(raw)

    monkeypatch.setattr(spec_mod, "validate", counting)
    return calls


# ------------------------------------------------------------------------- 11 (a) seeds
def test_a_seeds_ensemble_is_validated_once_per_grid_point(monkeypatch):
    base = read_yaml(UNCERTAIN)
    calls = _count_validations(monkeypatch)
    spec = spec_mod.build_sweep(base, add_seeds({"mpc.Np": [4, 6]}, parse_seeds("500")), None)
    assert len(spec.runs) == 1000
    assert calls[0] == 2  # one per value of mpc.Np, not one per run


def test_a_seeds_ensemble_ids_and_errors_equal_those_of_full_validation():
    """Every run's id is the hash of its own validated config (the ids of sweeps written
    before stay valid for --resume), on a config with all three random elements; a grid
    point that does not validate gives every one of its seeds its error."""
    base = read_yaml(UNCERTAIN)
    grid = add_seeds({"mpc.Np": [4, 0]}, parse_seeds("7:12"))
    spec = spec_mod.build_sweep(base, grid, {"samples": 2, "seed": 3,
                                             "params": {"ism.gain": {"uniform": [3.6, 5.0]}}})
    assert len(spec.runs) == 20
    for r in spec.runs:
        raw = copy.deepcopy(base)
        for k, v in r.overrides.items():
            set_path(raw, k, v)
        if r.overrides["mpc.Np"] == 0:
            assert r.error and "mpc.Np" in r.error
            assert r.run_id == spec_mod.config_hash(raw)
        else:
            assert r.error is None
            assert r.run_id == spec_mod.config_hash(validate(raw).raw)
    assert len({r.run_id for r in spec.runs}) == 20


def test_a_seeds_that_are_not_plain_seeds_are_validated_each():
    base = read_yaml(UNCERTAIN)
    spec = spec_mod.build_sweep(base, {"seed": [1, -1, True, "x", 2**64]}, None)
    assert [r.error is None for r in spec.runs] == [True, False, False, False, False]
    assert all("seed" in r.error for r in spec.runs[1:])


def test_a_format_value_of_an_int_is_what_yaml_writes():
    for v in (0, 7, -3, 2**64 - 1, 10**30):
        assert format_value(v) == str(v)
    assert format_value(True) == "true" and format_value(1.0) == "1.0"


def test_a_dry_run_of_many_seeds_validates_once(monkeypatch):
    calls = _count_validations(monkeypatch)
    res = runner.invoke(app, ["sweep", str(UNCERTAIN), "--seeds", "2000", "--dry-run"])
    assert res.exit_code == 0, res.output
    lines = res.output.splitlines()
    assert lines[-1].startswith("2000 runs, fingerprint") and len(lines) == 2001
    assert calls[0] == 1
    assert json.dumps(lines[1].split()[2]) == '"seed=1"'


# --------------------------------------------------------------------- 11 (b) summarize
def _summary_csv(folder: Path, rows: int, pad: int = 0, summary: dict | None = None) -> Path:
    """A summary.csv of ``rows`` runs (a wide ``warnings`` column of ``pad`` characters that
    the compact table does not print) and, with ``summary`` (a real run's summary.json), the
    run folders that back it (summarize checks the disk: a row without its folder is stale)."""
    folder.mkdir(parents=True, exist_ok=True)
    with open(folder / "summary.csv", "w", newline="", encoding="utf-8") as fh:
        w = csv.writer(fh)
        w.writerow(["run_id", "name", "dir", "seed", "status", "ise", "max_abs_s", "warnings"])
        for i in range(rows):
            status = "ok" if i % 3 else "degraded"
            w.writerow([f"{i:012x}", f"seed={i}", f"{i:05d}-seed={i}", i,
                        status, 1.0 / (i + 1), i * 1e-9, "w" * pad])
            if summary is not None:
                run = folder / f"{i:05d}-seed={i}"
                run.mkdir()
                (run / "summary.json").write_text(json.dumps({**summary, "status": status}))
                (run / "traces.h5").write_bytes(b"")
    return folder


@pytest.fixture(scope="module")
def real_summary(tmp_path_factory) -> dict:
    """The summary.json of a real run (TINY), the template of the synthetic run folders."""
    from mmctl.runs.pipeline import run as write_run

    out = tmp_path_factory.mktemp("real") / "r"
    write_run(validate(copy.deepcopy(TINY)), out, plots=False)
    return json.loads((out / "summary.json").read_text())


def test_b_summarize_prints_the_table_rich_draws():
    """The streamed table is the one rich.table.Table drew (the same box, widths, folding)."""
    from rich.console import Console
    from rich.table import Table

    from mmctl.study.run_table import column_widths, table_lines

    cols = ["name", "status", "why"]
    rows = [["a", "ok", ""], ["b" * 25 + " " + "c" * 5, "degraded", "not_regulated"],
            ["x" * 130, "ok", "y"]]
    for width in (None, 40):
        t = Table(show_lines=False)
        for c in cols:
            t.add_column(c, overflow="fold")
        for r in rows:
            t.add_row(*r)
        need = sum(min(max(len(c), *(len(r[i]) for r in rows)), 120) + 3
                   for i, c in enumerate(cols)) + 1
        console = Console(width=width or max(80, need), record=True, file=io.StringIO())
        console.print(t)
        ours = list(table_lines(cols, rows, column_widths(cols, rows, width)))
        assert ours == console.export_text().splitlines(), width


def test_b_the_table_is_drawn_row_by_row():
    from mmctl.study.run_table import table_lines

    def rows():
        yield ["a", "ok"]
        raise RuntimeError("the second row is not needed for the first lines")

    lines = table_lines(["name", "status"], rows(), [4, 6])
    assert [next(lines) for _ in range(4)][-1] == "│ a    │ ok     │"


def test_b_summarize_keeps_only_the_printed_columns(tmp_path, real_summary):
    """10 MB more of a column the table does not print leave summarize's Python memory as it
    was (it kept every cell of every row, then rich's rendering of the whole table)."""
    def peak(folder: Path) -> int:
        tracemalloc.start()
        try:
            res = runner.invoke(app, ["summarize", str(folder), "--sort", "ise"])
            return tracemalloc.get_traced_memory()[1]
        finally:
            tracemalloc.stop()
            assert res.exit_code == 0, res.output
            lines = res.output.splitlines()
            assert len(lines) == 2000 + 4 and lines[3].split("│")[1].strip() == "seed=1999"

    narrow = _summary_csv(tmp_path / "n", 2000, summary=real_summary)
    wide = _summary_csv(tmp_path / "w", 2000, pad=5000, summary=real_summary)
    assert (wide / "summary.csv").stat().st_size > 10_000_000
    peak(narrow)  # the modules summarize imports are not counted below
    base = peak(narrow)
    assert peak(wide) < 1.2 * base + 200_000, (base, peak(wide))


def test_b_summarize_checks_columns_and_sort_as_before(tmp_path, real_summary):
    folder = _summary_csv(tmp_path / "s", 3, summary=real_summary)
    for args, named in ((["--sort", "nope"], "--sort"), (["--columns", "nope"], "--columns")):
        res = runner.invoke(app, ["summarize", str(folder), *args])
        assert res.exit_code == 2 and named in res.output and len(res.output.splitlines()) == 1
    res = runner.invoke(app, ["summarize", str(folder), "--columns", "name", "--sort", "ise"])
    assert res.exit_code == 0 and [ln.split("│")[1].strip() for ln in
                                   res.output.splitlines()[3:6]] == ["seed=2", "seed=1", "seed=0"]
    assert "ise" not in res.output  # sorted by, not printed


# ------------------------------------------------------------- 11 (c) the design budget
def _big(tmp_path: Path, n: int = 50, N: int = 4, Np: int = 100) -> Path:
    """n = m states and inputs, N models, horizon Np (the red team's n = m = 50, N = 4,
    Np = 100 by default: exactly at MAX_PREDICTION_ROWS)."""
    eye = [[float(i == j) for j in range(n)] for i in range(n)]
    A = [[[-1.0 if i == j else 0.01 * ((i + j + a) % 3) for j in range(n)] for i in range(n)]
         for a in range(N)]
    raw = {"name": "big", "plant": {"kind": "linear", "A": A, "B": eye}, "x0": [0.1] * n,
           "ism": {"enabled": True, "gain": 3.0, "offset": 0.3, "beta_max": 0.5},
           "mpc": {"Np": Np, "Ts": 0.1, "Q": 1.0, "R": 0.1,
                   "x_bounds": {"lower": -1, "upper": 1}, "u_bounds": {"lower": -3, "upper": 3}},
           "simulation": {"duration": 0.2, "step": 0.01, "record_every": 1}}
    path = tmp_path / "big.yaml"
    path.write_text(json.dumps(raw), encoding="utf-8")
    return path


def _no_design(monkeypatch):
    """Make building the controller fail loudly: a refused config must never reach it."""
    import mmctl.core.controller as controller

    def boom(*args, **kwargs):
        raise AssertionError("the design was built")

    monkeypatch.setattr(controller, "condense", boom)


@pytest.mark.parametrize("command", [["validate"], ["info"], ["run", "--no-plots"]])
def test_c_a_design_beyond_the_budget_is_refused_before_it_is_built(tmp_path, monkeypatch,
                                                                      command):
    path = _big(tmp_path)
    _no_design(monkeypatch)
    args = [*command, str(path)] + (["--out", str(tmp_path / "r")] if "run" in command else [])
    res = runner.invoke(app, args)
    assert res.exit_code == 2, res.output
    line = res.output.strip()
    assert len(line.splitlines()) == 1 and "mpc.Np" in line and "MAX_DESIGN_BYTES" in line
    assert "12.8 GB" in line and "n = 50, m = 50, N = 4" in line, line
    assert not (tmp_path / "r").exists()


def test_c_the_budget_follows_the_estimate(tmp_path, monkeypatch):
    """Within the budget a design is built; a budget just below its estimate refuses it."""
    from mmctl.config import budget, design_estimate, load

    path = _big(tmp_path, n=6, N=2, Np=5)
    est = design_estimate(load(path))
    assert 0 < est.bytes < budget.MAX_DESIGN_BYTES and 0 < est.flops < budget.MAX_DESIGN_FLOPS
    for name, value in (("MAX_DESIGN_BYTES", est.bytes), ("MAX_DESIGN_FLOPS", est.flops)):
        monkeypatch.setattr(budget, name, value)
        assert runner.invoke(app, ["validate", str(path)]).exit_code == 0
        monkeypatch.setattr(budget, name, value - 1)
        res = runner.invoke(app, ["validate", str(path)])
        assert res.exit_code == 2 and "mpc.Np" in res.output, res.output
        monkeypatch.undo()


def test_c_the_memory_estimate_bounds_the_design():
    """The estimate is an upper bound of what the design holds (H, Gam, Phi of every model,
    as numpy arrays) and not far above it: design_estimate is measured at 8 times those."""
    import numpy as np

    from mmctl.config import design_estimate, load
    from mmctl.runs.pipeline import design

    cfg = load(ROOT / "configs" / "four_tank.yaml")
    ex = design(cfg)
    d = ex.controller.design if hasattr(ex.controller, "design") else None
    held = sum(a.nbytes for c in getattr(d, "condensed", []) for a in (c.H, c.Gam, c.Phi)
               if isinstance(a, np.ndarray))
    est = design_estimate(cfg)
    assert held and held <= est.bytes <= 16 * held, (held, est)


def test_c_a_sweep_marks_runs_beyond_the_budget_invalid(tmp_path, monkeypatch):
    from mmctl.config import read_yaml

    _no_design(monkeypatch)
    base = read_yaml(_big(tmp_path, n=50, N=4, Np=5))
    spec = spec_mod.build_sweep(base, {"mpc.Np": [5, 100]}, None)
    assert spec.runs[0].error is None
    assert "MAX_DESIGN_BYTES" in spec.runs[1].error


# -------------------------------------------------------- 11 (d) mmctl.simulate's guard
def test_d_simulate_refuses_a_trace_beyond_memory(monkeypatch):
    import mmctl
    from mmctl.config import TRACE_KEYS
    from mmctl.errors import ConfigError
    from mmctl.runs import directory

    paper = ROOT / "configs" / "four_tank.yaml"
    # (no test allocates what it guards against: a regression would not exhaust the machine)
    cfg = mmctl.load_config(paper, {"simulation.duration": 15.0})
    monkeypatch.setattr(directory, "MAX_TRACE_BYTES", cfg.trace_bytes() - 1)
    with pytest.raises(ConfigError) as exc:
        mmctl.simulate(cfg)
    assert TRACE_KEYS in str(exc.value) and "cap" in str(exc.value)
    monkeypatch.undo()
    cfg = mmctl.load_config(paper, {"simulation.duration": 15.0})
    monkeypatch.setattr(directory, "available_memory", lambda: cfg.trace_bytes() - 1)
    with pytest.raises(ConfigError) as exc:
        mmctl.simulate(cfg)
    assert "available memory" in str(exc.value) and len(str(exc.value).splitlines()) == 1
    monkeypatch.setattr(directory, "available_memory", lambda: cfg.trace_bytes())
    assert mmctl.simulate(cfg).status in ("ok", "degraded")


def test_d_force_simulates_anyway(monkeypatch):
    import mmctl
    from mmctl.runs import directory

    cfg = mmctl.load_config(ROOT / "configs" / "four_tank.yaml", {"simulation.duration": 15.0})
    monkeypatch.setattr(directory, "available_memory", lambda: 1)
    assert mmctl.simulate(cfg, force=True).status in ("ok", "degraded")


# ---------------------------------------------------------------- 11 (e) --workers cap
def test_e_workers_beyond_the_cap_are_refused_before_anything_runs(tmp_path):
    from mmctl.study.executors import WORKERS_PER_CPU, usable_cpus

    cap = WORKERS_PER_CPU * usable_cpus()
    paper = str(ROOT / "configs" / "four_tank.yaml")
    short = ["--set", "simulation.duration=15"]
    for args in (["sweep", paper, "-p", "mpc.Np=2,3", "--no-plots", *short],
                 ["compare", paper, "-c", "minmax,nominal", *short]):
        out = tmp_path / args[0]
        res = runner.invoke(app, [*args, "--workers", str(cap + 1), "--out", str(out)])
        assert res.exit_code == 2, res.output
        line = res.output.strip()
        assert len(line.splitlines()) == 1 and "--workers" in line and f"at most {cap}" in line
        assert f"got {cap + 1}" in line and not out.exists()
    res = runner.invoke(app, ["sweep", paper, "-p", "mpc.Np=2,3", "--workers", str(cap),
                              "--dry-run"])
    assert res.exit_code == 0, res.output


@pytest.mark.parametrize("workers", [0, -1, 1.5, True, "cap + 1"])
def test_e_the_api_checks_workers_too(tmp_path, workers):
    import mmctl
    from mmctl.errors import ConfigError
    from mmctl.study.executors import WORKERS_PER_CPU, usable_cpus

    if workers == "cap + 1":
        workers = WORKERS_PER_CPU * usable_cpus() + 1
    paper = mmctl.load_config(ROOT / "configs" / "four_tank.yaml", {"simulation.duration": 15.0})
    for call in (lambda: mmctl.sweep(paper, {"mpc.Np": [2, 3]}, tmp_path / "s", workers=workers),
                 lambda: mmctl.compare(paper, ["minmax", "nominal"], tmp_path / "c",
                                       workers=workers)):
        with pytest.raises(ConfigError) as exc:
            call()
        assert str(exc.value).startswith("workers:")
    assert not (tmp_path / "s").exists() and not (tmp_path / "c").exists()
