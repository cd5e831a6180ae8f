"""Sensor factors p(y_t | x_t) = N(y_t; g(x_t), Sigma_zeta): measurements of the state at past steps.

In a receding-horizon window the steps before the current one carry the applied actions and the
sensor's readings; the forward sweep over them is the (cubature, or any backend's) Kalman filter, and its
message into the current state X(t) is the state estimate that the plan's steps after it take as their
prior. These factors are measurements of known values (the readings) like the costs, but not costs:
their likelihood does not enter alpha's update or the expected cost.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from typing import ClassVar

import numpy as np
from gtsam.symbol_shorthand import X

from .. import _checks
from ..gaussian import LinearGaussian
from ..inference import checked_moments, statistical_linearization
from ..problem import MeasurementModel
from .base import Keys, affine_at, step_index


@dataclass(frozen=True)
class SensorFactor:
    """Readings y [S, dy] of a sensor at ``steps`` (S of them).

    g: batched g(x [N, dx]) -> [N, dy] (None with ``affine``); noise_cov: Sigma_zeta [dy, dy] SPD;
    jacobian: optional dg/dx; affine: the exact linear form (H = C, b = 0, Omega = 0) of a linear sensor.
    """

    readings: np.ndarray
    steps: tuple[int, ...]
    noise_cov: np.ndarray
    g: Callable[[np.ndarray], np.ndarray] | None
    jacobian: Callable[[np.ndarray], np.ndarray] | None
    affine: LinearGaussian | None
    kind: ClassVar[str] = "measurement"
    is_cost: ClassVar[bool] = False
    on_state: ClassVar[bool] = True
    compiled: ClassVar[None] = None
    name: ClassVar[str] = "sensor"

    @classmethod
    def from_sensor(cls, sensor: MeasurementModel, steps, readings) -> SensorFactor:
        """Readings [S, dy] of a task's MeasurementModel at the steps (nonlinear: moment-matched)."""
        steps, readings = _steps_and_readings(steps, readings, sensor.dim_y)
        return cls(readings, steps, sensor.noise_cov, sensor.g, sensor.jacobian, None)

    @classmethod
    def linear(cls, C: np.ndarray, noise_cov: np.ndarray, steps, readings) -> SensorFactor:
        """A linear sensor y = C x + zeta, exact: C [dy, dx], noise_cov [dy, dy] SPD."""
        C = _checks.as_float_array("C", C)
        if C.ndim != 2:
            raise ValueError(f"C must have shape [dy, dx], got shape {list(C.shape)}")
        noise = _checks.as_float_array("noise_cov", noise_cov)
        if noise.shape != (C.shape[0], C.shape[0]):
            raise ValueError(f"noise_cov must have shape [{C.shape[0]}, {C.shape[0]}], got {list(noise.shape)}")
        _checks.symmetric_psd("noise_cov", noise, definite=True)
        steps, readings = _steps_and_readings(steps, readings, C.shape[0])
        S, dy = readings.shape
        affine = LinearGaussian(np.broadcast_to(C, (S, *C.shape)), np.zeros((S, dy)), np.zeros((S, dy, dy)))
        return cls(readings, steps, noise, None, None, affine)

    def keys(self, t: int) -> Keys:
        return Keys((X(t),), None)

    def target(self, t: int) -> np.ndarray:
        return self.readings[step_index(self, t)]

    def noise(self, t: int, alpha: float) -> np.ndarray:
        """Sigma_zeta: a sensor's noise does not scale with the cost's inverse temperature."""
        return self.noise_cov

    def moments(self, t: int, mean: np.ndarray, cov: np.ndarray, backend):
        return checked_moments(backend, self.g, mean, cov, self.name, t, self.readings.shape[1], self.jacobian)

    def linear_at(self, t: int, mean: np.ndarray, cov: np.ndarray, backend) -> LinearGaussian:
        if self.affine is not None:
            return affine_at(self, t)
        return statistical_linearization(backend, self.g, mean, cov, self.name, t, self.readings.shape[1],
                                         self.jacobian)


def _steps_and_readings(steps, readings, dim_y: int) -> tuple[tuple[int, ...], np.ndarray]:
    steps = tuple(int(t) for t in steps)
    if not steps or list(steps) != list(range(steps[0], steps[0] + len(steps))) or steps[0] < 0:
        raise ValueError(f"steps must be consecutive non-negative time steps, got {steps}")
    readings = _checks.as_float_array("readings", readings)
    if readings.shape != (len(steps), dim_y):
        raise ValueError(f"readings must have shape [{len(steps)}, {dim_y}], got shape {list(readings.shape)}")
    return steps, readings
