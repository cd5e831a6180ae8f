"""The factors of the i2c joint density, one family (over time) per term.

    p(x_0) prod_t p(u_t | x_t) p(z*_t | x_t, u_t, alpha) p(x_{t+1} | x_t, u_t) p(z*_T | x_T, alpha)
    Initial   Control           Cost                       Dynamics              Terminal

Each family holds the T (or one) factors of its term with time-stacked
parameters, so the E-step creates no per-step objects. A family either has an
exact affine form (``affine``, a time-stacked :class:`LinearGaussian`) or
linearises itself statistically at a Gaussian belief with a moment-matching
backend (``linearize``). Either way the result is a linear Gaussian factor
y = H tau + b + N(0, Omega), which :func:`jacobian_factor` turns into a
whitened ``gtsam.JacobianFactor``.
"""

from .control import ControlPriorFactor
from .cost import CostFactor
from .dynamics import DynamicsFactor
from .initial import InitialStateFactor
from .linear import LinearGaussian, jacobian_factor
from .terminal import TerminalFactor

__all__ = [
    "ControlPriorFactor",
    "CostFactor",
    "DynamicsFactor",
    "InitialStateFactor",
    "LinearGaussian",
    "TerminalFactor",
    "jacobian_factor",
]
