"""Riccati equations: the terminal weights P^alpha of (13) and the recursion (28)."""

from __future__ import annotations

import numpy as np
from scipy.linalg import solve_continuous_are, solve_discrete_are

from mmctl.core.modes import care_failure_detail, design_dynamics_name
from mmctl.errors import DesignError


def care(A: np.ndarray, B: np.ndarray, Q: np.ndarray, S: np.ndarray, R: np.ndarray) -> np.ndarray:
    """Stabilising solution P of the CARE for the cost x^T Q x - 2 x^T S u + u^T R u.

    A^T P + P A - (P B - S) R^{-1} (B^T P - S^T) + Q = 0, the algebraic Riccati equation
    of the alpha-subsystem in (13) (with the paper's minus sign on the cross term).
    """
    try:
        P = solve_continuous_are(A, B, Q, R, s=-S)
    except (np.linalg.LinAlgError, ValueError) as exc:
        raise DesignError(
            f"no stabilising solution of the continuous-time Riccati equation ({exc}); "
            "check that (Abar, B) is stabilisable and (Q, Abar) detectable"
        ) from exc
    P = 0.5 * (P + P.T)
    K = np.linalg.solve(R, B.T @ P - S.T)
    if np.max(np.linalg.eigvals(A - B @ K).real) >= 0:
        raise DesignError("the continuous-time Riccati solution is not stabilising")
    return P


def care_error(model: int, what: str, detail: str) -> DesignError:
    """The :class:`~mmctl.errors.DesignError` of a model without a stabilising CARE solution,
    with ``code = "care"``, ``model`` (1-based), ``what`` (its prediction dynamics, as
    messages name it) and ``detail`` (the modes B does not reach or Q does not see,
    :func:`mmctl.core.modes.care_failure_detail`; else the solver's reason). A plain
    DesignError, so that statuses keep reading ``DesignError: ...``."""
    exc = DesignError(f"model {model}: no stabilising solution of the continuous-time "
                      f"Riccati equation for {what}{detail} [care]")
    exc.code = "care"
    exc.model = model
    exc.what = what
    exc.detail = detail
    return exc


def care_of_model(A: np.ndarray, B: np.ndarray, Q: np.ndarray, S: np.ndarray, R: np.ndarray,
                  model: int, sliding: bool) -> np.ndarray:
    """:func:`care` for the prediction dynamics A of model ``model`` (1-based; ``sliding``:
    A is Abar^alpha of (8)); on failure a DesignError that names the model and the
    modes, :func:`care_error` (the error ``mmctl run`` prints and the finding ``mmctl
    validate`` prints)."""
    try:
        with np.errstate(all="ignore"):
            return care(A, B, Q, S, R)
    except (DesignError, np.linalg.LinAlgError, ValueError, ArithmeticError) as exc:
        what = design_dynamics_name(model, sliding)
        detail = care_failure_detail(A, B, Q, model, what) or f" ({exc})"
        raise care_error(model, what, detail) from exc


def care_residual(
    P: np.ndarray, A: np.ndarray, B: np.ndarray, Q: np.ndarray, S: np.ndarray, R: np.ndarray
) -> np.ndarray:
    """Residual of :func:`care`'s defining equation."""
    G = P @ B - S
    return A.T @ P + P @ A - G @ np.linalg.solve(R, G.T) + Q


def dare(
    Ad: np.ndarray, Bd: np.ndarray, Qd: np.ndarray, Md: np.ndarray, Rd: np.ndarray
) -> np.ndarray:
    """Stabilising solution of the DARE for the stage cost x^T Qd x + 2 x^T Md u + u^T Rd u."""
    try:
        P = solve_discrete_are(Ad, Bd, Qd, Rd, s=Md)
    except (np.linalg.LinAlgError, ValueError) as exc:
        raise DesignError(f"no stabilising solution of the discrete Riccati equation ({exc})") from exc
    return 0.5 * (P + P.T)


def dare_residual(
    P: np.ndarray, Ad: np.ndarray, Bd: np.ndarray, Qd: np.ndarray, Md: np.ndarray, Rd: np.ndarray
) -> np.ndarray:
    """Residual of :func:`dare`'s defining equation."""
    G = Ad.T @ P @ Bd + Md
    return Ad.T @ P @ Ad - P - G @ np.linalg.solve(Rd + Bd.T @ P @ Bd, G.T) + Qd


def riccati_recursion(
    Ad: np.ndarray,
    Bd: np.ndarray,
    Qd: np.ndarray,
    Md: np.ndarray,
    Rd: np.ndarray,
    P: np.ndarray,
    Np: int,
) -> np.ndarray:
    """Backward Riccati recursion (28), with the factor corrected to (R + Bd^T Pi Bd)^{-1}.

    Pi(Np) = P; Pi(k) = Qd + Ad^T Pi Ad - G^T (Rd + Bd^T Pi Bd)^{-1} G, G = Md^T + Bd^T Pi Ad.
    Returns Pi(0); the optimal unconstrained cost from z is 1/2 z^T Pi(0) z (eq. (27)).
    """
    Pi = P
    for _ in range(Np):
        G = Md.T + Bd.T @ Pi @ Ad
        Pi = Qd + Ad.T @ Pi @ Ad - G.T @ np.linalg.solve(Rd + Bd.T @ Pi @ Bd, G)
        Pi = 0.5 * (Pi + Pi.T)
    return Pi
