"""The safe expression language: what it computes and what it refuses."""


from __future__ import annotations

import numpy as np
import pytest

from mmctl.core.disturbance import Disturbance, compile_expression
from mmctl.errors import ExpressionError

T = np.linspace(0.0, 3.0, 301)


@pytest.mark.parametrize(
    ("text", "ref"),
    [
        ("0.2*sin(pi/8*cos(3*pi*t) + pi/7*sin(5*pi*t) + 0.04)",
         0.2 * np.sin(np.pi / 8 * np.cos(3 * np.pi * T) + np.pi / 7 * np.sin(5 * np.pi * T) + 0.04)),
        ("-t**2 + 3", -(T**2) + 3),
        ("2**-1 * exp(-t) / (1 + abs(t - 1))", 0.5 * np.exp(-T) / (1 + np.abs(T - 1))),
        ("sqrt(t) + log(1 + t) + tanh(t) + tan(0.1*t)",
         np.sqrt(T) + np.log(1 + T) + np.tanh(T) + np.tan(0.1 * T)),
        ("e", np.full_like(T, np.e)),
        ("1.5", np.full_like(T, 1.5)),
        ("+t - -t", 2 * T),
    ],
)
def test_evaluates_like_numpy(text, ref):
    assert np.allclose(compile_expression(text)(T), ref, rtol=1e-14, atol=1e-15)


@pytest.mark.parametrize(
    "text",
    [
        "__import__('os').system('true')",
        "t.__class__",
        "open('/etc/passwd')",
        "lambda: 1",
        "[t for t in range(9)]",
        "t if t else 1",
        "t < 1",
        "x + 1",
        "sin(t, t)",
        "sin(x=t)",
        "9**9**9",
        "t**t",
        "2**100",
        "'abc'",
        "True + t",
        "1e400",
        "sin(" * 60 + "t" + ")" * 60,
        "-" * 100 + "t",
        "t" + "+t" * 600,
        "",
        "   ",
        "t;t",
        "t = 1",
    ],
)
def test_refuses(text):
    with pytest.raises(ExpressionError):
        compile_expression(text)


def test_redundant_parentheses_are_harmless():
    assert np.allclose(compile_expression("(" * 200 + "t" + ")" * 200)(T), T)


def test_no_code_is_executed(tmp_path, monkeypatch):
    marker = tmp_path / "pwned"
    monkeypatch.chdir(tmp_path)
    with pytest.raises(ExpressionError):
        compile_expression(f"__import__('pathlib').Path('{marker}').touch()")
    assert not marker.exists()


def test_disturbance_shapes():
    d = Disturbance(["t", "2"], 2)
    out = d(np.array([0.0, 1.0, 2.0]))
    assert out.shape == (3, 2) and np.allclose(out[:, 1], 2)
    assert Disturbance([], 3)(np.zeros(4)).shape == (4, 3)
