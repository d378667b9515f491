"""Names vulture reports (at the confidence of ``[tool.vulture]`` in pyproject.toml, 80) that
are used all the same: vulture reads this file with mmctl/ (tests/project/test_dead_code.py,
docs/architecture.md "Dead code"). Each entry says why it stays. Not imported by anything.
"""

# ruff: noqa: B018, F821

# The second parameter of a signal handler: signal.signal calls handler(signum, frame), so
# the handlers of mmctl/runs/directory.py and mmctl/study/sweep.py take it and do not read it.
frame
