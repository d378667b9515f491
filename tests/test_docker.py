"""The Dockerfile's install and default command are the lines the README and CI use."""

from __future__ import annotations

import json
import re

import pytest
from conftest import ROOT


def dockerfile():
    return (ROOT / "Dockerfile").read_text(encoding="utf-8")


def install_line() -> str:
    lines = [ln for ln in dockerfile().splitlines() if ln.startswith("RUN python -m pip install")]
    assert len(lines) == 1
    return lines[0].removeprefix("RUN ").strip()


def default_command() -> str:
    (cmd,) = [ln for ln in dockerfile().splitlines() if ln.startswith("CMD ")]
    return " ".join(json.loads(cmd.removeprefix("CMD ")))


def test_dockerfile_is_slim_non_root_and_pinned():
    text = dockerfile()
    assert re.search(r"^FROM python:3\.\d+-slim$", text, re.M)
    assert re.search(r"^USER (?!root)\w+$", text, re.M)
    lock = (ROOT / "requirements.lock").read_text().splitlines()
    pins = [ln for ln in lock if ln and not ln.startswith("#")]
    assert pins and all(re.fullmatch(r"[A-Za-z0-9_.\-]+==[0-9][A-Za-z0-9_.+\-]*", p) for p in pins)
    names = {p.split("==")[0].lower().replace("_", "-") for p in pins}
    tomllib = pytest.importorskip("tomllib")  # Python >= 3.11
    deps = tomllib.loads((ROOT / "pyproject.toml").read_text())["project"]["dependencies"]
    for dep in deps:  # every runtime dependency of the package is pinned for the image
        name = re.split(r"[<>=!~\[ ]", dep, maxsplit=1)[0].lower().replace("_", "-")
        assert name in names, dep
    assert "--no-deps ." in install_line()  # everything else comes pinned from the lock


def test_ci_runs_the_dockerfile_lines():
    ci = [ln.strip() for ln in (ROOT / ".ci" / "run").read_text().splitlines()]
    assert install_line() in ci
    assert default_command() in ci
    assert default_command() == "mmctl run configs/four_tank.yaml"


def test_readme_gives_the_docker_one_shot():
    readme = (ROOT / "README.md").read_text(encoding="utf-8")
    assert 'docker build -t mmctl . && docker run --rm -v "$PWD/runs:/app/runs" mmctl' in readme
    # the image writes where the README says the volume is mounted
    assert "WORKDIR /app" in dockerfile() and "/app/runs" in dockerfile()
