"""Validation helpers whose errors name the bad argument."""

from __future__ import annotations

import math

import numpy as np
from numpy.typing import ArrayLike, NDArray


def finite_matrix(name: str, value: ArrayLike, *, shape: tuple[int | None, ...] | None = None) -> NDArray[np.float64]:
    """Return ``value`` as a float 2-D array, or raise naming ``name``.

    Parameters
    ----------
    name : str
        Name of the matrix, used in the error message (e.g. ``"A[1]"``).
    value : array_like
        The matrix.
    shape : tuple of int or None, optional
        Required shape; ``None`` entries match any size.
    """
    try:
        arr = np.array(value, dtype=float, ndmin=2)
    except (TypeError, ValueError) as exc:
        raise ValueError(f"{name} is not a numeric matrix: {exc}") from None
    if arr.ndim != 2:
        raise ValueError(f"{name} must be 2-D, got shape {arr.shape}")
    if not np.all(np.isfinite(arr)):
        raise ValueError(f"{name} contains NaN or infinity")
    if shape is not None:
        for axis, want in enumerate(shape):
            if want is not None and arr.shape[axis] != want:
                raise ValueError(f"{name} must have shape {shape}, got {arr.shape}")
    return arr


def positive(name: str, value: float) -> float:
    """Return ``value`` as a float if it is finite and > 0, else raise naming ``name``."""
    try:
        x = float(value)
    except (TypeError, ValueError):
        raise ValueError(f"{name} must be a number, got {value!r}") from None
    if not math.isfinite(x) or x <= 0.0:
        raise ValueError(f"{name} must be a positive finite number, got {value!r}")
    return x
