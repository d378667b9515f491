"""Issue 20 items 6, 7 and 14: a phi that is NaN or infinite.

6: ``info`` no longer crashes on a state-dependent phi whose sampled gain is not finite, and
``validate`` reports it: both show the same ``disturbance-nonfinite`` finding (one line, the
same numbers). 7: a run whose phi is not finite does not claim Assumption A2
(``a2_holds`` false, ``max_norm_phi`` null) and says why: ``phi_not_finite``, its own status
reason; noise of std 1e308 with clip_to_delta is clipped to the bound or reported, never
clipped to 0. 14: numpy's RuntimeWarnings do not leak to stderr (one line at most).
"""

from __future__ import annotations

import json
import subprocess
import sys
from types import SimpleNamespace

import numpy as np
import pytest
from conftest import PAPER_CONFIG

from mmctl.status import assess, status_reasons

MMCTL = [sys.executable, "-m", "mmctl"]
SHORT = ["--set", "simulation.duration=30"]


def cli(*args: str) -> subprocess.CompletedProcess:
    return subprocess.run([*MMCTL, *args], capture_output=True, text=True, timeout=300,
                          check=False)


def nonfinite_lines(text: str) -> list[str]:
    return [ln for ln in text.splitlines() if ln.endswith("[disturbance-nonfinite]")]


@pytest.mark.parametrize("expr", ['["log(x1)","0"]', '["log(t-1)","0"]'])
def test_info_and_validate_report_the_same_nonfinite_finding(expr):
    info = cli("info", str(PAPER_CONFIG), "--set", f"disturbance.expr={expr}")
    val = cli("validate", str(PAPER_CONFIG), "--set", f"disturbance.expr={expr}")
    for res in (info, val):
        assert res.returncode == 0, res.stderr
        assert "Traceback" not in res.stdout + res.stderr
    a = nonfinite_lines(info.stdout + info.stderr)
    b = nonfinite_lines(val.stdout + val.stderr)
    assert len(a) == 1 and a == b, (a, b)
    assert "not finite at" in a[0]
    # info's own line shows the number the finding shows, and no bound comparison with NaN
    line = next(ln for ln in info.stdout.splitlines() if ln.startswith("disturbance: sampled max"))
    assert "NOT FINITE" in line and "EXCEEDS" not in line
    shown = line.split(" = ")[1].split(":")[0]
    assert f"= {shown} (not finite" in a[0]
    # no other finding compares the bound with a NaN or an infinity
    both = info.stdout + info.stderr
    assert "[disturbance-delta]" not in both and "[disturbance-gamma]" not in both


def test_a_huge_but_finite_state_gain_is_one_number_in_info_and_validate():
    expr = 'disturbance.expr=["1e300*x1*x1","0"]'
    info = cli("info", str(PAPER_CONFIG), "--set", expr)
    val = cli("validate", str(PAPER_CONFIG), "--set", expr)
    assert info.returncode == 0 and "Traceback" not in info.stderr, info.stderr
    gain = next(ln for ln in info.stdout.splitlines() if "sampled state gain" in ln)
    value = gain.split("||/||x|| = ")[1].split(",")[0]
    assert np.isfinite(float(value)) and float(value) > 1e298
    found = [ln for ln in val.stdout.splitlines() + val.stderr.splitlines()
             if ln.endswith("[disturbance-gamma]")]
    assert len(found) == 1 and f"= {value}:" in found[0]


def _summary(out) -> dict:
    return json.loads((out / "summary.json").read_text())


def test_a_nan_phi_does_not_satisfy_a2_and_is_its_own_status_reason(tmp_path):
    out = tmp_path / "rn"
    res = cli("run", str(PAPER_CONFIG), *SHORT, "--set", 'disturbance.expr=["log(t-1)","0"]',
              "--out", str(out), "--no-plots")
    assert res.returncode == 1, res.stderr  # diverged
    s = _summary(out)
    u = s["uncertainty"]
    assert u["a2_holds"] is False and u["max_norm_phi"] is None and u["a2_margin"] is None
    assert u["phi_nonfinite_steps"] >= 1
    assert s["status"] == "diverged" and s["status_reasons"] == ["phi_not_finite", "diverged"]
    assert "phi_not_finite" in {w["code"] for w in s["warnings"]}
    assert "assumption_a2_violated" not in {w["code"] for w in s["warnings"]}
    assert "RuntimeWarning" not in res.stderr


def test_noise_of_std_1e308_with_clip_is_clipped_or_reported_never_zeroed(tmp_path):
    out = tmp_path / "nz"
    res = cli("run", str(PAPER_CONFIG), *SHORT, "--set", "seed=1", "--set",
              "disturbance.delta=0.24", "--set",
              "disturbance.noise={kind: white, std: 1.0e+308, clip_to_delta: true}",
              "--set", "simulation.record_every=1", "--out", str(out), "--no-plots")
    assert "Traceback" not in res.stderr and "RuntimeWarning" not in res.stderr, res.stderr
    s = _summary(out)
    u = s["uncertainty"]
    import h5py

    with h5py.File(out / "traces.h5", "r") as f:
        phi = f["phi"][:]
    with np.errstate(over="ignore", invalid="ignore"):
        norms = np.sqrt((phi.astype(float) ** 2).sum(axis=1))
    finite = np.isfinite(phi).all(axis=1)
    # every finite recorded phi was clipped onto the bound delta (a draw of ~1e308 is never
    # clipped to zero), and a non-finite one is reported
    assert finite.any() and np.all(np.abs(norms[finite] - 0.24) <= 1e-12), norms
    if not finite.all():
        assert u["phi_nonfinite_steps"] >= 1 and u["a2_holds"] is False
        assert s["status_reasons"][0] == "phi_not_finite"
    else:
        assert u["a2_holds"] is True and u["max_norm_phi"] <= 0.24


def test_status_reasons_of_a_result_whose_phi_was_not_finite():
    # the fields assess reads, of a run that ended without diverging
    r = SimpleNamespace(status_counts={}, samples=3, status="complete", diverged_at=None,
                        max_input_violation=0.0, sliding_lost_at=None, max_box_excess=0.0,
                        box_excess_at=None, max_violation=0.0, norm_x0=1.0,
                        x_final=np.array([0.1, 0.0]), a2_margin=float("nan"),
                        max_norm_phi=float("nan"), phi_nonfinite_steps=2, phi_nonfinite_at=0.5)
    status, warnings = assess(r, sliding_threshold=1.0, bound=(0.0, 0.24))
    assert status == "degraded"
    assert status_reasons(status, warnings) == ["phi_not_finite"]


def test_overflowing_runs_print_no_numpy_warning(tmp_path):
    """An overflowing phi diverges with no RuntimeWarning from numpy on stderr."""
    res = cli("run", str(PAPER_CONFIG), *SHORT, "--set",
              'disturbance.expr=["1e300*x1*x1*x1","0"]', "--out", str(tmp_path / "ov"),
              "--no-plots")
    assert res.returncode == 1, res.stderr
    assert "RuntimeWarning" not in res.stderr and "_linalg.py" not in res.stderr, res.stderr


def test_a_runtime_warning_is_one_line_on_stderr():
    code = ("import numpy as np, sys; from mmctl.cli._common import numeric_warnings_once;"
            "numeric_warnings_once(); np.float64(1e300) * np.float64(1e300);"
            "np.array([1e300]) * 1e300; np.log(np.array([-1.0]))")
    res = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                         timeout=60, check=False)
    lines = [ln for ln in res.stderr.splitlines() if ln.strip()]
    assert len(lines) == 1 and lines[0].startswith("warning: numerics: overflow"), res.stderr
