"""mmctl.fields: the schema's matrix, weight, box and amplitude types own their errors
and keep the value as written (so config.yaml and the config hash are the file's)."""

from __future__ import annotations

import copy

import pytest
from conftest import TINY

from mmctl.config import validate
from mmctl.errors import ConfigError


def _with(path: str, value):
    d = copy.deepcopy(TINY)
    node = d
    *head, last = path.split(".")
    for k in head:
        node = node.setdefault(k, {})
    node[last] = value
    return d


@pytest.mark.parametrize(("key", "value", "text"), [
    ("plant.B", "[[1], [0]]", "numbers in a regular (rectangular) nested list"),
    ("plant.B", [[True], [0], [0]], "numbers in a regular"),
    ("plant.B", [[1.0], [float("nan")], [0]], "finite numbers"),
    ("plant.A", [[[0, 1], [0]]], "numbers in a regular"),
    ("plant.A", 3.0, "numbers in a regular"),
    ("mpc.Q", "10", "a weight"),
    ("mpc.Q", {"per_model": "x"}, "a list of weights"),
    ("mpc.R", [[float("inf")]], "finite numbers"),
    ("mpc.u_bounds", [-1, 1], "a mapping {lower: [...], upper: [...]}"),
    ("mpc.x_bounds", {"lower": ["a"]}, "lower: a number or a list of numbers"),
    ("mpc.x_bounds", [], "or a list of N of them"),
    ("mpc.u0_bounds", {"upper": [float("nan")]}, "not NaN"),
])
def test_a_value_of_the_wrong_form_is_refused_naming_its_key(key, value, text):
    with pytest.raises(ConfigError) as info:
        validate(_with(key, value))
    msg = str(info.value)
    assert msg.startswith(f"{key}: expected") and text in msg, msg


@pytest.mark.parametrize("value", [0, -1.0, [1.0, "x"], True, [], float("inf")])
def test_noise_amplitudes_are_positive_finite_numbers(value):
    d = copy.deepcopy(TINY)
    d["seed"] = 1
    d["disturbance"] = {"expr": ["0"], "noise": {"kind": "white", "std": value}}
    with pytest.raises(ConfigError) as info:
        validate(d)
    msg = str(info.value)
    assert msg.startswith("disturbance.noise.std") and "expected a positive number" in msg, msg


def test_a_box_with_another_key_names_it():
    with pytest.raises(ConfigError) as info:
        validate(_with("mpc.u_bounds", {"lower": -1, "hi\r": 1}))
    msg = str(info.value)
    assert msg.startswith("mpc.u_bounds.") and "only the keys lower and upper" in msg
    assert "\r" not in msg and "\n" not in msg  # one line, whatever the key


def test_values_are_kept_as_written():
    """The types check the form and do not convert: the resolved mapping holds the file's
    lists, ints stay ints (the config hash of an existing run does not change)."""
    d = _with("mpc.Q", {"per_model": [2, [1, 2, 3]]})
    d["mpc"]["x_bounds"] = {"lower": -5, "upper": [5, 5, 5]}
    cfg = validate(d)
    assert cfg.raw["mpc"]["Q"] == {"per_model": [2, [1, 2, 3]]}
    assert cfg.raw["mpc"]["x_bounds"] == {"lower": -5, "upper": [5, 5, 5]}
    assert cfg.raw["plant"]["B"] == TINY["plant"]["B"]
