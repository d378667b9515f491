"""The Docker one-shot: the README's docker line is the one scripts/docker_e2e.sh builds and
runs (CI calls it), and the Dockerfile's install and default command are the lines CI runs in
a venv where no engine can run."""


from __future__ import annotations

import json
import re
import shutil
import subprocess

import pytest
from conftest import ROOT

from mmctl.runs import provenance as run_provenance

SCRIPT = ROOT / "scripts" / "docker_e2e.sh"


def dockerfile():
    return (ROOT / "Dockerfile").read_text(encoding="utf-8")


def install_line() -> str:
    lines = [ln for ln in dockerfile().splitlines() if ln.startswith("RUN python -m pip install")]
    assert len(lines) == 1
    return lines[0].removeprefix("RUN ").strip()


def default_command() -> str:
    (cmd,) = [ln for ln in dockerfile().splitlines() if ln.startswith("CMD ")]
    return " ".join(json.loads(cmd.removeprefix("CMD ")))


def readme_docker_line() -> str:
    """The one line with `docker run` in a fenced block of the Quick start section (from its
    heading to the next ``## ``), read as scripts/docker_e2e.sh reads it."""
    text = (ROOT / "README.md").read_text(encoding="utf-8")
    section = re.split(r"^## ", text.split("## Quick start", 1)[1], maxsplit=1, flags=re.M)[0]
    blocks = re.findall(r"^```[a-z]*\n(.*?)^```", section, re.S | re.M)
    (line,) = [ln.strip() for b in blocks for ln in b.splitlines() if "docker run" in ln]
    return line


def ci_lines() -> list[str]:
    return [ln.strip() for ln in (ROOT / ".ci" / "run").read_text().splitlines()]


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


def test_readme_docker_line_works_for_any_user_and_records_the_commit():
    line = readme_docker_line()
    build, mkdir, run = line.split(" && ")
    assert build == 'docker build -t mmctl --build-arg GIT_COMMIT="$(git rev-parse HEAD)" .'
    assert mkdir == "mkdir -p runs"  # before docker run, else Docker creates it owned by root
    assert run == 'docker run --rm --user "$(id -u):$(id -g)" -v "$PWD/runs:/app/runs" mmctl'
    text = dockerfile()
    # the image writes where the line mounts the volume; the build argument reaches provenance
    assert "WORKDIR /app" in text and "/app/runs" in text
    assert re.search(r"^ARG GIT_COMMIT=?$", text, re.M)
    assert re.search(r"^ENV MMCTL_GIT_COMMIT=\$GIT_COMMIT$", text, re.M)
    assert f"#   {line}" in text.splitlines()  # the Dockerfile's header gives the same line
    assert ".git" in (ROOT / ".dockerignore").read_text().split()  # hence the build argument


def test_the_script_runs_the_readme_line():
    if shutil.which("bash") is None:
        pytest.skip("no bash")
    subprocess.run(["bash", "-n", str(SCRIPT)], check=True)
    out = subprocess.run(["bash", str(SCRIPT), "--print-line"], capture_output=True, text=True,
                         check=True).stdout
    assert out == readme_docker_line() + "\n"
    script = SCRIPT.read_text()
    assert 'bash -c "$line"' in script  # run verbatim
    assert 'SKIPPED=77' in script


def test_ci_runs_the_script_and_falls_back_to_the_dockerfile_lines():
    ci = ci_lines()
    assert 'bash scripts/docker_e2e.sh 2>&1 | tee "$e2e_log"' in ci
    assert 'if [ "$e2e" -eq 77 ]; then' in ci and 'elif [ "$e2e" -ne 0 ]; then' in ci
    # the fallback (no engine): the Dockerfile's lines in a venv, after the 77 branch
    fallback = ci[ci.index('if [ "$e2e" -eq 77 ]; then'):ci.index('elif [ "$e2e" -ne 0 ]; then')]
    assert install_line() in fallback
    assert default_command() in fallback
    assert default_command() == "mmctl run configs/four_tank.yaml"


def test_git_commit_from_the_environment_when_not_a_checkout(tmp_path, monkeypatch):
    # an installed copy (the image: .dockerignore drops .git) reads the build argument's value
    monkeypatch.setattr(run_provenance, "__file__", str(tmp_path / "mmctl" / "runs" / "provenance.py"))
    monkeypatch.setenv("MMCTL_GIT_COMMIT", "0123abc")
    assert run_provenance._git_commit() == "0123abc"
    assert run_provenance.provenance(1)["git_commit"] == "0123abc"
    monkeypatch.setenv("MMCTL_GIT_COMMIT", "")  # built without the argument
    assert run_provenance._git_commit() is None
    monkeypatch.delenv("MMCTL_GIT_COMMIT")
    assert run_provenance._git_commit() is None
