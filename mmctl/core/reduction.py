"""Extended multi-model systems: the full nN form (14)-(16) and the reduced form (17)-(22).

Both forms are described by one :class:`ExtendedModel`: a stacked linear system
z' = Ae z + Be u0 and, for each model alpha, a selection E_alpha that picks that model's own
coordinates w^alpha = E_alpha z out of the stack, and a map C_alpha back to its state
x^alpha = C_alpha w^alpha. In the full form w^alpha = x^alpha; in the reduced form
w^alpha = z^alpha = T x^alpha = [z1^alpha; z2] with z2 shared by all models.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.linalg import block_diag, null_space

from mmctl.core.settings import Formulation


def transformation(B: np.ndarray, Bplus: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """T = [B_perp; B+] of eq. (17) and its inverse.

    B_perp has orthonormal rows spanning the left null space of B (B_perp B = 0). With the
    Moore-Penrose B+, T^{-1} = [B_perp^T, B]; it is computed by a solve so that any left
    inverse works.
    """
    Bperp = null_space(B.T).T
    T = np.vstack([Bperp, Bplus])
    Tinv = np.linalg.solve(T, np.eye(T.shape[0]))
    return T, Tinv


@dataclass(frozen=True)
class ExtendedModel:
    """Stacked prediction model of the multi-model on its sliding mode.

    Attributes
    ----------
    formulation
        ``"reduced"`` ((n-m)N+m states, eq. (20)) or ``"full"`` (nN states, eq. (14)).
    Ae, Be
        Continuous-time stacked matrices.
    E
        Array (N, n, ne): w^alpha = E[alpha] z.
    C
        Array (N, n, n): x^alpha = C[alpha] w^alpha (T^{-1} in the reduced form, I in the full).
    Aw, Bw
        Per-model continuous matrices in w-coordinates: Atilde^alpha = T Abar^alpha T^{-1} and
        Btilde = T B = [0; I] (reduced), or Abar^alpha and B (full).
    """

    formulation: Formulation
    Ae: np.ndarray
    Be: np.ndarray
    E: np.ndarray
    C: np.ndarray
    Aw: np.ndarray
    Bw: np.ndarray

    @property
    def ne(self) -> int:
        """Dimension of the stacked state."""
        return self.Ae.shape[0]

    @property
    def N(self) -> int:
        return self.E.shape[0]

    def from_state(self, x: np.ndarray) -> np.ndarray:
        """Stacked state of N copies of the measured x (all models start at x(t_k))."""
        Cinv = np.linalg.inv(self.C[0])
        w = Cinv @ x
        z = np.zeros(self.ne)
        for Ea in self.E:
            z += Ea.T @ w
        # shared coordinates were added N times in the reduced form: rescale them
        counts = self.E.sum(axis=(0, 1))
        return z / np.maximum(counts, 1)

    def transform_weight(self, W: np.ndarray, alpha: int) -> np.ndarray:
        """A state weight on x^alpha expressed on w^alpha: C^T W C (e.g. Qtilde, Ptilde)."""
        Ca = self.C[alpha]
        return Ca.T @ W @ Ca

    def transform_cross(self, S: np.ndarray, alpha: int) -> np.ndarray:
        """A cross weight on (x^alpha, u0) expressed on w^alpha: C^T S (Stilde)."""
        return self.C[alpha].T @ S

    def stack(self, weights: np.ndarray, mu: np.ndarray) -> np.ndarray:
        """mu-weighted stacked state weight sum_alpha mu_alpha E^T W^alpha E (Ptilde(mu) of (22))."""
        return np.einsum("a,aji,ajk,akl->il", mu, self.E, weights, self.E)

    def stack_cross(self, weights: np.ndarray, mu: np.ndarray) -> np.ndarray:
        """mu-weighted stacked cross weight sum_alpha mu_alpha E^T S^alpha (Stilde(mu) of (22))."""
        return np.einsum("a,aji,ajk->ik", mu, self.E, weights)


def reduced_model(Abar: np.ndarray, B: np.ndarray, Bplus: np.ndarray) -> ExtendedModel:
    """Reduced extended system (20): z = [z1^1; ...; z1^N; z2], (n-m)N + m states.

    Each model in z-coordinates is z^alpha' = Atilde^alpha z^alpha + Btilde u0 with
    Atilde^alpha = T Abar^alpha T^{-1} = [[A11, A12], [0, 0]] and Btilde = [0; I] (eq. (19)).
    """
    N, n, _ = Abar.shape
    m = B.shape[1]
    r = n - m
    T, Tinv = transformation(B, Bplus)
    Aw = np.einsum("ij,ajk,kl->ail", T, Abar, Tinv)
    Bw = T @ B
    ne = r * N + m
    Ae = np.zeros((ne, ne))
    E = np.zeros((N, n, ne))
    for a in range(N):
        rows = slice(a * r, (a + 1) * r)
        Ae[rows, rows] = Aw[a, :r, :r]
        Ae[rows, r * N :] = Aw[a, :r, r:]
        E[a, :r, rows] = np.eye(r)
        E[a, r:, r * N :] = np.eye(m)
    Be = np.zeros((ne, m))
    Be[r * N :, :] = np.eye(m)
    C = np.repeat(Tinv[None], N, axis=0)
    return ExtendedModel("reduced", Ae, Be, E, C, Aw, Bw)


def full_model(Abar: np.ndarray, B: np.ndarray) -> ExtendedModel:
    """Full extended system (14): x = [x^1; ...; x^N], A = diag(Abar^alpha), B = col(B)."""
    N, n, _ = Abar.shape
    Ae = block_diag(*Abar)
    Be = np.vstack([B] * N)
    E = np.zeros((N, n, n * N))
    for a in range(N):
        E[a, :, a * n : (a + 1) * n] = np.eye(n)
    C = np.repeat(np.eye(n)[None], N, axis=0)
    return ExtendedModel("full", Ae, Be, E, C, Abar.copy(), B.copy())


def extended_model(
    formulation: Formulation, Abar: np.ndarray, B: np.ndarray, Bplus: np.ndarray
) -> ExtendedModel:
    """Build the reduced or the full extended system."""
    if formulation == "reduced":
        return reduced_model(Abar, B, Bplus)
    return full_model(Abar, B)
