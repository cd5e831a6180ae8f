"""Convergence: a Gauss-Newton polish of the EM plan, then one E-step at the polished trajectory.

EM with the expert controller and an annealed alpha finds the basin of a good swing-up where local
methods started from a small random guess stall (IPOPT at 65 on the double cart-pole, whose best known cost
is 28.37), but inside the basin it converges slowly: with feedback priors at a fixed alpha the gap falls
like 1 / iteration (exact on the linear task), and the closed-form alpha is capped by the cost level. The
E-step's linearisation points are the filter's beliefs, which are not dynamically feasible, so raising alpha
to sharpen the plan drives the planned cost below the true optimum while the rollout gets worse (measured on
the pendulum: plan 0.76 x, rollout 2.4 x the best known at alpha 1e6).

The convergence phase therefore works about the *rollout* of the current controller, where a certainty-
equivalent E-step with a point belief is a Gauss-Newton step on the same cost and dynamics:

1. roll the posterior controller's mean out from the mean initial state (noise-free, through ``Task.transition``):
   a feasible trajectory;
2. iterate control-limited Gauss-Newton (box-DDP: the backward pass of the linear graph about the rollout, a
   Levenberg-Marquardt damping and a line search on the true rollout cost; ``i2c_fg.baselines.ilqr`` is that
   recursion) from its actions until the cost stalls;
3. run one E-step of the task's graph with the polished controller as a tight feedback prior
   N(K_t x + k_t, sigma^2 I) at the EM's alpha, stochastic or certainty-equivalent as configured. Its posterior
   controller is the result: an i2c posterior whose noise-free rollout stays within ~1e-5 of the polished cost
   (measured: pendulum 1.000007 x with sigma^2 = 1e-4).
"""

from __future__ import annotations

import time
from typing import NamedTuple

import numpy as np

from .baselines import ilqr
from .gaussian import NumericalError
from .policy import LinearGaussianPolicy
from .problem import Task
from .rollout import affine_rollouts, rollout

#: The polished controller's covariance in the final E-step, per action dimension (a tight prior: the E-step
#: keeps the polished plan and forms its own gains about it).
PRIOR_VARIANCE = 1e-4


class Polished(NamedTuple):
    """The result of the Gauss-Newton polish: the rollout (states [T+1, dx], actions [T, du]) and cost of the
    polished controller, the controller as a tight prior for the final E-step, iterations and wall time."""

    states: np.ndarray
    actions: np.ndarray
    cost: float
    prior: LinearGaussianPolicy
    iterations: int
    converged: bool
    time: float


def rollout_cost(task: Task, policy) -> float:
    """The noise-free rollout cost of a policy's mean from the mean initial state (a linear controller on a
    FunctionDynamics task: one compiled loop, :func:`i2c_fg.rollout.affine_rollouts`, which checks the
    controller's horizon and dimensions)."""
    if isinstance(policy, LinearGaussianPolicy):
        return float(affine_rollouts(task, policy.k, policy.K)[2][0])
    x, u = rollout(task, policy, task.x0.mean)
    return float(task.trajectory_cost(x, u).sum())


def polish(task: Task, policy, iterations: int = 100, tol: float = 1e-7) -> Polished:
    """Gauss-Newton (box-DDP) iterations from the rollout of ``policy`` (steps 1-2 of the module docstring).

    iterations: at most this many; tol: the relative cost change at which it stops.
    Raises NumericalError at the time step where the rollout of ``policy`` leaves the finite numbers (the
    dynamics f returned non-finite values there, or the policy did): there is nothing to polish about.
    """
    start = time.perf_counter()
    with np.errstate(over="ignore", invalid="ignore"):  # rejected line-search steps may overflow the model
        states, actions = rollout(task, policy, task.x0.mean)
        _check_finite(states, actions)
        result = ilqr(task, iterations=iterations, initial_actions=actions, lambda_init=1e-3, tol_fun=tol)
    T, du = result.actions.shape
    prior = LinearGaussianPolicy(result.policy.K, result.policy.k,
                                 PRIOR_VARIANCE * np.broadcast_to(np.eye(du), (T, du, du)))
    return Polished(result.states, result.actions, result.cost, prior, result.iterations, result.converged,
                    time.perf_counter() - start)


def _check_finite(states: np.ndarray, actions: np.ndarray) -> None:
    """Raise NumericalError at the first step t where a_t = pi(t, x_t) or x_{t+1} = f(x_t, a_t) is non-finite
    (x_0, the mean initial state, is validated finite): states [T+1, dx], actions [T, du]."""
    bad_action = ~np.isfinite(actions).all(axis=1)
    bad_state = ~np.isfinite(states[1:]).all(axis=1)
    if not (bad_action.any() or bad_state.any()):
        return
    t = int(np.argmax(bad_action | bad_state))
    if bad_action[t]:
        raise NumericalError("the controller to polish returned non-finite actions on its rollout", time_step=t)
    raise NumericalError("the dynamics f returned non-finite values on the rollout of the controller to polish",
                         time_step=t)
