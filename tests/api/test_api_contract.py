"""Issue 20 item 12: the Python API's error contract. Every public function of mmctl
(docs/api.md) raises an :class:`mmctl.MmctlError` subclass, with one line, for a bad argument
(a wrong type or value), before any work: never a RecursionError, TypeError, KeyError or
FileNotFoundError from deep inside, never a silent run of nothing (workers=0) or elsewhere
(executor="bogus"), never a stray file.
"""

from __future__ import annotations

import copy
import random
import shutil
from pathlib import Path

import pytest
from conftest import TINY

import mmctl
from mmctl import api


def deep(levels: int) -> dict:
    """A mapping nested ``levels`` deep (built without recursion)."""
    root: dict = {}
    cur = root
    for _ in range(levels):
        cur["a"] = {}
        cur = cur["a"]
    return root


def one_line_mmctl_error(fn, *args, **kwargs) -> mmctl.MmctlError:
    """Call; it must raise an MmctlError whose message is one non-empty line."""
    with pytest.raises(mmctl.MmctlError) as info:
        fn(*args, **kwargs)
    text = str(info.value)
    assert text and "\n" not in text, repr(text)
    return info.value


# ------------------------------------------------------------------ the examples
def test_load_config_with_a_10k_deep_value_is_a_config_error_not_recursion():
    err = one_line_mmctl_error(api.load_config, {**copy.deepcopy(TINY), "extra": deep(10_000)})
    assert "nesting" in str(err)
    err = one_line_mmctl_error(api.load_config, TINY, {"mpc.Np": deep(10_000)})
    assert "overrides" in str(err)


@pytest.mark.parametrize(("params", "key"), [
    ({"mpc.Np": 4}, "params.mpc.Np"),             # a value that is not a list: was TypeError
    ({"mpc.Np": []}, "params.mpc.Np"),            # an empty list: was FileNotFoundError
    ("mpc.Np=4", "params"),
    ({3: [1]}, "params"),
])
def test_sweep_params_of_a_wrong_shape_are_refused_and_write_nothing(tmp_path, params, key):
    out = tmp_path / "s"
    err = one_line_mmctl_error(api.sweep, TINY, params, out)
    assert str(err).startswith(key + ":")
    assert not out.exists()  # no stray sweep.yaml


@pytest.mark.parametrize(("kwargs", "key"), [
    ({"workers": 0}, "workers"), ({"workers": -1}, "workers"), ({"workers": True}, "workers"),
    ({"workers": 1.5}, "workers"), ({"executor": "bogus"}, "executor"),
    ({"scheduler": "tcp://x:1"}, "scheduler"),  # with the local executor
    ({"random": {"samples": "x"}}, "random.samples"),  # was KeyError
    ({"random": {"samples": 2, "seed": 0, "params": {"mpc.Np": {"randint": [1, 2**70]}}}},
     "random.params.mpc.Np.randint"),
    ({"seeds": 0}, "seeds"), ({"resume": "yes"}, "resume"), ({"plots": 1}, "plots"),
])
def test_sweep_refuses_bad_keyword_arguments_before_running_anything(tmp_path, kwargs, key):
    out = tmp_path / "s"
    err = one_line_mmctl_error(api.sweep, TINY, {"mpc.Np": [2]}, out, **kwargs)
    assert str(err).startswith(key + ":"), err
    assert not out.exists()


def test_stats_by_of_a_wrong_type_is_a_config_error(tmp_path):
    err = one_line_mmctl_error(api.stats, tmp_path, by=123)
    assert str(err).startswith("by:")


# ------------------------------------------------------------------ a seeded fuzz
def _wrong_sources(tmp: Path) -> list:
    (tmp / "not_yaml.yaml").write_text("name: [unclosed\n", encoding="utf-8")
    return [123, 1.5, None, True, [], [TINY], b"name: x", object(), {1: 2}, {"name": deep(200)},
            "", "{name: [", str(tmp / "missing.yaml"), str(tmp / "not_yaml.yaml"), tmp,
            {**TINY, "mpc": "four"}, {**TINY, "no_such_section": 1}]


WRONG_OVERRIDES = [5, 1.5, True, object(), [1, 2], ["no equals sign"], {"no.such.key": 1},
                   {"mpc.Np": object()}, {"mpc.Np": "four"}, {"": 1}, {"mpc.Np": deep(100)}]
WRONG_PATHS = [5, 1.5, True, b"bytes", "", "a\0b", [], object()]  # (None: run's default out)
WRONG_FLAGS = ["yes", 1, 0, None, 1.5, [], object()]
WRONG_WORKERS = [0, -1, 1.5, "2", True, None, [], object()]
WRONG_PARAMS = [4, "mpc.Np=4", ["mpc.Np"], {"mpc.Np": 4}, {"mpc.Np": []}, {1: [2]},
                {"mpc.Np": {}}, {"": [1]}, {"mpc.Np": "4,6"}, {"mpc.Np": None}, object(),
                {"mpc.Np": deep(100)}]
WRONG_RANDOM = ["x", 3, [], {"samples": "x"}, {"samples": 3}, {"samples": 0, "params": {}},
                {"samples": 2, "params": {"mpc.Np": {"normal": [0, 1]}}},
                {"samples": 2, "params": {"mpc.Np": {"randint": [5, 1]}}},
                {"samples": 2, "params": {"mpc.Np": {"randint": [1, 10**30]}}},
                {"samples": 2, "params": {"mpc.Np": {"randint": [-(2**64), 1]}}},
                {"samples": 2, "params": {"mpc.Np": {"uniform": [-1e308, 1e308]}}},
                {"samples": 2, "params": {"mpc.Np": {"choice": []}}},
                {"samples": 2, "seed": -1, "params": {"mpc.Np": {"choice": [2]}}},
                {"samples": 2, "params": {"mpc.Np": {"choice": [2]}}, "extra": 1}]
WRONG_SEEDS = [0, -1, 1.5, "a:b", "10:5", [1, 2], True, range(5, 2), range(0, 10, 2),
               10**9, object(), ""]
WRONG_BY = [123, 1.5, [1], {"a": 1}, object(), ["seed", 3], "no_such_key"]
WRONG_POINTS = [0, 1, -5, 1.5, "10", None, True, 10**9]
WRONG_CONTROLLERS = ["bogus", [], [1], None, 5, ["nominal", 3], object(), ["no_such_kind"]]


@pytest.fixture(scope="module")
def sweep_dir(tmp_path_factory) -> Path:
    """A real one-run sweep folder of the tiny config (summary.csv, a trace)."""
    out = tmp_path_factory.mktemp("contract") / "sw"
    api.sweep(TINY, {"mpc.Np": [2]}, out)
    assert (out / "summary.csv").is_file()
    return out


def _cases(tmp: Path, sweep_dir: Path) -> list[tuple[str, object, tuple, dict]]:
    """(what, function, args, kwargs): each call has exactly one wrong argument; the others
    are valid (so a wrong value that were accepted would run or return, and fail the test)."""
    sources = _wrong_sources(tmp)
    empty = tmp / "empty"
    empty.mkdir(exist_ok=True)
    out = tmp / "out"
    P = {"mpc.Np": [2]}
    cases = []
    for v in sources:
        cases += [("load_config source", api.load_config, (v,), {}),
                  ("simulate config", api.simulate, (v,), {}),
                  ("run config", api.run, (v,), {"out": out, "plots": False}),
                  ("sweep config", api.sweep, (v, P, out), {}),
                  ("compare config", api.compare, (v, ["nominal"], out), {})]
    for v in WRONG_OVERRIDES:
        cases.append(("load_config overrides", api.load_config, (TINY, v), {}))
    for v in WRONG_PATHS:
        cases += [("run out", api.run, (TINY,), {"out": v, "plots": False}),
                  ("open_trace path", api.open_trace, (v,), {}),
                  ("sweep out", api.sweep, (TINY, P, v), {}),
                  ("stats sweep_dir", api.stats, (v,), {}),
                  ("ensemble_bands sweep_dir", api.ensemble_bands, (v,), {}),
                  ("sweep_rows sweep_dir", api.sweep_rows, (v,), {}),
                  ("compare out", api.compare, (TINY, ["nominal"], v), {}),
                  ("stats out", api.stats, ([sweep_dir, sweep_dir],), {"out": v})]
    for what, fn in (("open_trace", api.open_trace), ("stats", api.stats),
                     ("ensemble_bands", api.ensemble_bands), ("sweep_rows", api.sweep_rows)):
        cases.append((f"{what} None", fn, (None,), {}))
    cases.append(("sweep out None", api.sweep, (TINY, P, None), {}))
    for v in [str(tmp / "missing"), empty, [empty], [sweep_dir, empty]]:
        cases += [("stats folder", api.stats, (v,), {}),
                  ("ensemble_bands folder", api.ensemble_bands, (v,), {}),
                  ("open_trace folder", api.open_trace, (v,), {})]
    for v in WRONG_FLAGS:
        cases += [("run plots", api.run, (TINY,), {"out": out, "plots": v}),
                  ("run overwrite", api.run, (TINY,), {"out": out, "plots": False, "overwrite": v}),
                  ("run force", api.run, (TINY,), {"out": out, "plots": False, "force": v}),
                  ("open_trace lazy", api.open_trace, (sweep_dir / "0000-mpc.Np=2",), {"lazy": v}),
                  ("sweep resume", api.sweep, (TINY, P, out), {"resume": v}),
                  ("sweep plots", api.sweep, (TINY, P, out), {"plots": v}),
                  ("stats write", api.stats, (sweep_dir,), {"write": v}),
                  ("compare resume", api.compare, (TINY, ["nominal"], out), {"resume": v})]
    for v in WRONG_WORKERS:
        cases += [("sweep workers", api.sweep, (TINY, P, out), {"workers": v}),
                  ("compare workers", api.compare, (TINY, ["nominal"], out), {"workers": v})]
    for v in ["bogus", 1, None, [], "LOCAL"]:
        cases.append(("sweep executor", api.sweep, (TINY, P, out), {"executor": v}))
    for v in [5, [], "tcp://127.0.0.1:1"]:
        cases.append(("sweep scheduler", api.sweep, (TINY, P, out), {"scheduler": v}))
    for v in WRONG_PARAMS:
        cases.append(("sweep params", api.sweep, (TINY, v, out), {}))
    cases.append(("sweep nothing swept", api.sweep, (TINY, None, out), {}))
    for v in WRONG_RANDOM:
        cases.append(("sweep random", api.sweep, (TINY, None, out), {"random": v}))
    for v in WRONG_SEEDS:
        cases.append(("sweep seeds", api.sweep, (TINY, P, out), {"seeds": v}))
    for v in WRONG_BY:
        cases += [("stats by", api.stats, (sweep_dir,), {"by": v, "write": False}),
                  ("ensemble_bands by", api.ensemble_bands, (sweep_dir,), {"by": v}),
                  ("sweep_rows by", api.sweep_rows, ([sweep_dir, sweep_dir],), {"by": v})]
    for v in WRONG_POINTS:
        cases.append(("ensemble_bands points", api.ensemble_bands, (sweep_dir,), {"points": v}))
    for v in WRONG_CONTROLLERS:
        cases.append(("compare controllers", api.compare, (TINY, v, out), {}))
    cases.append(("open_trace key", api.open_trace, (sweep_dir / "0000-mpc.Np=2",), {"key": 5}))
    return cases


def test_fuzz_only_mmctl_errors_escape_the_public_api(tmp_path, sweep_dir):
    """A seeded fuzz: every case (one wrong argument), then random pairs of two wrong
    arguments of one function, in a seeded order: each raises an MmctlError of one line
    (sweep_rows, which only reads, may instead return rows for a valid ``by`` of type str),
    and no call leaves the output folder behind."""
    cases = _cases(tmp_path, sweep_dir)
    rng = random.Random(20)
    rng.shuffle(cases)
    pairs = []
    for _ in range(60):  # two wrong arguments at once: the first check still answers
        (w1, f1, a1, k1), (_, f2, _, k2) = rng.sample(cases, 2)
        if f1 is f2 and set(k2) - set(k1):
            pairs.append((f"{w1} + {sorted(k2)}", f1, a1, {**k1, **k2}))
    out = tmp_path / "out"
    escaped = []
    for what, fn, args, kwargs in cases + pairs:
        try:
            fn(*args, **kwargs)
        except mmctl.MmctlError as exc:
            text = str(exc)
            if not text or "\n" in text:
                escaped.append(f"{what}: a message that is not one line: {text!r}")
        except BaseException as exc:
            escaped.append(f"{what} {_show(args, kwargs)}: {type(exc).__name__}: {exc}"[:300])
        else:
            escaped.append(f"{what} {_show(args, kwargs)}: accepted (no error)")
        if out.exists():
            escaped.append(f"{what} {_show(args, kwargs)}: left {out} behind")
            shutil.rmtree(out)
    assert not escaped, "\n".join(escaped[:20]) + f"\n({len(escaped)} in all)"
    assert len(cases) > 250  # the fuzz covers every public function's every argument


def _show(args: tuple, kwargs: dict) -> str:
    return repr((args[1:] if args and args[0] is TINY else args, kwargs))[:150]
