"""Moment-matching backends: moments of y = g(x) under x ~ N(m, P).

Every backend implements one method,

    moments(g, m, P) -> (mu_y [dy], S_y [dy, dy], C_xy [dx, dy])

with g batched (g(points [N, dx]) -> [N, dy], called once per use). A factor
turns these moments into a statistical linearisation

    H = C_xy^T P^-1,   b = mu_y - H m,   Omega = S_y - H P H^T

so that y = H x + b + N(0, Omega) reproduces the moments exactly.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from typing import Protocol

import numpy as np

from ..factors.linear import LinearGaussian
from ..gaussian import NotPositiveDefinite, NumericalError, psd_solve, psd_solve_batched, symmetrize


class MomentMatcher(Protocol):
    """The protocol of inference backends."""

    def moments(self, g: Callable[[np.ndarray], np.ndarray], m: np.ndarray,
                P: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]: ...


_REGISTRY: dict[str, Callable[[], MomentMatcher]] = {}


def register(name: str, factory: Callable[[], MomentMatcher]) -> None:
    """Make ``name`` select ``factory()`` wherever an inference backend is expected."""
    _REGISTRY[name] = factory


def names() -> list[str]:
    """The registered backend names."""
    return sorted(_REGISTRY)


def resolve(inference: str | MomentMatcher) -> MomentMatcher:
    """A backend from a registered name or any object with a ``moments`` method."""
    if isinstance(inference, str):
        if inference not in _REGISTRY:
            raise ValueError(f"inference must be one of {sorted(_REGISTRY)} or a backend object, got {inference!r}")
        return _REGISTRY[inference]()
    if not callable(getattr(inference, "moments", None)):
        raise ValueError(f"inference must be a name or an object with a moments(g, m, P) method, "
                         f"got {type(inference).__name__}")
    return inference


def checked_moments(backend: MomentMatcher, g: Callable[[np.ndarray], np.ndarray], m: np.ndarray, P: np.ndarray,
                    factor: str, t: int, dim_y: int | None = None) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The backend's (mu_y, S_y, C_xy) of y = g(x) at N(m, P), with g's output shape and finiteness checked.

    factor and t name the factor for error messages; dim_y, when given, is the
    output dimension g must return ([N, dim_y] for N points).
    """
    if backend is None:
        raise ValueError(f"the {factor} factor is nonlinear: choose an inference backend")
    if dim_y is not None:
        g = _shape_checked(g, dim_y)
    try:
        mu_y, S_y, C_xy = backend.moments(g, m, P)
    except NumericalError as error:
        raise NumericalError(f"{factor} factor: {error.detail}", time_step=t) from error
    if not math.isfinite(float(mu_y.sum() + S_y.sum() + C_xy.sum())):
        raise NumericalError(f"{factor} factor: non-finite moments", time_step=t)
    return mu_y, S_y, C_xy


def linear_from_moments(mu_y: np.ndarray, S_y: np.ndarray, C_xy: np.ndarray, m: np.ndarray, P: np.ndarray,
                        factor: str = "factor") -> LinearGaussian:
    """H = C_xy^T P^-1, b = mu_y - H m, Omega = S_y - H P H^T, for one step or a stack over time.

    mu_y [..., dy], S_y [..., dy, dy], C_xy [..., dx, dy], m [..., dx], P [..., dx, dx].
    """
    try:
        if P.ndim == 2:
            HT = psd_solve(P, C_xy)
        else:
            HT = psd_solve_batched(P, C_xy)
    except NotPositiveDefinite as error:
        raise NumericalError(f"{factor} factor: the belief covariance is not positive definite",
                             time_step=getattr(error, "index", None)) from None
    H = np.ascontiguousarray(np.swapaxes(HT, -1, -2))
    Omega = symmetrize(S_y - H @ C_xy)  # H P H^T = C_xy^T P^-1 C_xy = H C_xy
    return LinearGaussian(H, mu_y - np.einsum("...ij,...j->...i", H, m), Omega)


def statistical_linearization(backend: MomentMatcher, g: Callable[[np.ndarray], np.ndarray], m: np.ndarray,
                              P: np.ndarray, factor: str, t: int, dim_y: int | None = None) -> LinearGaussian:
    """(H, b, Omega) of y = g(x) at N(m, P) from the backend's moments (see module docstring)."""
    mu_y, S_y, C_xy = checked_moments(backend, g, m, P, factor, t, dim_y)
    try:
        return linear_from_moments(mu_y, S_y, C_xy, m, P, factor)
    except NumericalError as error:
        raise NumericalError(error.detail, time_step=t) from None


def _shape_checked(g: Callable[[np.ndarray], np.ndarray], dim_y: int) -> Callable[[np.ndarray], np.ndarray]:
    def checked(x: np.ndarray) -> np.ndarray:
        y = np.asarray(g(x))
        if y.shape != (x.shape[0], dim_y):
            raise NumericalError(f"function returned shape {list(y.shape)} for {x.shape[0]} points, "
                                 f"expected [{x.shape[0]}, {dim_y}]")
        return y

    checked.jacobian = getattr(g, "jacobian", None)
    return checked

from .cubature import Cubature  # noqa: E402
from .gauss_hermite import GaussHermite  # noqa: E402
from .linearize import Linearize  # noqa: E402
from .monte_carlo import MonteCarlo  # noqa: E402
from .unscented import Unscented  # noqa: E402

register("linearize", Linearize)
register("cubature", Cubature)
register("unscented", Unscented)
register("gauss_hermite", GaussHermite)
register("monte_carlo", MonteCarlo)

__all__ = ["Cubature", "GaussHermite", "Linearize", "MomentMatcher", "MonteCarlo", "Unscented", "checked_moments",
           "linear_from_moments", "names", "register", "resolve", "statistical_linearization"]
