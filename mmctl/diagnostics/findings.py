"""The findings of the design linter: :class:`Finding` and :data:`CODES`, every code with its
severity and meaning (docs/findings.md is generated from :data:`CODES` by scripts/gen_docs.py).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Literal

from mmctl.core.checks import B_MAX_CONDITION, B_MAX_SINGULAR, B_MIN_SINGULAR

Severity = Literal["error", "warning"]

CODES: dict[str, str] = {
    "b-rank": "error: plant.B is not of full column rank numerically",
    "b-condition": f"error: the condition number of plant.B exceeds {B_MAX_CONDITION:g}",
    "b-scale": f"error: a singular value of plant.B is outside [{B_MIN_SINGULAR:g}, "
               f"{B_MAX_SINGULAR:g}]",
    "care": "error: no stabilising solution of the CARE of one model (the prediction dynamics "
            "is not stabilisable from B, or not detectable from Q)",
    "dare": "error: no stabilising solution of the DARE of one model (mpc.terminal: dare)",
    "design": "error: the controller design fails for another reason (the message says which)",
    "ism-gain": "warning: ism.gain is below the Proposition 2 gain max||B+ A^a|| + gamma (the "
                "bound its proof uses; the paper's ||B+|| max||A^a|| + gamma is larger)",
    "ism-offset": "warning: beta(0) = min(ism.offset, ism.beta_max) is below disturbance.delta "
                  "(equality keeps the sliding mode, s(0) = 0)",
    "ism-beta-max-x0": "warning: beta_max caps beta at x0 (beta_max < gain |x0| + offset)",
    "ism-beta-max-phi": "warning: beta_max does not exceed the disturbance (sampled sup||phi||, "
                        "or delta): the sliding mode cannot be enforced",
    "disturbance-delta": "warning: the sampled sup||phi(t)|| exceeds disturbance.delta",
    "disturbance-gamma": "warning: a state-dependent phi(t, x) exceeds gamma ||x|| + delta at "
                         "sampled states (its state gain exceeds disturbance.gamma)",
    "disturbance-nonfinite": "warning: phi(t, x) is NaN or infinite at sampled times or states "
                             "(a run that meets such a point diverges: phi_not_finite)",
    "ism-gain-phi-state": "warning: ism.gain is below max||B+ A^a|| + the state gain that "
                          "phi(t, x) shows at sampled states",
    "ism-gain-mismatch": "warning: ism.gain is below max||B+ A_true^a|| + gamma of the "
                         "simulated (mismatched) models",
    "noise-unbounded": "warning: Gaussian noise (white, band_limited) without clip_to_delta: "
                       "Assumption A2 cannot hold at every step",
    "u0-degenerate": "warning: U0 has zero width in an input (lower == upper)",
    "u0-outside-u": "warning: U0 widened by beta_max is not inside U (u = u0 + u1 can leave U)",
    "plant-equilibrium": "warning: an operating point of an equations plant is not an "
                         "equilibrium: ||f(x_op, u_op)||_2 exceeds plant.equilibrium_tol (the "
                         "model, linear in the deviations, drops that drift)",
    "same-dynamics": "warning: all prediction models have the same dynamics (the min-max is "
                     "then trivial)",
    "x0-outside-box": "warning: x0 is outside the state box of a model (the first sample is "
                      "softened)",
    "x0-unrecoverable": "warning: an unstable mode of a model (of the sliding dynamics Abar^a "
                        "with U0, or of the plant with the inputs the run applies) cannot be "
                        "brought back from x0: |w'x0| >= max|w'B u| / Re lambda",
}


@dataclass(frozen=True)
class Finding:
    """One result of the linter: ``code`` (see :data:`CODES`), the config ``key`` it is about,
    a one-line ``message`` and its ``severity``."""

    code: str
    key: str
    message: str
    severity: Severity

