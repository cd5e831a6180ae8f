"""i2c_fg: stochastic optimal control as approximate Bayesian input inference, on a GTSAM factor graph.

    import i2c_fg as i2c
    result = i2c.I2C(i2c.tasks.make("linear")).fit()
"""

from . import baselines, inference, tasks
from .covariance import FixedBeta, HarmonicBeta, LinearBeta, closed_loop, control_energy, kl_gaussian
from .em import (
                 ALPHA_MAX,
                 I2C,
                 CalibratedAlpha,
                 ClosedFormAlpha,
                 FixedAlpha,
                 History,
                 I2CResult,
                 RatioLimitedAlpha,
                 closed_form_alpha,
)
from .estep import Posterior, estep
from .evaluate import Evaluation, evaluate
from .gaussian import Gaussian, LinearGaussian, NotPositiveDefinite, NumericalError
from .graph import ControlGraph, Linearization
from .inference import Cubature, GaussHermite, Linearize, MonteCarlo, Unscented
from .lqr import LQRSolution, solve_lqr, task_lqr
from .mpc import MPC
from .multistart import Starts
from .policy import ExpertPolicy, LinearGaussianPolicy
from .problem import FunctionDynamics, LinearDynamics, MeasurementModel, QuadraticCost, Settings, Task

__version__ = "0.1.0"

__all__ = [
    "ALPHA_MAX", "LinearGaussian", "MeasurementModel", "Settings", "baselines", "FixedBeta", "HarmonicBeta",
    "LinearBeta", "MPC", "closed_loop", "control_energy", "kl_gaussian",
    "CalibratedAlpha", "closed_form_alpha", "ClosedFormAlpha", "ControlGraph", "Cubature", "estep", "evaluate",
    "Evaluation", "ExpertPolicy", "FixedAlpha", "FunctionDynamics", "GaussHermite", "Gaussian", "History", "I2C",
    "I2CResult", "inference", "LinearDynamics", "LinearGaussianPolicy", "Linearization", "Linearize", "LQRSolution",
    "MonteCarlo", "NotPositiveDefinite", "NumericalError", "Posterior", "QuadraticCost", "RatioLimitedAlpha",
    "solve_lqr", "Starts", "Task", "task_lqr", "tasks", "Unscented",
]
