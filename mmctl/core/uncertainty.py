"""The random elements of a run, all drawn from its one seed: noise on the matched disturbance,
a random switching signal, a random mismatch of the simulated models.

Seeds. ``seed`` is the root of a :class:`numpy.random.SeedSequence`; each element draws from
its own child stream, the child of spawn key :data:`STREAMS` [name] (the same stream
``SeedSequence(seed).spawn(3)[i]`` gives), with numpy's default bit generator (PCG64). So
adding or removing one element never changes the draws of another, and the same seed gives
the same draws on every platform numpy supports.

* :class:`NoiseSpec` / :class:`NoiseGenerator`: ``white`` (independent N(0, std^2) at every
  fine step), ``band_limited`` (white noise through the first-order low-pass of cutoff
  ``bandwidth`` Hz, the exact discretisation of an Ornstein-Uhlenbeck process: stationary std
  ``std`` from t = 0, autocorrelation std^2 exp(-2 pi bandwidth |lag|)), ``random_steps``
  (independent uniform values in [-amplitude, amplitude] held on [k dwell, (k+1) dwell)).
  Generated chunk by chunk (memory bounded), the filter state carried from one chunk to the
  next: the signal does not depend on the chunk sizes.
* :class:`RandomSwitching` / :func:`random_schedule`: dwell times uniform in [min, max], the
  next model uniform among ``models`` without the current one.
* :class:`Mismatch` / :func:`perturbed_models`: A^a + E^a with ||E^a||_2 = relative ||A^a||_2.

numpy (and scipy.signal for the filter) only.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Literal

import numpy as np

#: the child stream (spawn key) of each random element; a new element takes the next number
STREAMS = {"noise": 0, "switching": 1, "mismatch": 2}

NoiseKind = Literal["white", "band_limited", "random_steps"]


def stream(seed: int, name: str) -> np.random.Generator:
    """The generator of element ``name`` (a key of :data:`STREAMS`) for ``seed``: PCG64 seeded
    by ``SeedSequence(seed, spawn_key=(STREAMS[name],))``."""
    seq = np.random.SeedSequence(seed, spawn_key=(STREAMS[name],))
    return np.random.Generator(np.random.PCG64(seq))


# ---- noise on the matched disturbance ----------------------------------------------------
@dataclass(frozen=True)
class NoiseSpec:
    """Seeded noise added to every component of the matched disturbance phi.

    Attributes
    ----------
    kind
        ``white``, ``band_limited`` or ``random_steps``.
    std
        (m,) standard deviation of each component (white, band_limited), input unit.
    amplitude
        (m,) half-width of the uniform values (random_steps), input unit.
    bandwidth
        Cutoff (-3 dB) frequency of the first-order low-pass, Hz (band_limited).
    dwell
        Hold time of each value, s (random_steps).
    clip_to_delta
        Clip the applied phi (expression plus noise) radially to the bound gamma ||x|| + delta
        of Assumption A2 at every fine step (done in the kernel).
    """

    kind: NoiseKind
    std: tuple[float, ...] | None = None
    amplitude: tuple[float, ...] | None = None
    bandwidth: float | None = None
    dwell: float | None = None
    clip_to_delta: bool = False

    def stationary_std(self) -> np.ndarray:
        """(m,) the std of the noise of each component: std, or amplitude / sqrt(3)."""
        if self.kind == "random_steps":
            return np.asarray(self.amplitude, dtype=float) / math.sqrt(3.0)
        return np.asarray(self.std, dtype=float)

    def pole(self, tau: float) -> float:
        """a = exp(-2 pi bandwidth tau): the discrete pole of the band-limited filter."""
        return math.exp(-2.0 * math.pi * float(self.bandwidth) * tau)


class NoiseGenerator:
    """The noise of one run, one fine step after the other: :meth:`block` returns the values at
    the next K fine steps (called with consecutive blocks of fine-step times).

    * white: w_j = std e_j, e_j ~ N(0, 1) independent (per component);
    * band_limited: w_j = a w_{j-1} + std sqrt(1 - a^2) e_j with a = exp(-2 pi f_c tau) and
      w_{-1} ~ N(0, std^2): the Ornstein-Uhlenbeck process of corner frequency f_c sampled
      exactly at the fine steps, stationary from the start (E w = 0, E w^2 = std^2,
      E w_j w_{j+k} = std^2 a^|k|);
    * random_steps: w_j = amplitude (2 u_k - 1), u_k ~ U[0, 1) with k = floor(t_j / dwell).

    Draw order (what makes the signal independent of the block sizes): band_limited draws
    w_{-1} (m values) first; then the values of the steps (white, band_limited: m standard
    normals per step, step after step) or of the holds (random_steps: m uniforms per hold,
    hold after hold), in time order.
    """

    def __init__(self, spec: NoiseSpec, m: int, tau: float, rng: np.random.Generator) -> None:
        self.spec = spec
        self.m = m
        self.tau = float(tau)
        self.rng = rng
        self.kind = spec.kind
        if spec.kind == "random_steps":
            self.amplitude = np.broadcast_to(np.asarray(spec.amplitude, dtype=float), (m,)).copy()
            self.dwell = float(spec.dwell)
            self._k = -1  # index of the last hold drawn
            self._value = np.zeros(m)
        else:
            self.std = np.broadcast_to(np.asarray(spec.std, dtype=float), (m,)).copy()
        if spec.kind == "band_limited":
            self.a = spec.pole(self.tau)
            self.b = self.std * math.sqrt(max(0.0, 1.0 - self.a * self.a))
            w_prev = self.std * rng.standard_normal(m)  # w_{-1}, stationary
            self._z = self.a * w_prev  # the filter state: a w_{j-1}

    def block(self, t: np.ndarray) -> np.ndarray:
        """The noise at the next K fine steps.

        Parameters
        ----------
        t
            (K,) their times, s: consecutive fine steps, following those of the last block.

        Returns
        -------
        numpy.ndarray
            (K, m) the noise added to phi at those steps (input unit).
        """
        K = len(t)
        m = self.m
        if self.kind == "white":
            out = self.rng.standard_normal((K, m))
            with np.errstate(over="ignore"):  # a huge std: infinite noise, said by the run
                out *= self.std  # (phi_not_finite)
            return out
        if self.kind == "band_limited":
            from scipy.signal import lfilter  # lazy: scipy is heavy, only this kind needs it

            e = self.rng.standard_normal((K, m))
            out = np.empty((K, m))
            for i in range(m):  # y_j = b e_j + z_{j-1}, z_j = a y_j (direct form II transposed)
                out[:, i], zf = lfilter([self.b[i]], [1.0, -self.a], e[:, i],
                                        zi=[self._z[i]])
                self._z[i] = zf[0]
            return out
        if K == 0:
            return np.zeros((0, m))
        t = np.asarray(t, dtype=float)
        first = int(np.floor(t[0] / self.dwell))
        last = int(np.floor(t[-1] / self.dwell))
        new = last - self._k  # holds not drawn yet: self._k + 1 .. last
        values = np.empty((last - first + 1, m))
        if new > 0:
            u = self.rng.random((new, m))
            drawn = self.amplitude * (2.0 * u - 1.0)
        if first <= self._k:  # the block starts in the hold drawn last
            values[0] = self._value
            if new > 0:
                values[1:] = drawn
        else:
            values[:] = drawn[new - (last - first + 1):]
        if new > 0:
            self._value = drawn[-1].copy()
            self._k = last
        if first == last:
            return np.repeat(values[:1], K, axis=0)
        # the steps of each hold: k_j = floor(t_j / dwell) is non-decreasing, so the holds are
        # runs; their ends are found by bisection on the hold index of t (only at the runs)
        k = np.floor(t / self.dwell).astype(np.int64)
        starts = np.searchsorted(k, np.arange(first, last + 1), side="left")
        counts = np.diff(np.append(starts, K))
        return np.repeat(values, counts, axis=0)


# ---- random switching ------------------------------------------------------------------------
MAX_SWITCHES = 100_000


@dataclass(frozen=True)
class RandomSwitching:
    """A random switching signal alpha(t), drawn when the run is built.

    Attributes
    ----------
    dwell
        (min, max): each dwell time is uniform in [min, max] (s).
    models
        The models it switches among (1-based, distinct, at least two); None: all N.
    first
        The model active from t = 0 (1-based); None: the first entry of ``models``.
    """

    dwell: tuple[float, float]
    models: tuple[int, ...] | None = None
    first: int | None = None


def random_schedule(spec: RandomSwitching, duration: float, N: int,
                    rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
    """A random switching signal alpha(t) of the multi-model (3) on [0, duration).

    Draws, in this order, for each switch: the dwell time d = min + (max - min) u (u uniform in
    [0, 1)), then (if t + d < duration) the next model, uniform among ``spec.models`` without
    the current one (index floor(u' k) of the k candidates, in the order given).

    Parameters
    ----------
    spec
        Dwell bounds, the models (1-based) and the first one.
    duration
        End of the run, s: the last dwell is cut there.
    N
        Number of models (``spec.models`` None: all of 1..N).
    rng
        The switching stream (:func:`stream` (seed, "switching")).

    Returns
    -------
    times, models
        ``models[i]`` (0-based) is active on [times[i], times[i+1]); times[0] = 0.
    """
    lo, hi = float(spec.dwell[0]), float(spec.dwell[1])
    models = list(spec.models) if spec.models is not None else list(range(1, N + 1))
    current = spec.first if spec.first is not None else models[0]
    times = [0.0]
    chosen = [current]
    t = 0.0
    while True:
        t = t + (lo + (hi - lo) * rng.random())
        if t >= duration:
            break
        candidates = [a for a in models if a != current]
        current = candidates[min(int(rng.random() * len(candidates)), len(candidates) - 1)]
        times.append(t)
        chosen.append(current)
    return np.array(times, dtype=float), np.array(chosen, dtype=np.int64) - 1


# ---- model mismatch --------------------------------------------------------------------------
@dataclass(frozen=True)
class Mismatch:
    """The simulated models are A^a + E^a, E^a a random matrix of spectral norm
    ``relative`` ||A^a||_2 (B is not perturbed: the disturbance stays matched)."""

    relative: float


def perturbed_models(A: np.ndarray, relative: float,
                     rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
    """The simulated models A^a + E^a of a mismatch study, E^a = relative ||A^a||_2 G/||G||_2
    with G an n x n matrix of independent standard normals (drawn model after model).

    Parameters
    ----------
    A
        (N, n, n) the controller's models A^a of (3).
    relative
        eps: ||E^a||_2 = eps ||A^a||_2 (to rounding).
    rng
        The mismatch stream (:func:`stream` (seed, "mismatch")).

    Returns
    -------
    A_true
        (N, n, n) the perturbed matrices (B is not perturbed).
    realised
        (N,) ||E^a||_2 / ||A^a||_2 as computed (0 where A^a = 0).
    """
    A = np.asarray(A, dtype=float)
    out = np.empty_like(A)
    realised = np.zeros(A.shape[0])
    for a in range(A.shape[0]):
        G = rng.standard_normal(A.shape[1:])
        na = float(np.linalg.norm(A[a], 2))
        ng = float(np.linalg.norm(G, 2))
        E = G * (relative * na / ng) if ng > 0 else np.zeros_like(G)
        out[a] = A[a] + E
        realised[a] = float(np.linalg.norm(E, 2)) / na if na > 0 else 0.0
    return out, realised


def relative_norms(A_true: np.ndarray, A: np.ndarray) -> np.ndarray:
    """||A_true^a - A^a||_2 / ||A^a||_2 of every model (0 where A^a = 0)."""
    out = np.zeros(A.shape[0])
    for a in range(A.shape[0]):
        na = float(np.linalg.norm(A[a], 2))
        out[a] = float(np.linalg.norm(A_true[a] - A[a], 2)) / na if na > 0 else 0.0
    return out


def seeded_schedule(spec: RandomSwitching, duration: float, N: int,
                    seed: int) -> tuple[np.ndarray, np.ndarray]:
    """:func:`random_schedule` drawn from the ``switching`` stream of ``seed``: the schedule of
    ``switching.random`` (one definition: the builder and the deprecated Config names)."""
    return random_schedule(spec, duration, N, stream(seed, "switching"))


def simulated_models(A: np.ndarray, seed: int | None, relative: float | None = None,
                     given: np.ndarray | None = None
                     ) -> tuple[np.ndarray | None, np.ndarray | None]:
    """The simulated models of a mismatch study and their relative distances to ``A``:
    drawn from the ``mismatch`` stream of ``seed`` (``plant.mismatch.relative``), or ``given``
    (``plant.true_A``), or (None, None) when the plant is the controller's models."""
    if relative is not None:
        return perturbed_models(A, relative, stream(seed, "mismatch"))
    if given is not None:
        return given, relative_norms(given, A)
    return None, None
