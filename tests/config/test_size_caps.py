"""Caps on the problem size: mpc.Np and n N Np are refused beyond their limits, naming the key."""

from __future__ import annotations

import pytest
from conftest import PAPER_CONFIG

from mmctl.config import MAX_HORIZON, load
from mmctl.config import resolved as config_mod  # where Config checks the caps
from mmctl.errors import ConfigError

PAPER = PAPER_CONFIG


def test_np_is_capped():
    assert MAX_HORIZON == 200
    with pytest.raises(ConfigError, match=r"mpc\.Np"):
        load(PAPER, [f"mpc.Np={MAX_HORIZON + 1}"])


def test_n_N_Np_is_capped(monkeypatch):
    monkeypatch.setattr(config_mod, "MAX_PREDICTION_ROWS", 95)  # the paper: 4 * 4 * 6 = 96
    with pytest.raises(ConfigError, match=r"mpc.Np.*n \* N \* mpc.Np <= 95"):
        load(PAPER)
    monkeypatch.setattr(config_mod, "MAX_PREDICTION_ROWS", 96)
    load(PAPER)
