"""Validation helpers for the public boundary.

Every check raises ``ValueError`` naming the argument, what was expected and
what was received, before any numerical work starts.
"""

from __future__ import annotations

from typing import Any

import numpy as np

from . import kernels

#: Relative tolerance for the symmetry check ``|M - M^T| <= tol * max(1, |M|)``.
SYMMETRY_TOL = 1e-9
#: Relative tolerance below zero tolerated for the smallest eigenvalue of a PSD matrix.
PSD_TOL = 1e-12


def as_float_array(name: str, value: Any) -> np.ndarray:
    """Return ``value`` as a float64 array, or raise naming ``name``."""
    try:
        array = np.array(value, dtype=np.float64)
    except (TypeError, ValueError) as error:
        raise ValueError(f"{name} must be a numeric array, got {type(value).__name__}: {error}") from None
    if not np.all(np.isfinite(array)):
        bad = np.argwhere(~np.isfinite(array))[0]
        raise ValueError(f"{name} must be finite, got {array[tuple(bad)]} at index {tuple(int(i) for i in bad)}")
    return array


def vector(name: str, value: Any, size: int | None = None) -> np.ndarray:
    """A finite 1-D array, of length ``size`` when given."""
    array = as_float_array(name, value)
    if array.ndim != 1 or (size is not None and array.shape[0] != size):
        expected = f"have shape [{size}]" if size is not None else "be a 1-D array"
        raise ValueError(f"{name} must {expected}, got shape {list(array.shape)}")
    return array


def stacked(name: str, value: Any, tail: tuple[int, ...], horizon: int | None) -> np.ndarray:
    """A finite array of shape ``tail`` (constant) or ``[horizon, *tail]`` (time-varying).

    Returns the array broadcast to ``[horizon, *tail]`` when ``horizon`` is given,
    otherwise as passed (``tail`` or ``[T, *tail]``).
    """
    array = as_float_array(name, value)
    tail = tuple(tail)
    if array.shape == tail:
        return np.broadcast_to(array, (horizon, *tail)) if horizon is not None else array
    if array.ndim == len(tail) + 1 and array.shape[1:] == tail and (horizon is None or array.shape[0] == horizon):
        return array
    shape = ", ".join(str(n) for n in tail)
    time = "T" if horizon is None else str(horizon)
    raise ValueError(f"{name} must have shape [{shape}] or [{time}, {shape}], got shape {list(array.shape)}")


def symmetric_psd(name: str, matrix: np.ndarray, definite: bool) -> np.ndarray:
    """Check a (stack of) square matrix is symmetric positive (semi-)definite.

    ``definite=True`` demands strictly positive eigenvalues.
    """
    if matrix.ndim < 2 or matrix.shape[-1] != matrix.shape[-2]:
        raise ValueError(f"{name} must be a square matrix, got shape {list(matrix.shape)}")
    n = matrix.shape[-1]
    if n == 0:
        return matrix
    # one compiled pass: symmetry, and a Cholesky factorisation of each (the eigenvalues only to report)
    scale, asym, factored = kernels.symmetric_definite(
        np.ascontiguousarray(matrix.reshape(-1, n, n), dtype=np.float64), SYMMETRY_TOL)
    if asym > SYMMETRY_TOL * scale:
        raise ValueError(f"{name} must be symmetric, got max |M - M^T| = {asym:.3g}")
    if factored:
        return matrix
    eig_min = float(np.min(np.linalg.eigvalsh(matrix)))
    if definite and eig_min <= 0.0:
        kind = "positive definite"
        raise ValueError(f"{name} must be symmetric {kind}, got min eigenvalue {eig_min:.3g}")
    if not definite and eig_min < -PSD_TOL * scale:
        kind = "positive semi-definite"
        raise ValueError(f"{name} must be symmetric {kind}, got min eigenvalue {eig_min:.3g}")
    return matrix


def positive_int(name: str, value: Any, minimum: int = 1) -> int:
    """An integer ``>= minimum`` (bools rejected)."""
    if isinstance(value, bool) or not isinstance(value, (int, np.integer)):
        raise ValueError(f"{name} must be an integer >= {minimum}, got {value!r}")
    if value < minimum:
        raise ValueError(f"{name} must be an integer >= {minimum}, got {value}")
    return int(value)


def positive_float(name: str, value: Any) -> float:
    """A finite float ``> 0``."""
    try:
        number = float(value)
    except (TypeError, ValueError):
        raise ValueError(f"{name} must be a positive number, got {value!r}") from None
    if not np.isfinite(number) or number <= 0.0:
        raise ValueError(f"{name} must be a finite number > 0, got {value!r}")
    return number
