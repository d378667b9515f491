"""Property-based fuzzing of the config loader through the CLI (hypothesis, 2,000 cases).

Every generated configuration must end in exit code 0 (it happened to be valid) or 2 with
error lines ``mmctl: config error: KEY: expected ...`` naming keys of the schema (after any
``warning:`` lines of the linter), within
a time bound, and nothing in it may ever be executed.
"""


from __future__ import annotations

import ast
import copy
import os
import re
import time
from pathlib import Path

import pytest
import yaml
from conftest import PAPER_CONFIG, TINY
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from typer.testing import CliRunner

from mmctl.cli import app
from mmctl.config import read_yaml

runner = CliRunner()


MARKER = Path("/tmp/mmctl-fuzz-was-executed")


BASES = [read_yaml(PAPER_CONFIG), TINY]


TOP = {"name", "seed", "plant", "x0", "disturbance", "switching", "ism", "mpc", "simulation",
       "<file>", "<root>"}


LINE = re.compile(r"^mmctl: config error: (.+?): expected .+$")


HEAD = re.compile(r"""^('(?:[^'\\]|\\.)*'|"(?:[^"\\]|\\.)*"|[^.\[]+)""")


UNSAFE = [
    "9**9**9", "(9**64)**64", "2**1000", "t**t", "__import__('os').system('touch " + str(MARKER) + "')",
    "open('" + str(MARKER) + "', 'w')", "[x for x in ().__class__.__bases__[0].__subclasses__()]",
    "lambda: 0", "exec('1')", "eval('1')", "t.__class__", "sin(" * 80 + "t" + ")" * 80,
    "1/0", "log(0)", "sqrt(-1)", "exp(1000)", "t" * 5000, "𝑡 + 1", "ｔ", "t\u200b", "\x00",
    "1e309", "0x10", "1_000", "t if 1 else 0", "(t, t)", "{t}", "t[0]", "t;import os",
]


def _paths(node, prefix=()):
    yield prefix
    if isinstance(node, dict):
        for k, v in node.items():
            yield from _paths(v, (*prefix, k))
    elif isinstance(node, list):
        for i, v in enumerate(node):
            yield from _paths(v, (*prefix, i))


scalars = (st.none() | st.booleans() | st.integers(-(10**30), 10**30)
           | st.floats(allow_nan=True, allow_infinity=True) | st.text(max_size=12)
           | st.sampled_from(UNSAFE))


values = st.recursive(scalars, lambda ch: st.lists(ch, max_size=5)
                      | st.dictionaries(st.text(max_size=6), ch, max_size=3), max_leaves=16)


def deep(depth):
    v = 0.0
    for _ in range(depth):
        v = [v]
    return v


@st.composite
def mutated(draw):
    base = copy.deepcopy(draw(st.sampled_from(BASES)))
    kind = draw(st.sampled_from(["replace", "replace", "replace", "insert", "delete", "expr",
                                 "deep", "huge", "text"]))
    if kind == "text":
        return draw(st.text(max_size=200)), kind
    paths = [p for p in _paths(base) if p]
    path = draw(st.sampled_from(paths))
    parent = base
    for k in path[:-1]:
        parent = parent[k]
    last = path[-1]
    if kind == "replace":
        parent[last] = draw(values)
    elif kind == "insert":
        target = parent if isinstance(parent, dict) else base
        target[draw(st.text(min_size=1, max_size=8))] = draw(values)
    elif kind == "delete":
        if isinstance(parent, dict):
            del parent[last]
        else:
            parent.pop(last)
    elif kind == "expr":
        n = len(base["disturbance"]["expr"])
        base["disturbance"]["expr"] = [draw(st.sampled_from(UNSAFE)) for _ in range(n)]
    elif kind == "deep":
        parent[last] = deep(draw(st.integers(50, 1500)))
    elif kind == "huge":
        parent[last] = [draw(st.floats(-1e3, 1e3))] * draw(st.integers(1000, 20_000))
    return base, kind


@pytest.fixture(scope="module")
def workdir(tmp_path_factory):
    return tmp_path_factory.mktemp("fuzz")


EXAMPLES = int(os.environ.get("MMCTL_FUZZ_EXAMPLES", "2000"))  # CI runs the full 2,000


@pytest.fixture(scope="module")
def finished_sweep(tmp_path_factory):
    d = tmp_path_factory.mktemp("fuzz-sweep")
    cfg = d / "tiny.yaml"
    cfg.write_text(yaml.safe_dump(TINY))
    res = runner.invoke(app, ["sweep", str(cfg), "-p", "mpc.Np=2,3", "--out", str(d / "s"),
                              "--no-plots"])
    assert res.exit_code == 0, res.output
    return cfg, d / "s"


def _corrupt(data: bytes, how: str, at: int, junk: bytes) -> bytes:
    at = at % (len(data) + 1)
    if how == "truncate":
        return data[:at]
    if how == "flip" and data:
        i = at % len(data)
        return data[:i] + bytes([data[i] ^ 0xFF]) + data[i + 1:]
    if how == "insert":
        return data[:at] + junk + data[at:]
    return junk  # replace


@settings(max_examples=EXAMPLES, deadline=None, derandomize=True, database=None,
          suppress_health_check=list(HealthCheck))
@given(case=mutated())
def test_fuzzed_configs_end_in_a_clean_error(workdir, case):
    doc, kind = case
    path = workdir / "c.yaml"
    if isinstance(doc, str):
        path.write_text(doc, encoding="utf-8", errors="surrogatepass")
    else:
        try:
            dumper = getattr(yaml, "CSafeDumper", yaml.SafeDumper)
            path.write_text(yaml.dump(doc, Dumper=dumper, allow_unicode=True), encoding="utf-8")
        except (UnicodeEncodeError, RecursionError, yaml.YAMLError):
            return  # not representable as a YAML file: nothing to feed the loader
    t0 = time.perf_counter()
    res = runner.invoke(app, ["validate", str(path)])
    elapsed = time.perf_counter() - t0
    assert elapsed < 5.0, (kind, elapsed)
    assert res.exception is None or isinstance(res.exception, SystemExit), (kind, res.output)
    assert res.exit_code in (0, 2), (kind, res.output)
    assert "Traceback" not in res.output
    if res.exit_code == 2:
        # validate is a design linter: warnings (one line each) may precede the error lines;
        # a configuration that loads but cannot be designed may name several models
        lines = [ln for ln in res.output.splitlines() if ln.strip()
                 and not ln.startswith("warning: ")]
        assert lines, (kind, res.output)
        for line in lines:
            m = LINE.match(line)
            assert m, (kind, line)
            head = HEAD.match(m.group(1)).group(0)
            if head[0] in "'\"":
                head = ast.literal_eval(head)
            inserted = isinstance(doc, dict) and head in doc
            assert head in TOP or inserted, (kind, line)
    assert not MARKER.exists()


@settings(max_examples=60, deadline=None, derandomize=True, database=None,
          suppress_health_check=list(HealthCheck))
@given(path_index=st.integers(0, 10_000), digits=st.integers(4290, 6000), sign=st.booleans())
def test_integers_beyond_pythons_digit_limit_anywhere_are_config_errors(workdir, path_index,
                                                                         digits, sign):
    """An integer of ``digits`` digits (Python refuses to convert more than 4300) at any key."""
    base = copy.deepcopy(BASES[path_index % 2])
    paths = [p for p in _paths(base) if p]
    path = paths[path_index % len(paths)]
    parent = base
    for k in path[:-1]:
        parent = parent[k]
    marker = "HUGEINTEGERMARKER"
    parent[path[-1]] = marker
    text = yaml.safe_dump(base)
    assert text.count(marker) == 1
    text = text.replace(marker, ("-" if sign else "") + "7" * digits)
    p = workdir / "huge.yaml"
    p.write_text(text)
    res = runner.invoke(app, ["validate", str(p)])
    assert res.exit_code in (0, 2) and "Traceback" not in res.output, res.output
    if digits > 4300:
        assert res.exit_code == 2, res.output
        assert all(LINE.match(ln) for ln in res.output.splitlines()
                   if ln.strip() and not ln.startswith("warning: ")), res.output


@settings(max_examples=40, deadline=None, derandomize=True, database=None,
          suppress_health_check=list(HealthCheck))
@given(which=st.sampled_from(["sweep.yaml", "summary.csv", "run/summary.json"]),
       how=st.sampled_from(["truncate", "flip", "insert", "replace"]),
       at=st.integers(0, 4000),
       junk=st.sampled_from([b"- 1\n", b"[1, 2]", b"\xff\xfe\x00", b"a: [", b"{", b",,,\n",
                             b"status: ok\n", b'{"status": "ok"}', b"\n\n", b"9" * 5000])
       | st.binary(max_size=40))
def test_corrupt_sweep_files_end_in_a_clean_line(finished_sweep, tmp_path_factory, which, how,
                                                 at, junk):
    """``summarize`` and ``sweep --resume`` on a sweep folder with one file damaged at random:
    exit 0 or 2 with one line, never a traceback; a resume that runs leaves every run ok."""
    import shutil

    cfg, done = finished_sweep
    out = tmp_path_factory.mktemp("case") / "s"
    shutil.copytree(done, out)
    if which == "run/summary.json":
        target = next(p for p in sorted(out.iterdir()) if (p / "summary.json").is_file()) / "summary.json"
    else:
        target = out / which
    target.write_bytes(_corrupt(target.read_bytes(), how, at, junk))
    for args in (["summarize", str(out)],
                 ["sweep", str(cfg), "-p", "mpc.Np=2,3", "--out", str(out), "--resume",
                  "--no-plots"]):
        res = runner.invoke(app, args)
        assert res.exception is None or isinstance(res.exception, SystemExit), (args, res.output)
        assert res.exit_code in (0, 2), (args, res.output)
        assert "Traceback" not in res.output
        if res.exit_code == 2:
            errors = [ln for ln in res.output.splitlines() if ln.startswith("mmctl: ")]
            assert len(errors) == 1, (args, res.output)
        elif args[0] == "sweep":
            import csv

            with open(out / "summary.csv", newline="") as fh:
                assert [r["status"] for r in csv.DictReader(fh)] == ["ok", "ok"], res.output
