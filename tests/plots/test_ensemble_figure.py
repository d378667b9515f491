"""The ensemble figure draws each group's own U0 (an ISM on/off sweep has two)."""

from __future__ import annotations

from pathlib import Path

import h5py
import numpy as np
from conftest import sweep_cli

import mmctl
from mmctl.plots import ensemble_plot
from mmctl.study.ensemble import read_ensemble


def _trace(path: Path, lower: list[float], upper: list[float], scale: float) -> None:
    path.parent.mkdir(parents=True)
    t = np.linspace(0.0, 1.0, 11)
    with h5py.File(path, "w") as f:
        f["t"] = t
        f["x"] = scale * np.exp(-t)[:, None] * np.ones((1, 2))
        f["u0"] = np.zeros((11, 1))
        f["s"] = np.zeros((11, 1))
        f.attrs["u0_lower"] = lower
        f.attrs["u0_upper"] = upper


def _u0_lines(fig) -> list[tuple[float, str]]:
    from matplotlib.colors import to_hex

    ax = fig.axes[1]  # the u0 panel
    return sorted((float(ln.get_ydata()[0]), to_hex(ln.get_color())) for ln in ax.get_lines()
                  if ln.get_linestyle() == "--")


def test_ensemble_draws_each_groups_own_u0(tmp_path):
    summary = []
    for i, (ism, box) in enumerate([("true", 2.0), ("true", 2.0), ("false", 3.0), ("false", 3.0)]):
        d = f"{i:04d}"
        _trace(tmp_path / d / "traces.h5", [-box], [box], 1.0 + i)
        summary.append({"run_id": d, "name": d, "dir": d, "ism.enabled": ism, "seed": str(i % 2),
                        "status": "ok"})
    ens = read_ensemble(tmp_path, summary, points=11)
    assert [g.u0_upper.tolist() for g in ens.groups] == [[2.0], [3.0]]
    assert [g.u0_lower.tolist() for g in ens.groups] == [[-2.0], [-3.0]]
    fig = ensemble_plot(ens)
    got = _u0_lines(fig)
    colours = [ln.get_color() for ln in fig.axes[0].get_lines()]  # the groups' medians
    from matplotlib.colors import to_hex

    c = [to_hex(v) for v in colours]
    assert got == sorted([(-2.0, c[0]), (2.0, c[0]), (-3.0, c[1]), (3.0, c[1])])
    assert "each group's U₀" in fig._suptitle.get_text()
    # one group's box for all: one red pair, as before
    same = read_ensemble(tmp_path, [r for r in summary if r["ism.enabled"] == "true"], points=11)
    assert _u0_lines(ensemble_plot(same)) == [(-2.0, "#ff0000"), (2.0, "#ff0000")]


def test_ensemble_of_a_real_ism_on_off_sweep_has_two_u0(tiny, tmp_path):
    out = tmp_path / "s"
    sweep_cli(tiny, out, "-p", "ism.enabled=true,false")
    ens = mmctl.ensemble_bands(out)
    on, off = ens.groups
    assert off.u0_upper.tolist() == [3.0]  # ISM off: U0 is U
    assert on.u0_upper[0] < 3.0  # ISM on: U shrunk by beta_max
