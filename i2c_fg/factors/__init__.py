"""The factors of the i2c joint density, one family (over time) per term.

    p(x_0) prod_t p(u_t | x_t) p(z*_t | x_t, u_t, alpha) p(x_{t+1} | x_t, u_t)  p(z*_T | x_T, alpha)
    Initial   Control           Cost (stage)               Dynamics              Cost (terminal)

Each family holds the factors of its term with time-stacked parameters, so the E-step creates no
per-step objects; all follow the protocol of :mod:`i2c_fg.factors.base`.
"""

from .base import FactorFamily, Keys, WhitenedMeasurement, jacobian_factor, to_gtsam
from .control import ControlPriorFactor
from .cost import CostFactor
from .dynamics import DynamicsFactor
from .initial import InitialStateFactor
from .measurement import SensorFactor

__all__ = ["ControlPriorFactor", "CostFactor", "DynamicsFactor", "FactorFamily", "InitialStateFactor", "Keys",
           "SensorFactor",
           "WhitenedMeasurement", "jacobian_factor", "to_gtsam"]
