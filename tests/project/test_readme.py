"""The README: a front door of at most 150 lines whose Quick start has exactly two commands;
CI runs the second one verbatim."""


from __future__ import annotations

import re

from conftest import ROOT


def quick_start_commands() -> list[str]:
    text = (ROOT / "README.md").read_text(encoding="utf-8")
    section = text.split("## Quick start", 1)[1]
    block = re.search(r"```[a-z]*\n(.*?)```", section, re.S).group(1)
    return [ln.strip() for ln in block.splitlines() if ln.strip() and not ln.startswith("#")]


def test_quick_start_has_two_commands_and_ci_runs_the_test_one():
    cmds = quick_start_commands()
    assert len(cmds) == 2
    assert "mmctl run configs/four_tank.yaml" in cmds[0]
    assert "pytest" in cmds[1]
    ci = (ROOT / ".ci" / "run").read_text(encoding="utf-8").splitlines()
    assert cmds[1] in [ln.strip() for ln in ci]


def test_quick_start_commands_are_unchanged():
    # the two commands of the front door, as issue 19 requires them kept
    assert quick_start_commands() == [
        'python -m venv .venv && .venv/bin/pip install -q -e . && .venv/bin/mmctl run '
        'configs/four_tank.yaml',
        'python -m venv .venv && .venv/bin/pip install -q -e ".[test]" && .venv/bin/python -m '
        'pytest',
    ]


def test_readme_is_a_front_door_of_at_most_150_lines():
    # the details live in docs/ (tests/project/test_docs.py checks that README links every page)
    lines = (ROOT / "README.md").read_text(encoding="utf-8").splitlines()
    assert len(lines) <= 150, len(lines)
    text = "\n".join(lines)
    for part in ("## Quick start", "## From Python", "## What the paper example gives",
                 "## Commands", "## Documentation", "docs/img/fig1.png", "docs/img/fig4.png"):
        assert part in text, part
