"""Moment-matching backends: moments of y = g(x) under x ~ N(m, P).

Every backend implements the protocol :class:`MomentMatcher`:

    moments(g, m, P, jacobian=None) -> (mu_y [dy], S_y [dy, dy], C_xy [dx, dy])
    rule(d) -> (unit points xi [n, d], mean weights [n], covariance weights [n]) or None

with g batched (g(points [N, dx]) -> [N, dy], called once per use) and jacobian an optional
batched Jacobian of g (a model's own; only backends that differentiate use it). ``rule``
declares a point-set backend (its moments are weighted sums over m + L xi), which lets callers
batch many beliefs into one call of g. A factor turns the moments into a statistical linearisation

    H = C_xy^T P^-1,   b = mu_y - H m,   Omega = S_y - H P H^T

so that y = H x + b + N(0, Omega) reproduces the moments exactly.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from typing import Protocol

import numpy as np

from ..gaussian import LinearGaussian, NotPositiveDefinite, NumericalError, linear_from_moments

Function = Callable[[np.ndarray], np.ndarray]


class MomentMatcher(Protocol):
    """The protocol of inference backends (module docstring)."""

    def moments(self, g: Function, m: np.ndarray, P: np.ndarray,
                jacobian: Function | None = None) -> tuple[np.ndarray, np.ndarray, np.ndarray]: ...

    def rule(self, d: int) -> tuple[np.ndarray, np.ndarray, np.ndarray] | None: ...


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
    if not (callable(getattr(inference, "moments", None)) and callable(getattr(inference, "rule", None))):
        raise ValueError(f"inference must be a name or an object with moments(g, m, P, jacobian=None) and "
                         f"rule(d) methods (the MomentMatcher protocol), got {type(inference).__name__}")
    return inference


def checked_moments(backend: MomentMatcher, g: Function, m: np.ndarray, P: np.ndarray, factor: str, t: int,
                    dim_y: int | None = None,
                    jacobian: Function | None = None) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The backend's (mu_y, S_y, C_xy) of y = g(x) at N(m, P), with g's output shape and finiteness checked.

    factor and t name the factor for error messages; dim_y, when given, is the
    output dimension g must return ([N, dim_y] for N points).
    """
    if backend is None:
        raise ValueError(f"the {factor} factor is nonlinear: choose an inference backend")
    if dim_y is not None:
        g = _shape_checked(g, dim_y)
    try:
        mu_y, S_y, C_xy = backend.moments(g, m, P, jacobian)
    except NumericalError as error:
        raise NumericalError(f"{factor} factor: {error.detail}", time_step=t) from error
    if not math.isfinite(float(mu_y.sum() + S_y.sum() + C_xy.sum())):
        raise NumericalError(f"{factor} factor: non-finite moments", time_step=t)
    return mu_y, S_y, C_xy


def statistical_linearization(backend: MomentMatcher, g: Function, m: np.ndarray, P: np.ndarray, factor: str,
                              t: int, dim_y: int | None = None, jacobian: Function | None = None) -> LinearGaussian:
    """(H, b, Omega) of y = g(x) at N(m, P) from the backend's moments (see module docstring)."""
    mu_y, S_y, C_xy = checked_moments(backend, g, m, P, factor, t, dim_y, jacobian)
    try:
        return linear_from_moments(mu_y, S_y, C_xy, m, P)
    except NotPositiveDefinite:
        raise NumericalError(f"{factor} factor: the belief covariance is not positive definite",
                             time_step=t) from None


def _shape_checked(g: Function, dim_y: int) -> Function:
    def checked(x: np.ndarray) -> np.ndarray:
        y = np.asarray(g(x))
        if y.shape != (x.shape[0], dim_y):
            raise NumericalError(f"function returned shape {list(y.shape)} for {x.shape[0]} points, "
                                 f"expected [{x.shape[0]}, {dim_y}]")
        return y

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
           "names", "register", "resolve", "statistical_linearization"]
