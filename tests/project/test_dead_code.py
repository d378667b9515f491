"""No dead code: vulture, at the confidence of ``[tool.vulture]`` in pyproject.toml (80: unused
imports, variables and arguments, unreachable code), reports nothing in mmctl/ but the false
positives vulture_whitelist.py names (docs/architecture.md, "Dead code")."""


from __future__ import annotations

import importlib.util
import subprocess
import sys

from conftest import ROOT


def _vulture(*paths: str) -> subprocess.CompletedProcess:
    assert importlib.util.find_spec("vulture") is not None, \
        "vulture is not installed: pip install -e '.[test]'"
    # in the repository root, so that vulture reads [tool.vulture] of pyproject.toml
    return subprocess.run([sys.executable, "-m", "vulture", *paths], cwd=ROOT,
                          capture_output=True, text=True)


def test_vulture_finds_no_dead_code_in_mmctl():
    res = _vulture()
    assert res.returncode == 0 and not res.stdout.strip(), (
        "dead code (delete it, or add a false positive to vulture_whitelist.py with why):\n"
        + res.stdout + res.stderr)


def test_the_gate_reports_dead_code_at_its_confidence(tmp_path):
    planted = tmp_path / "planted.py"
    planted.write_text("import os\n\n\ndef f():\n    return 1\n    print('never')\n")
    res = _vulture(str(planted))
    assert res.returncode != 0
    assert "unused import 'os'" in res.stdout and "unreachable code" in res.stdout, res.stdout
