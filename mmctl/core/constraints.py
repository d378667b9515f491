"""The constraints (25) of the condensed QP: every model's state box on every predicted stage
(25a), soft with one slack per (stage, state component), and the box U0 of the plan (25b).

Row r of model alpha (r = j n + i: stage j + 1, component i) reads

    lower[alpha, r] - eps_r <= (PhiX_alpha x + Gam_alpha U)_r <= upper[alpha, r] + eps_r,

eps_r >= 0 shared by the N models and by both sides (so the QP has at most Np n slacks),
eps = 0 when the constraints are hard; u_lower <= U <= u_upper. This object is what the
controllers (:class:`~mmctl.core.controller.MinMaxMPC`, the exact SOCP) and the tests read.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class SoftConstraints:
    """Constant data of (25) for one design (see the module docstring).

    Attributes
    ----------
    Gam, PhiX
        (N, R, nu) and (N, R, n): the predicted stacked states X_alpha = PhiX_alpha x +
        Gam_alpha U, R = Np n.
    lower, upper
        (N, R) the state boxes repeated over the stages (+-inf where there is none).
    u_lower, u_upper
        (nu,) the box U0 repeated over the Np moves.
    soft
        Whether the state rows have slacks (False: hard state constraints).
    used
        (R,) the slack columns some finite row uses; ``ns`` of them.
    G, n_up
        The full stacked rows [Gam_up, -E_up; Gam_dn, E_dn] over (U, eps_used) of every finite
        bound (upper rows first, ``n_up`` of them), as the exact SOCP carries them.
    M, all_lower, all_upper
        [U; X] = M U + [0; PhiX x] and its limits: the plan's box and every state box in one
        comparison (:meth:`stacked`, :meth:`within`).
    row_centre, row_radius
        (N, R): the range of Gam_alpha U over the box U0, centre +- radius, row by row.
    """

    Gam: np.ndarray
    PhiX: np.ndarray
    lower: np.ndarray
    upper: np.ndarray
    u_lower: np.ndarray
    u_upper: np.ndarray
    soft: bool
    used: np.ndarray
    G: np.ndarray
    n_up: int
    M: np.ndarray
    all_lower: np.ndarray
    all_upper: np.ndarray
    row_centre: np.ndarray
    row_radius: np.ndarray

    @classmethod
    def build(cls, Gam: np.ndarray, PhiX: np.ndarray, x_lower: np.ndarray, x_upper: np.ndarray,
              u0_lower: np.ndarray, u0_upper: np.ndarray, Np: int, soft: bool) -> SoftConstraints:
        """From the condensed predictions and the per-model boxes (N, n) and U0 (m,)."""
        N, R, nu = Gam.shape
        lo = np.tile(x_lower, (1, Np)).reshape(N, R)
        hi = np.tile(x_upper, (1, Np)).reshape(N, R)
        ulo, uhi = np.tile(u0_lower, Np), np.tile(u0_upper, Np)
        up, dn = np.isfinite(hi), np.isfinite(lo)
        used = (up | dn).any(axis=0)
        col = np.cumsum(used) - 1
        ns = int(used.sum())
        rows_up, rows_dn = Gam[up], Gam[dn]
        E_up = np.zeros((rows_up.shape[0], ns))
        E_up[np.arange(rows_up.shape[0]), col[np.nonzero(up)[1]]] = 1.0
        E_dn = np.zeros((rows_dn.shape[0], ns))
        E_dn[np.arange(rows_dn.shape[0]), col[np.nonzero(dn)[1]]] = 1.0
        G = np.block([[rows_up, -E_up], [rows_dn, E_dn]])
        # the range of Gam_a U over the box U0, row by row: centre +- radius (inf where the box
        # is unbounded in a direction the row uses)
        with np.errstate(invalid="ignore"):
            finite = np.isfinite(ulo) & np.isfinite(uhi)
            centre = Gam @ np.where(finite, 0.5 * (ulo + uhi), 0.0)
            half = np.where(finite, 0.5 * (uhi - ulo), np.inf)
            absG = np.abs(Gam)
            radius = np.where(absG > 0, absG * half, 0.0).sum(axis=2)
        return cls(Gam, PhiX, lo, hi, ulo, uhi, bool(soft), used, G, rows_up.shape[0],
                   np.vstack([np.eye(nu), Gam.reshape(-1, nu)]),
                   np.concatenate([ulo, lo.ravel()]), np.concatenate([uhi, hi.ravel()]),
                   centre, radius)

    @property
    def ns(self) -> int:
        """Number of slack columns (those some finite row uses)."""
        return int(self.used.sum())

    def free(self, x: np.ndarray) -> np.ndarray:
        """The predicted states with U = 0, (N, R)."""
        return self.PhiX @ x

    def predict(self, x: np.ndarray, U: np.ndarray) -> np.ndarray:
        """The predicted states X_alpha of every model, (N, R)."""
        return self.PhiX @ x + self.Gam @ U

    def stacked(self, x: np.ndarray, U: np.ndarray) -> np.ndarray:
        """[U; X_1; ...; X_N] = M U + [0; PhiX x] in one product (the plan and every predicted
        state, to compare with ``all_lower``/``all_upper``)."""
        val = self.M @ U
        val[U.size :] += self.PhiX.reshape(-1, x.size) @ x
        return val

    def within(self, val: np.ndarray) -> bool:
        """Whether stacked values (:meth:`stacked`) meet U0 and every state box."""
        return bool((val >= self.all_lower).all() and (val <= self.all_upper).all())

    def feasible(self, x: np.ndarray, U: np.ndarray) -> bool:
        """Whether U lies in U0 and meets every model's box from x without slack."""
        return self.within(self.stacked(x, U))

    def least_slacks(self, x: np.ndarray, U: np.ndarray,
                     free: np.ndarray | None = None) -> np.ndarray:
        """The smallest eps >= 0 (R,) with which the plan U meets every model's box from x
        (``free``: :meth:`free` at x, when the caller has it)."""
        X = (self.free(x) if free is None else free) + self.Gam @ U
        with np.errstate(invalid="ignore"):
            viol = np.fmax(X - self.upper, self.lower - X).max(axis=0)
        return np.clip(np.nan_to_num(viol, nan=0.0, neginf=0.0), 0.0, None)

    def rows(self, free: np.ndarray, sigma: float = 1.0) -> tuple[np.ndarray, np.ndarray]:
        """Right-hand sides of the rows of ``G`` for the free response ``free`` (N, R), divided
        by sigma: the upper rows (upper - free) and the lower rows (lower - free)."""
        up, dn = np.isfinite(self.upper), np.isfinite(self.lower)
        return (self.upper[up] - free[up]) / sigma, (self.lower[dn] - free[dn]) / sigma

    def full_rows(self, x: np.ndarray, sigma: float = 1.0) -> tuple[np.ndarray, np.ndarray]:
        """:meth:`rows` at the state x."""
        return self.rows(self.free(x), sigma)
