"""The controller design, checked as ``mmctl run`` does it (:meth:`mmctl.build.Experiment.controller`),
then per model to name the one that fails (``care``, ``dare``, ``design``); and the prediction
models that are all equal (``same-dynamics``).
"""

from __future__ import annotations

import contextlib
import warnings
from collections.abc import Iterator
from dataclasses import replace
from typing import TYPE_CHECKING

import numpy as np

from mmctl.config import uses_ism
from mmctl.core.controller import cost_weights, design
from mmctl.core.controllers import CONTROLLERS
from mmctl.core.ism import left_inverse, projected_dynamics
from mmctl.core.models import MultiModel
from mmctl.core.riccati import care_of_model
from mmctl.diagnostics.findings import Finding
from mmctl.errors import DesignError

if TYPE_CHECKING:
    from mmctl.build import Experiment
    from mmctl.config import Config

#: relative tolerance under which two prediction matrices count as equal
SAME_DYNAMICS_RTOL = 1e-9

_NUMERIC = (np.linalg.LinAlgError, ValueError, ArithmeticError)


@contextlib.contextmanager
def _quiet_numerics() -> Iterator[None]:
    """No RuntimeWarning and no floating-point warning from a design that may fail."""
    with warnings.catch_warnings(), np.errstate(all="ignore"):
        warnings.simplefilter("ignore", RuntimeWarning)
        yield


def design_findings(cfg: Config, exp: Experiment) -> tuple[bool, list[Finding]]:
    """Design the controller as ``run`` does; on failure, name the model(s) that fail.

    Parameters
    ----------
    cfg : Config
        The validated configuration.
    exp : Experiment
        What :func:`mmctl.build.build` made of it.

    Returns
    -------
    ok : bool
        Whether the design succeeds.
    findings : list of Finding
        One error per model whose own design fails (``care``, ``dare``, ``design``), or one
        ``design`` error on ``mpc`` when no single model explains the failure.
    """
    try:
        with _quiet_numerics():
            exp.controller()
    except (DesignError, *_NUMERIC) as exc:
        whole = f"{type(exc).__name__}: {exc}" if not isinstance(exc, DesignError) else str(exc)
    else:
        return True, []
    per_model = _per_model_design(cfg, exp)
    if per_model:
        return False, per_model
    return False, [Finding("design", "mpc", f"expected a controller mmctl run can design, got "
                           f"{whole}", "error")]


def _per_model_design(cfg: Config, exp: Experiment) -> list[Finding]:
    """One error per model whose own design fails (CARE, then the rest: DARE, ...)."""
    c = cfg.cfg
    st = exp.mpc
    B = cfg.B
    Bplus = left_inverse(B)
    sliding = st.dynamics == "sliding"
    if "nominal_model" in CONTROLLERS[c.controller.kind].options:  # one model of the N
        models = [c.controller.nominal_model - 1]
    else:
        models = list(range(cfg.N))
    out = []
    for a in models:
        Aa = cfg.A[a : a + 1]
        if sliding:
            Abar = projected_dynamics(Aa, B, Bplus)
            Qbar, S = cost_weights(Abar, Bplus, st.Q[a : a + 1], st.R[a : a + 1])
        else:
            Abar, Qbar, S = Aa, st.Q[a : a + 1], np.zeros((1, cfg.n, cfg.m))
        key = cfg.plant_kind.model_key(cfg.plant_spec, a)
        try:
            with _quiet_numerics():
                care_of_model(Abar[0], B, Qbar[0], S[0], st.R[a], a + 1, sliding)
        except DesignError as exc:
            if getattr(exc, "code", None) != "care":
                raise
            out.append(Finding("care", key, f"expected model {a + 1} with a stabilising CARE "
                               f"solution for {exc.what}, got none{exc.detail}", "error"))
            continue
        sub = MultiModel(cfg.A[a : a + 1], B)
        one = replace(st, Q=st.Q[a : a + 1], R=st.R[a : a + 1],
                      x_lower=st.x_lower[a : a + 1], x_upper=st.x_upper[a : a + 1])
        try:
            with _quiet_numerics():
                design(sub, one)
        except (DesignError, *_NUMERIC) as exc:
            code = "dare" if st.terminal == "dare" and "discrete" in str(exc) else "design"
            out.append(Finding(code, key, f"expected model {a + 1} that mmctl can design "
                               f"(mpc.terminal: {st.terminal}), got {exc}", "error"))
    return out


def same_dynamics(cfg: Config, Bplus: np.ndarray) -> tuple[bool, list[Finding]]:
    """Whether every prediction model has the same dynamics (the min-max is then trivial).

    Parameters
    ----------
    cfg : Config
        The validated configuration.
    Bplus : ndarray
        B+ (:func:`mmctl.core.ism.left_inverse`).

    Returns
    -------
    same : bool
        The N > 1 prediction matrices (Abar^a = (I - B B+) A^a of (8) with an ISM kind, A^a
        otherwise) agree within :data:`SAME_DYNAMICS_RTOL`.
    findings : list of Finding
        ``same-dynamics`` when they do and the kind uses all N models.
    """
    c = cfg.cfg
    kind, N = c.controller.kind, cfg.N
    Apred = projected_dynamics(cfg.A, cfg.B, Bplus) if uses_ism(kind) else cfg.A
    ref = float(max(np.linalg.norm(Ai) for Ai in Apred))
    spread = float(max(np.linalg.norm(Ai - Apred[0]) for Ai in Apred))
    same = N > 1 and spread <= SAME_DYNAMICS_RTOL * ref
    if not same or "nominal_model" in CONTROLLERS[kind].options:  # (one model: none to compare)
        return bool(same), []
    what = "Abar^a = (I - B B+) A^a" if uses_ism(kind) else "A^a"
    weights_same = (np.allclose(cfg.Q, cfg.Q[0]) and np.allclose(cfg.R, cfg.R[0])
                    and np.array_equal(cfg.x_lower, cfg.x_lower[[0] * N])
                    and np.array_equal(cfg.x_upper, cfg.x_upper[[0] * N]))
    tail = ("and the weights and boxes too: the min-max is trivial (every model predicts "
            "the same)" if weights_same else "the min-max only weighs the per-model "
            "weights and boxes")
    return True, [Finding(
        "same-dynamics", "plant.A" if c.plant.kind == "linear" else "plant.operating_points",
        f"the {N} prediction models {what} are equal (relative spread {spread / max(ref, 1e-300):.2g}); "
        f"{tail}", "warning")]
