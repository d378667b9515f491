"""Where a run came from: mmctl's version and commit, the packages, the platform and the seed
(summary.json's and traces.h5's ``provenance``)."""

from __future__ import annotations

import os
import platform
import subprocess
from importlib import metadata
from pathlib import Path

from mmctl._version import __version__

#: the packages whose versions a run records
PACKAGES = ("numpy", "scipy", "piqp", "h5py", "numba", "pydantic", "PyYAML", "matplotlib",
            "typer")


def provenance(seed: int | None, static: dict | None = None) -> dict:
    """Versions, platform, seed and the commit (of the git checkout, else $MMCTL_GIT_COMMIT).

    Parameters
    ----------
    seed
        The configuration's ``seed``.
    static
        What :func:`static_provenance` returned, when the caller has it (a sweep computes it
        once for its workers: two git processes and nine package look-ups, about 20 ms, per
        run otherwise); None computes it.

    Returns
    -------
    dict
        ``mmctl_version``, ``git_commit``, ``python``, ``platform``, ``machine``,
        ``packages`` (name -> version or None) and ``seed``.
    """
    static = static_provenance() if static is None else static
    return {**static, "packages": dict(static["packages"]), "seed": seed}


def static_provenance() -> dict:
    """Everything of :func:`provenance` but the seed.

    Returns
    -------
    dict
        ``mmctl_version``, ``git_commit``, ``python``, ``platform``, ``machine``,
        ``packages``.
    """
    packages = {}
    for name in PACKAGES:
        try:
            packages[name] = metadata.version(name)
        except metadata.PackageNotFoundError:
            packages[name] = None
    return {
        "mmctl_version": __version__,
        "git_commit": _git_commit(),
        "python": platform.python_version(),
        "platform": platform.platform(),
        "machine": platform.machine(),
        "packages": packages,
    }


def _git_commit() -> str | None:
    """HEAD of the checkout this package runs from (``-dirty`` with uncommitted changes to
    tracked files); in an installed copy $MMCTL_GIT_COMMIT (the Docker image sets it), or None.
    """
    root = Path(__file__).resolve().parents[2]  # mmctl/runs/provenance.py -> the checkout
    if not (root / ".git").exists():  # an installed copy: the commit it was built from, if given
        return os.environ.get("MMCTL_GIT_COMMIT") or None
    try:
        res = subprocess.run(["git", "-C", str(root), "rev-parse", "HEAD"], capture_output=True,
                             text=True, timeout=5, check=False)
    except (OSError, subprocess.SubprocessError):
        return None
    if res.returncode != 0:
        return None
    dirty = subprocess.run(["git", "-C", str(root), "status", "--porcelain", "--untracked-files=no"],
                           capture_output=True, text=True, timeout=5, check=False).stdout.strip()
    return res.stdout.strip() + ("-dirty" if dirty else "")
