"""Start-up stays light: --help imports no scipy, matplotlib, h5py or JIT; validate designs the
controller as run does but imports no matplotlib, h5py or JIT."""

from __future__ import annotations

import json
import subprocess
import sys

import pytest
from conftest import PAPER_CONFIG

HEAVY = ("scipy", "matplotlib", "h5py", "numba", "llvmlite", "piqp", "dask")


PROBE = """
import json, sys
from mmctl.cli import app
try:
    app(sys.argv[1:])
except SystemExit as e:
    code = e.code
heavy = sorted({m.split('.')[0] for m in sys.modules} & set(json.loads(sys.stdin.read())))
print(json.dumps({"code": code, "heavy": heavy}))
"""


DESIGN = ("scipy", "piqp")  # validate's design check: the same design code path as run


@pytest.mark.parametrize("args", [["--help"], ["validate", str(PAPER_CONFIG)], ["run", "--help"],
                                  ["sweep", "--help"]])
def test_light_commands_import_no_heavy_module(args):
    res = subprocess.run([sys.executable, "-c", PROBE, *args], input=json.dumps(HEAVY),
                         capture_output=True, text=True, check=True)
    report = json.loads(res.stdout.strip().splitlines()[-1])
    assert report["code"] in (0, None)
    allowed = DESIGN if args[0] == "validate" else ()
    assert set(report["heavy"]) <= set(allowed), report["heavy"]
