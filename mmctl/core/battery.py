"""Seeded random well-posed multi-model regulators, for tests, benchmarks and studies.

:func:`random_config` returns a config mapping (the YAML layout) for a random switched linear
multi-model (3) with a full-rank B, weights, boxes and a simulation that runs the loop to the
origin. "Well-posed" means: every CARE of (13) has a stabilising solution, x0 lies inside
every model's state box (or the box is absent), and U0 is a non-degenerate box that contains
0 in its interior. Bounds are drawn binding or not: a ``binding`` system gets a state box
close to x0 and a tight input box, so that both are active in the first samples.

:func:`battery` is a list of such systems over a grid of (n, m, N, Np, ISM on/off, binding),
each reproducible from its seed.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from mmctl.core.ism import proposition2_gain
from mmctl.core.models import MultiModel


@dataclass(frozen=True)
class SystemSpec:
    """What :func:`random_config` draws: sizes, horizon, ISM on/off, binding bounds, seed."""

    n: int
    m: int
    N: int
    Np: int
    ism: bool
    binding: bool
    seed: int

    @property
    def label(self) -> str:
        return (f"n{self.n}m{self.m}N{self.N}Np{self.Np}-{'ism' if self.ism else 'noism'}-"
                f"{'bind' if self.binding else 'free'}-s{self.seed}")


def random_multimodel(rng: np.random.Generator, n: int, m: int, N: int,
                      unstable: float = 0.0) -> tuple[np.ndarray, np.ndarray]:
    """N random n x n matrices A^alpha and a random full-rank n x m B.

    Each A^alpha = M - (||M||_2 + 0.2 - unstable) I with M standard normal: for ``unstable``
    = 0 its symmetric part is negative definite, so every compression B_perp A B_perp^T is
    Hurwitz and (Abar, B) is stabilisable; ``unstable`` > 0 shifts the spectrum right.
    """
    A = []
    for _ in range(N):
        M = rng.standard_normal((n, n))
        A.append(M - (np.linalg.norm(M, 2) + 0.2 - unstable) * np.eye(n))
    B = rng.standard_normal((n, m))
    return np.array(A), B


def random_config(spec: SystemSpec, duration_samples: int = 60, Ts: float | None = None) -> dict:
    """A config mapping for the random system ``spec`` (see the module docstring).

    The simulation lasts ``duration_samples`` samples of Ts; the fine step is Ts/50. With the
    ISM on, the matched disturbance is a sum of two sines of amplitude 0.05 each, the ISM gain
    covers Proposition 2 with a 20 % margin and beta_max is large enough for beta(x0).
    """
    rng = np.random.default_rng(spec.seed)
    n, m, N = spec.n, spec.m, spec.N
    A, B = random_multimodel(rng, n, m, N, unstable=float(rng.uniform(0.0, 0.3)))
    Ts = float(Ts if Ts is not None else rng.choice([0.1, 0.2, 0.5]))
    x0 = rng.uniform(-1.0, 1.0, n)
    x0 *= 1.0 / max(np.abs(x0).max(), 1e-3)
    d: dict = {
        "name": spec.label,
        "seed": spec.seed,
        "plant": {"kind": "linear", "A": A.tolist(), "B": B.tolist()},
        "x0": x0.tolist(),
        "controller": {"kind": "ism_minmax" if spec.ism else "minmax"},
        "mpc": {"Np": spec.Np, "Ts": Ts, "Q": 1.0, "R": float(rng.choice([0.01, 0.1, 1.0]))},
        "simulation": {"duration": duration_samples * Ts, "step": Ts / 50,
                       "record_every": 5},
    }
    mp = d["mpc"]
    if spec.binding:
        # a state box just outside x0 in one direction, per model, and a tight input box
        margin = rng.uniform(0.05, 0.3, (N, n))
        upper = np.where(x0 > 0, x0 + margin, 2.0 + margin)
        lower = np.where(x0 < 0, x0 - margin, -2.0 - margin)
        mp["x_bounds"] = [{"lower": lower[a].tolist(), "upper": upper[a].tolist()}
                          for a in range(N)]
        u_hi = float(rng.uniform(0.5, 2.0))
    else:
        mp["x_bounds"] = {"lower": [-100.0] * n, "upper": [100.0] * n}
        u_hi = 100.0
    if spec.ism:
        gain = 1.2 * proposition2_gain(MultiModel(A, B))
        offset = 0.12
        beta_max = float(gain * np.linalg.norm(x0) * 1.1 + offset)
        d["ism"] = {"enabled": True, "gain": float(gain), "offset": offset, "beta_max": beta_max}
        w = rng.uniform(1.0, 5.0, (m, 2))
        d["disturbance"] = {
            "expr": [f"0.05*sin({w[i, 0]:.4f}*t) + 0.05*cos({w[i, 1]:.4f}*t + 0.3)"
                     for i in range(m)],
            "gamma": 0.0, "delta": 0.1,
        }
        u_hi += beta_max
    mp["u_bounds"] = {"lower": [-u_hi] * m, "upper": [u_hi] * m}
    return d


GRID = (
    # (n, m, N, Np)
    (2, 1, 2, 3), (3, 1, 3, 6), (4, 2, 2, 6), (4, 2, 4, 10), (5, 2, 3, 8),
    (6, 2, 4, 8), (6, 2, 4, 10), (6, 3, 5, 12), (3, 2, 2, 4), (5, 1, 5, 5),
)


def battery(seed: int = 0, size: int | None = None) -> list[SystemSpec]:
    """The seeded battery: each size of :data:`GRID` with the ISM on and off, bounds binding
    and not (40 systems), or the first ``size`` of a seeded shuffle of them."""
    specs = []
    k = 0
    for n, m, N, Np in GRID:
        for ism in (True, False):
            for binding in (False, True):
                specs.append(SystemSpec(n, m, N, Np, ism, binding, seed * 1000 + k))
                k += 1
    if size is not None:
        order = np.random.default_rng(seed).permutation(len(specs))
        specs = [specs[i] for i in order[:size]]
    return specs
