"""Config values to arrays: numbers, vectors, weights and boxes, each checked with an error
that names its key (:class:`~mmctl.errors.ConfigError`)."""

from __future__ import annotations

from typing import Any

import numpy as np

from mmctl.config.schema import key_path
from mmctl.errors import ConfigError
from mmctl.fields import as_array

__all__ = ["as_array", "as_box", "as_boxes", "as_vector", "as_weights", "is_regular"]


def as_vector(value: Any, size: int, key: str) -> np.ndarray:
    arr = as_array(value, key)
    if arr.shape != (size,):
        raise ConfigError(key, f"a list of {size} numbers", f"shape {arr.shape}")
    return arr


def as_weights(value: Any, N: int, k: int, key: str, definite: bool) -> np.ndarray:
    """One weight for every model, or one per model -> (N, k, k).

    One weight: a scalar (times I), a flat list of k numbers (always the diagonal) or a k x k
    matrix. Per model: ``{per_model: [W1, ..., WN]}``, each item one weight, or (unambiguous,
    kept as a shorthand) a list of N k x k matrices. A flat list is never per-model.
    """
    forms = (f"a scalar, a diagonal (a list of {k} numbers), a {k} x {k} matrix, or one weight "
             f"per model as {{per_model: [W1, ..., WN]}} with N = {N} (each a scalar, a diagonal "
             "or a matrix)")

    def one(v: Any, sub: str) -> np.ndarray:
        if isinstance(v, list) and not is_regular(v):
            raise ConfigError(sub, forms, "a list mixing numbers and lists")
        arr = as_array(v, sub)
        if arr.ndim == 0:
            W = float(arr) * np.eye(k)
        elif arr.ndim == 1:
            if arr.shape != (k,):
                raise ConfigError(sub, f"a diagonal: a list of {k} numbers (a flat list is always "
                                  "the diagonal; one weight per model is written {per_model: "
                                  f"[W1, ..., WN]}} with N = {N})", f"a list of {arr.shape[0]}")
            W = np.diag(arr)
        elif arr.shape == (k, k):
            W = arr
        else:
            raise ConfigError(sub, forms, f"shape {arr.shape}")
        if not np.allclose(W, W.T, rtol=1e-10, atol=1e-12):
            raise ConfigError(sub, "a symmetric matrix", v)
        try:
            with np.errstate(all="ignore"):
                eig = np.linalg.eigvalsh(0.5 * (W + W.T))
        except np.linalg.LinAlgError:
            raise ConfigError(sub, "a matrix of moderate finite numbers", v) from None
        if not np.all(np.isfinite(eig)):
            raise ConfigError(sub, "a matrix of moderate finite numbers", v)
        if definite and eig.min() <= 0:
            raise ConfigError(sub, "a positive definite matrix", f"smallest eigenvalue {eig.min():g}")
        if not definite and eig.min() < -1e-12 * max(1.0, abs(eig).max()):
            raise ConfigError(sub, "a positive semidefinite matrix",
                              f"smallest eigenvalue {eig.min():g}")
        return 0.5 * (W + W.T)

    if isinstance(value, dict):
        items = value.get("per_model")
        if set(value) != {"per_model"}:
            raise ConfigError(key, forms, f"a mapping with keys {sorted(map(str, value))}")
        if not isinstance(items, list) or len(items) != N:
            got = f"a list of {len(items)}" if isinstance(items, list) else items
            raise ConfigError(f"{key}.per_model", f"a list of N = {N} weights (each a scalar, a "
                              f"diagonal of {k} numbers or a {k} x {k} matrix)", got)
        return np.stack([one(v, f"{key}.per_model[{i}]") for i, v in enumerate(items)])
    if isinstance(value, list) and is_regular(value) and np.ndim(np.array(value, dtype=float)) == 3:
        if len(value) != N:  # a list of matrices can only mean one per model
            raise ConfigError(key, f"one {k} x {k} matrix per model (N = {N}), or {forms}",
                              f"a list of {len(value)} matrices")
        return np.stack([one(v, f"{key}[{i}]") for i, v in enumerate(value)])
    W = one(value, key)
    return np.repeat(W[None], N, axis=0)


def is_regular(value: Any) -> bool:
    try:
        np.array(value, dtype=float)
    except (ValueError, TypeError, OverflowError):
        return False
    return True


def as_boxes(value: Any, N: int, k: int, key: str, per_model: bool = True):
    """None, one {lower, upper} box, or (if per_model) a list of N boxes -> (N, k) arrays."""
    if value is None:
        return np.full((N, k), -np.inf), np.full((N, k), np.inf)
    if isinstance(value, dict):
        lo, hi = as_box(value, k, key)
        return np.repeat(lo[None], N, axis=0), np.repeat(hi[None], N, axis=0)
    if per_model and isinstance(value, list):
        if len(value) != N:
            raise ConfigError(key, f"one box or a list of N = {N} boxes", f"a list of {len(value)}")
        pairs = [as_box(v, k, f"{key}[{i}]") for i, v in enumerate(value)]
        return np.stack([p[0] for p in pairs]), np.stack([p[1] for p in pairs])
    what = "a mapping {lower: [...], upper: [...]}" + (" or a list of N of them" if per_model else "")
    raise ConfigError(key, what, value)


def as_box(value: Any, k: int, key: str) -> tuple[np.ndarray, np.ndarray]:
    if not isinstance(value, dict):
        raise ConfigError(key, "a mapping {lower: [...], upper: [...]}", value)
    extra = set(value) - {"lower", "upper"}
    if extra:
        raise ConfigError(f"{key}.{key_path((sorted(map(str, extra))[0],))}",
                          "only the keys lower and upper", None)
    out = []
    for side, default in (("lower", -np.inf), ("upper", np.inf)):
        v = value.get(side)
        sub = f"{key}.{side}"
        if v is None:
            out.append(np.full(k, default))
            continue
        try:
            arr = np.array(v, dtype=float)
        except (ValueError, TypeError, OverflowError):
            raise ConfigError(sub, f"a number or a list of {k} numbers", v) from None
        if arr.ndim == 0:
            arr = np.full(k, float(arr))
        if arr.shape != (k,):
            raise ConfigError(sub, f"a number or a list of {k} numbers", f"shape {arr.shape}")
        if np.any(np.isnan(arr)):
            raise ConfigError(sub, "numbers (not NaN; .inf is allowed)", v)
        if side == "lower" and np.any(arr == np.inf):
            raise ConfigError(sub, "a lower bound below +inf (-.inf means none)", v)
        if side == "upper" and np.any(arr == -np.inf):
            raise ConfigError(sub, "an upper bound above -inf (.inf means none)", v)
        out.append(arr)
    lo, hi = out
    bad = np.nonzero(lo > hi)[0]
    if bad.size:
        i = int(bad[0])
        raise ConfigError(f"{key}.lower[{i}]", f"lower <= upper ({hi[i]:g})", float(lo[i]))
    return lo, hi
