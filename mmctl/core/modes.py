"""Modes of one model: what B reaches, what Q sees, and which unstable modes an input box can stop.

numpy only. The design (:func:`mmctl.core.controller.design`, through
:func:`mmctl.core.riccati.care_of_model`) and the linter (:mod:`mmctl.diagnostics`) call these
functions, so that ``mmctl run`` and ``mmctl validate`` name the same model and mode.

Recoverability of an unstable mode (docs/paper-notes.md, "The linter sees what the run will
meet"): for a left eigenvector w of A (w^T A = lambda w^T), z = w^T x obeys
z' = lambda z + w^T B u exactly, whatever the other modes do. With u in a set U,
d|z|/dt >= Re(lambda) |z| - max_{u in U} |w^T B u|, so when Re(lambda) |z(0)| >= that maximum,
|z| never decreases: x0 cannot be brought back. The condition is necessary (each mode alone; the
modes share the input, so meeting it for every mode does not prove that x0 is recoverable).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

#: relative tolerance (of ||A||_2) above which Re(lambda) counts as unstable
UNSTABLE_RTOL = 1e-9


def psd_sqrt(Q: np.ndarray) -> np.ndarray:
    """A square root H of a symmetric positive semidefinite Q (H^T H = Q)."""
    w, V = np.linalg.eigh(0.5 * (Q + Q.T))
    return (V * np.sqrt(np.clip(w, 0, None))).T


def dedupe(vals: list) -> list:
    """The values of ``vals`` without near repetitions (relative 1e-9), in order."""
    out: list = []
    for v in vals:
        if not any(abs(v - u) <= 1e-9 * max(1.0, abs(v)) for u in out):
            out.append(v)
    return out


def format_eigenvalue(v: complex) -> str:
    """``0.5`` or ``0.1+2j`` (4 significant digits)."""
    v = complex(v)
    return f"{v.real:.4g}" if abs(v.imag) < 1e-12 else f"{v.real:.4g}{v.imag:+.4g}j"


def format_eigenvalues(vals: list) -> str:
    return ", ".join(format_eigenvalue(v) for v in vals)


def unreachable_modes(A: np.ndarray, B: np.ndarray, Q: np.ndarray) -> tuple[list, list]:
    """Eigenvalues of A with Re >= 0 that B cannot reach, and those Q does not see (PBH tests:
    rank [lambda I - A, B] < n, rank [lambda I - A; Q^(1/2)] < n)."""
    n = A.shape[0]
    scale = max(1.0, float(np.linalg.norm(A, 2)))
    ev = np.linalg.eigvals(A)
    Qh = psd_sqrt(Q)
    unreach, unobs = [], []
    for lam in ev:
        if lam.real < -1e-9 * scale:
            continue
        M = lam * np.eye(n) - A
        sv = np.linalg.svd(np.hstack([M, B.astype(complex)]), compute_uv=False)
        if sv[n - 1] <= 1e-8 * max(1.0, sv[0]):
            unreach.append(lam)
        sv = np.linalg.svd(np.vstack([M, Qh.astype(complex)]), compute_uv=False)
        if sv[n - 1] <= 1e-8 * max(1.0, sv[0]):
            unobs.append(lam)
    return dedupe(unreach), dedupe(unobs)


def design_dynamics_name(model: int, sliding: bool) -> str:
    """How messages name the prediction dynamics of model ``model`` (1-based)."""
    if sliding:
        return f"Abar^{model} = (I - B B+) A^{model}"
    return f"A^{model} (no ISM: the plant dynamics)"


def care_failure_detail(A: np.ndarray, B: np.ndarray, Q: np.ndarray, model: int,
                        what: str) -> str:
    """Why the CARE of (A, B, Q) has no stabilising solution, in words: the modes B does not
    reach and those Q does not see (``"; eigenvalue(s) 0.5 of Abar^1 ... not reachable from
    B"``), or "" when neither test finds one."""
    try:
        with np.errstate(all="ignore"):
            unreach, unobs = unreachable_modes(A, B, Q)
    except (np.linalg.LinAlgError, ValueError, ArithmeticError):
        unreach, unobs = [], []
    detail = ""
    if unreach:
        detail += f"; eigenvalue(s) {format_eigenvalues(unreach)} of {what} not reachable from B"
    if unobs:
        detail += (f"; eigenvalue(s) {format_eigenvalues(unobs)} on or right of the imaginary axis "
                   f"not seen by mpc.Q of model {model}")
    return detail


# ------------------------------------------------------------------------------------------
@dataclass(frozen=True)
class UnstableMode:
    """An unstable mode of A: ``eigenvalue`` (Im >= 0: one entry per complex pair) and ``w``
    its unit left eigenvector (w^T A = lambda w^T; complex for a pair), with what the inputs
    can do to z = w^T x.

    A real mode: ``up`` = max_u w^T B u and ``down`` = max_u (-w^T B u), so that z > 0 can be
    decreased iff lambda z < down, and z < 0 increased iff lambda |z| < up (exact for the mode
    alone). A complex pair: up = down = max_u |w^T B u|, and |z| can only decrease while
    Re(lambda) |z| < it (necessary; the rotation mixes the directions). inf when the input set
    is unbounded along w^T B.
    """

    eigenvalue: complex
    w: np.ndarray
    up: float
    down: float

    @property
    def real(self) -> bool:
        return self.eigenvalue.imag == 0

    @property
    def growth(self) -> float:
        """Re(lambda) > 0."""
        return float(self.eigenvalue.real)

    def _z(self, x: np.ndarray) -> complex:
        return complex(self.w @ np.asarray(x, dtype=float))

    def coordinate(self, x: np.ndarray) -> float:
        """|w^T x|, the size of the mode at x."""
        return abs(self._z(x))

    def authority_at(self, x: np.ndarray) -> float:
        """What the inputs can do against the mode at x: ``down`` when w^T x > 0, ``up`` when
        < 0, the smaller at 0 (a complex pair: max |w^T B u|)."""
        z = self._z(x)
        if not self.real or z.real > 0:
            return self.down
        return self.up if z.real < 0 else min(self.up, self.down)

    def radius_at(self, x: np.ndarray) -> float:
        """authority_at(x) / Re(lambda): |w^T x| must stay below it on x's side."""
        return self.authority_at(x) / self.growth

    def recoverable_from(self, x: np.ndarray) -> bool:
        """Re(lambda) |w^T x| < authority_at(x): the necessary condition for bringing the mode
        back (at equality it can only be held). At w^T x = 0 the mode must be holdable there
        (authority >= 0). The one decision ``info`` and ``validate`` print."""
        z = self.coordinate(x)
        if z == 0:
            return self.authority_at(x) >= 0
        return z * self.growth < self.authority_at(x)


def unstable_left_modes(A: np.ndarray) -> list[tuple[complex, np.ndarray]]:
    """The eigenvalues of A with Re > UNSTABLE_RTOL ||A||_2 and their unit left eigenvectors
    (real for a real eigenvalue; one entry, Im lambda > 0, per complex pair)."""
    A = np.asarray(A, dtype=float)
    scale = float(np.linalg.norm(A, 2))
    if scale == 0 or not np.isfinite(scale):
        return []
    lam, W = np.linalg.eig(A.T)  # A^T w = lambda w  <=>  w^T A = lambda w^T
    tol = UNSTABLE_RTOL * scale
    out = []
    for k in range(lam.size):
        lk = complex(lam[k])
        if lk.real <= tol:
            continue
        w = W[:, k]
        if abs(lk.imag) <= tol:
            # a real eigenvalue: remove the arbitrary phase, keep the real vector
            j = int(np.argmax(abs(w)))
            w = (w * np.conj(w[j]) / abs(w[j])).real
            lk = complex(lk.real, 0.0)
        elif lk.imag < 0:
            continue  # its conjugate carries the pair
        w = w / np.linalg.norm(w)
        out.append((lk, w))
    return out


def max_abs_image(c: np.ndarray, lower: np.ndarray, upper: np.ndarray) -> float:
    """max over the box lower <= u <= upper of |c^T u|, c real or complex (m,).

    The image {c^T u} of the box is a zonotope in the complex plane; |.| is largest at one of
    its vertices. The box vertex that maximises Re(e^{-i theta} c^T u) only changes where
    some Re(e^{-i theta} c_i) changes sign, i.e. at theta = arg c_i +- pi/2; one theta inside
    each interval between those angles gives every vertex of the zonotope. Infinite bounds
    along a nonzero c_i give inf.
    """
    c = np.asarray(c, dtype=complex)
    lower = np.asarray(lower, dtype=float)
    upper = np.asarray(upper, dtype=float)
    active = abs(c) > 0
    if not np.any(active):
        return 0.0
    if not (np.all(np.isfinite(lower[active])) and np.all(np.isfinite(upper[active]))):
        return float("inf")
    c, lo, hi = c[active], lower[active], upper[active]
    ang = np.angle(c)
    crit = np.sort(np.mod(np.concatenate([ang + np.pi / 2, ang - np.pi / 2]), 2 * np.pi))
    nxt = np.append(crit[1:], crit[0] + 2 * np.pi)
    thetas = np.append(0.5 * (crit + nxt), 0.0)
    best = 0.0
    for th in thetas:
        a = (np.exp(-1j * th) * c).real
        u = np.where(a > 0, hi, lo)
        best = max(best, float(abs(c @ u)))
    return best


def _box_max(c: np.ndarray, lower: np.ndarray, upper: np.ndarray) -> float:
    """max over the box of c^T u, c real (inf when unbounded along a nonzero c_i)."""
    top = 0.0
    for ci, li, hi in zip(c, lower, upper, strict=True):
        if ci == 0:
            continue
        v = max(ci * li, ci * hi)
        top += v
    return float(top) if np.isfinite(top) else float("inf")


def unstable_modes(A: np.ndarray, B: np.ndarray, lower: np.ndarray, upper: np.ndarray,
                   ball: float = 0.0) -> list[UnstableMode]:
    """The unstable modes of A, with what u in the box [lower, upper] widened by a 2-norm ball
    of radius ``ball`` (the ISM's u1, ||u1|| <= beta_max) can do to them (for a pair,
    max |w^T B (u0 + u1)| <= max_box |w^T B u0| + ball ||[Re; Im] (B^T w)||_2, an upper bound,
    so the necessary condition stays necessary)."""
    lower = np.asarray(lower, dtype=float)
    upper = np.asarray(upper, dtype=float)
    out = []
    for lam, w in unstable_left_modes(A):
        c = np.asarray(B, dtype=float).T @ w
        if lam.imag == 0:
            c = np.real(c)
            extra = ball * float(np.linalg.norm(c))
            up, down = _box_max(c, lower, upper) + extra, _box_max(-c, lower, upper) + extra
        else:
            up = down = max_abs_image(c, lower, upper) + ball * float(
                np.linalg.norm(np.vstack([c.real, np.imag(c)]), 2))
        out.append(UnstableMode(lam, w, up, down))
    return out
