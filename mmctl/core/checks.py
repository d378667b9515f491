"""Checks of the mathematics that the configuration, the linter and the core share (numpy only).

Each check returns a :class:`Problem` (a finding code, what was expected and what was given) or
None, and its callers word it for their context: :func:`mmctl.config.validate` as a
:class:`~mmctl.errors.ConfigError`, :mod:`mmctl.diagnostics` as a finding, the core as a
:class:`~mmctl.errors.DesignError`.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

#: largest accepted condition number of B: B+ = (B^T B)^{-1} B^T squares it (1e16 ~ 1/eps)
B_MAX_CONDITION = 1e8
#: singular values of B outside [B_MIN_SINGULAR, B_MAX_SINGULAR] make B^T B under/overflow
B_MIN_SINGULAR = 1e-150
B_MAX_SINGULAR = 1e150


@dataclass(frozen=True)
class Problem:
    """What a check found: its finding ``code``, what was ``expected`` and what was ``got``."""

    code: str
    expected: str
    got: str


def input_matrix_problem(B: np.ndarray) -> Problem | None:
    """Rank, conditioning and scale of B (Assumption A3 and a usable left inverse).

    B+ = (B^T B)^{-1} B^T squares the condition number of B and its singular values, so a
    condition number above :data:`B_MAX_CONDITION`, or singular values outside
    [:data:`B_MIN_SINGULAR`, :data:`B_MAX_SINGULAR`], leave no usable left inverse.

    Parameters
    ----------
    B
        (n, m) input matrix.

    Returns
    -------
    Problem or None
        ``b-rank``, ``b-condition`` or ``b-scale``; None when B is usable.
    """
    n, m = B.shape
    with np.errstate(all="ignore"):
        try:
            sv = np.linalg.svd(B, compute_uv=False)
        except np.linalg.LinAlgError:
            return Problem("b-rank", "a matrix whose singular values can be computed",
                           "an SVD that does not converge")
    shown = np.array2string(sv, precision=3)
    if m > n or sv.size < m or sv[-1] == 0 or not np.all(np.isfinite(sv)) or \
            sv[-1] <= sv[0] * max(n, m) * np.finfo(float).eps:
        return Problem("b-rank", f"full column rank m = {m} (Assumption A3)",
                       f"singular values {shown}")
    cond = float(sv[0] / sv[-1])
    if cond > B_MAX_CONDITION:
        return Problem("b-condition", f"a condition number <= {B_MAX_CONDITION:g} (B+ = "
                       f"(B^T B)^-1 B^T squares it)", f"{cond:.3g} (singular values {shown})")
    if sv[-1] < B_MIN_SINGULAR or sv[0] > B_MAX_SINGULAR:
        return Problem("b-scale", f"singular values in [{B_MIN_SINGULAR:g}, {B_MAX_SINGULAR:g}] "
                       "(B^T B must not under- or overflow)", shown)
    return None
