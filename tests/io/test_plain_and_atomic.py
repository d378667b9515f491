"""mmctl._io: to-plain conversion (numpy to YAML / JSON), strict JSON, the atomic writers (a failed
write keeps the old file and leaves no temporary)."""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np
import pytest
import yaml

from mmctl._io import strict, to_plain, write_json, write_text
from mmctl.config import to_yaml


def test_to_plain_converts_numpy_values_and_keeps_the_rest():
    v = {1: (np.float32(0.5), np.int64(3), np.bool_(True)), "a": np.arange(4).reshape(2, 2),
         "s": np.str_("x"), "nan": float("nan"), "p": Path("p")}
    out = to_plain(v)
    assert out["1"] == [0.5, 3, True] and [type(x) for x in out["1"]] == [float, int, bool]
    assert out["a"] == [[0, 1], [2, 3]] and type(out["a"][0][0]) is int
    assert type(out["s"]) is str and math.isnan(out["nan"]) and out["p"] == Path("p")


def test_strict_writes_non_finite_numbers_as_none_and_refuses_other_types():
    assert strict({"a": [np.inf, -np.inf, np.nan, 1.5]}) == {"a": [None, None, None, 1.5]}
    with pytest.raises(TypeError, match="not a summary value: PosixPath"):
        strict({"p": Path("p")})


def test_to_yaml_writes_numpy_booleans():
    text = to_yaml({"ism": {"enabled": np.bool_(False)}, "x0": np.array([0.5, 1.0])})
    assert yaml.safe_load(text) == {"ism": {"enabled": False}, "x0": [0.5, 1.0]}


def test_write_json_is_strict_and_atomic(tmp_path):
    p = tmp_path / "summary.json"
    write_json(p, {"x": np.float64(np.nan), "n": np.int32(2)}, sync=True)
    assert json.loads(p.read_text()) == {"x": None, "n": 2}
    with pytest.raises(TypeError):
        write_json(p, {"bad": object()})
    assert json.loads(p.read_text()) == {"x": None, "n": 2}  # the previous file stays
    assert sorted(q.name for q in tmp_path.iterdir()) == ["summary.json"]


def test_write_text_leaves_no_temporary_when_it_fails(tmp_path):
    target = tmp_path / "t.txt"
    write_text(target, "one\n")
    with pytest.raises(UnicodeEncodeError):  # fails while writing the temporary
        write_text(target, "two \ud800\n")
    assert target.read_text() == "one\n"
    assert [q.name for q in tmp_path.iterdir()] == ["t.txt"]


def test_atomic_write_that_fails_keeps_the_old_file_and_leaves_no_temporary(tmp_path):
    """sweep.yaml, summary.csv and compare.md are written to NAME.tmp and renamed: a rename that
    fails (here onto a folder) raises and leaves neither a temporary file nor a changed target."""
    from mmctl._io import write_text
    from mmctl.study.table import write_csv

    target = tmp_path / "summary.csv"
    target.mkdir()
    with pytest.raises(OSError):
        write_text(target, "a,b\n")
    with pytest.raises(OSError):
        write_csv(target, [{"a": 1, "b": 2}])
    assert sorted(p.name for p in tmp_path.iterdir()) == ["summary.csv"] and target.is_dir()
    good = tmp_path / "t.csv"
    write_csv(good, [{"a": 1.5, "b": float("nan")}, {"a": None, "b": "x,y"}])
    assert good.read_bytes() == b'a,b\r\n1.5,\r\n,"x,y"\r\n'
    assert sorted(p.name for p in tmp_path.iterdir()) == ["summary.csv", "t.csv"]
