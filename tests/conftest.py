"""Shared fixtures: random linear problems as both reference arrays and library objects."""

from __future__ import annotations

import os

# One BLAS thread: the library's matrices are tiny, and threaded BLAS calls on a shared 2-core machine cost
# milliseconds each in thread hand-offs (measured). Set before numpy is imported by the library.
for _name in ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_name, "1")

import i2c_fg as i2c  # noqa: E402
from i2c_fg.graph import ControlGraph  # noqa: E402

from reference import LinearProblem  # noqa: E402

# --- tolerances shared by the tests, each named once with its reason --------------------------------

#: Two computations of the same closed form in float64, differing only in the order of operations.
ROUND_OFF = 1e-12
#: Figures measured once and quoted to 4 significant digits (measured / quoted - 1 < 5e-4).
QUOTED = 1e-3
#: Two different backward recursions (Riccati against the homogeneous information form, or against
#: the smoother's elimination) over tens of steps: they meet to ~1e-14 relative on the random problems.
RECURSION = 1e-10
#: The smoother's posterior controller against Riccati on ill-conditioned problems (tiny x_0
#: covariance, unstable dynamics, condition numbers of the predicted covariances up to ~1e16): the
#: square-root information pass meets LQR to ~1e-15 relative; the covariance-form RTS pass does not.
GAIN_RTOL = 1e-8


def to_task(p: LinearProblem) -> i2c.Task:
    dynamics = i2c.LinearDynamics(p.A, p.B, c=p.c, noise_cov=p.N)
    cost = i2c.QuadraticCost(p.z, p.W, terminal_target=p.zT, terminal_weight=p.WT)
    return i2c.Task(dynamics, cost, i2c.Gaussian(p.m0, p.P0), p.T)


def to_prior(p: LinearProblem) -> i2c.LinearGaussianPolicy:
    return i2c.LinearGaussianPolicy(p.K, p.k, p.Spi)


def to_graph(p: LinearProblem) -> ControlGraph:
    return ControlGraph.from_task(to_task(p), to_prior(p), p.alpha)
