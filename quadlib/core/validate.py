"""Small validation helpers: every error names the field, the value and what is allowed."""
from __future__ import annotations

import math
from typing import Any

import numpy as np


def positive(name: str, value: Any) -> float:
    """Return ``value`` as a float if it is finite and > 0, else raise ``ValueError``."""
    v = finite_scalar(name, value)
    if v <= 0.0:
        raise ValueError(f"{name} must be > 0, got {value!r}")
    return v


def non_negative(name: str, value: Any) -> float:
    v = finite_scalar(name, value)
    if v < 0.0:
        raise ValueError(f"{name} must be >= 0, got {value!r}")
    return v


def finite_scalar(name: str, value: Any) -> float:
    """Return ``value`` as a float if it is a finite real number (not a bool, string or complex)."""
    if isinstance(value, bool) or not isinstance(value, (int, float, np.integer, np.floating)):
        raise ValueError(f"{name} must be a real number, got {value!r} ({type(value).__name__})")
    v = float(value)
    if not math.isfinite(v):
        raise ValueError(f"{name} must be finite, got {value!r}")
    return v


def in_range(name: str, value: Any, low: float, high: float, unit: str = "") -> float:
    """Return ``value`` as a float if it is finite and ``low <= value <= high``; the error states the range."""
    v = finite_scalar(name, value)
    if not low <= v <= high:
        unit = f" {unit}" if unit else ""
        raise ValueError(f"{name} must lie in [{low:g}, {high:g}]{unit}, got {value!r}")
    return v


def instance_of(name: str, value: Any, cls: type | tuple[type, ...]) -> Any:
    """Return ``value`` if it is a ``cls``, else raise ``ValueError`` naming the field and both types."""
    if not isinstance(value, cls):
        allowed = " or ".join(c.__name__ for c in (cls if isinstance(cls, tuple) else (cls,)))
        raise ValueError(f"{name} must be a {allowed}, got {value!r} ({type(value).__name__})")
    return value


def positive_int(name: str, value: Any, minimum: int = 1) -> int:
    if isinstance(value, bool) or not isinstance(value, (int, np.integer)):
        raise ValueError(f"{name} must be an integer >= {minimum}, got {value!r}")
    if int(value) < minimum:
        raise ValueError(f"{name} must be an integer >= {minimum}, got {value!r}")
    return int(value)


def finite_array(name: str, value: Any, shape: tuple[int, ...] | None = None) -> np.ndarray:
    """Return ``value`` as a float array of the given shape with only finite real entries."""
    try:
        complex_input = np.iscomplexobj(value)  # complex scalars, arrays and lists holding a complex entry
    except (TypeError, ValueError):
        complex_input = False  # ragged or non-numeric: reported below
    if complex_input:
        raise ValueError(f"{name} must be real, got the complex value {value!r}")
    try:
        arr = np.asarray(value, dtype=float)
    except (TypeError, ValueError) as exc:
        raise ValueError(f"{name} must be a numeric array, got {value!r}") from exc
    if shape is not None and arr.shape != shape:
        raise ValueError(f"{name} must have shape {shape}, got shape {arr.shape}")
    if not np.all(np.isfinite(arr)):
        bad = np.argwhere(~np.isfinite(arr))[0]
        raise ValueError(f"{name} must be finite, got {arr[tuple(bad)]!r} at index {tuple(int(i) for i in bad)}")
    return arr


def _symmetric_matrix(name: str, value: Any, n: int, strict: bool) -> np.ndarray:
    arr = finite_array(name, value)
    if arr.ndim == 1:
        arr = np.diag(finite_array(name, arr, (n,)))
    arr = finite_array(name, arr, (n, n))
    if not np.allclose(arr, arr.T, atol=1e-12):
        raise ValueError(f"{name} must be symmetric")
    smallest = np.linalg.eigvalsh(arr).min()
    if (smallest <= 0.0) if strict else (smallest < -1e-12):
        kind = "positive definite" if strict else "positive semi-definite"
        raise ValueError(f"{name} must be {kind}, smallest eigenvalue is {smallest:.3g}")
    return arr


def spd_matrix(name: str, value: Any, n: int) -> np.ndarray:
    """Accept a length-n diagonal or an n-by-n matrix; require symmetric positive definite."""
    return _symmetric_matrix(name, value, n, strict=True)


def psd_matrix(name: str, value: Any, n: int) -> np.ndarray:
    """Like :func:`spd_matrix` but allow zero eigenvalues (e.g. a weight of 0 on a state)."""
    return _symmetric_matrix(name, value, n, strict=False)
