"""Time to solution: i2c's default fit against CasADi + IPOPT, from the same initial guess, in one run.

For each swing-up: ``I2C(tasks.make(name)).fit()`` with nothing but the task's settings (EM, refine, the
Gauss-Newton polish; i2c_fg.converge), timed, with the noise-free rollout cost of its policy per iteration from
``history.rollout_cost``; and ``i2c_fg.baselines.sqp`` (direct multiple shooting, exact Hessian, IPOPT) from the
same small random initial actions (0.01 N(0, 1), seed 0). ``casadi_model`` checks the CasADi dynamics and cost
equal to the library's at random points (1e-12) before IPOPT runs. Prints the cost ratios to the best known, the
wall times and their ratio, i2c's rollout cost before the polish (EM and refine alone) and when i2c's
rollout first came within 10 %, 5 %, 1 % of the best known. Both
solvers are called once on each task before the table (numba's kernels and IPOPT's libraries loaded).

    python benchmarks/time_to_solution.py [pendulum cartpole double_cartpole]
"""

from __future__ import annotations

import os
import sys
import time
import warnings

os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")  # one BLAS thread: tiny matrices (set before numpy loads)

import numpy as np  # noqa: E402

import i2c_fg as i2c  # noqa: E402
from i2c_fg.rollout import rollout  # noqa: E402

BEST_KNOWN = {"pendulum": 12586.49, "cartpole": 76617.14, "double_cartpole": 28.3735}


def first_within(history, best: float, factor: float) -> str:
    """Cumulative wall time at which the rollout cost first came within ``factor`` of the best known."""
    hit = np.flatnonzero(history.rollout_cost <= factor * best)
    if hit.size == 0:
        return "never"
    return f"{np.cumsum(history.time)[hit[0]]:.2f} s (it {hit[0] + 1})"


def main(names: list[str]) -> None:
    with warnings.catch_warnings():  # load both from their caches first: first-call times are speed.py's
        warnings.simplefilter("ignore", RuntimeWarning)
        for name in names:
            i2c.I2C(i2c.tasks.make(name)).fit(iterations=2, refine=1, polish=2)
            i2c.baselines.sqp(i2c.tasks.make(name, horizon=10), seed=0)
    print("| task | i2c rollout / best | before the polish | i2c fit s | IPOPT cost / best | IPOPT s | "
          "time ratio i2c / IPOPT | i2c within 10 % | 5 % | 1 % |")
    print("|---|---|---|---|---|---|---|---|---|---|")
    for name in names:
        task = i2c.tasks.make(name)
        best = BEST_KNOWN[name]
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", RuntimeWarning)
            start = time.perf_counter()
            result = i2c.I2C(task).fit()
            fit_time = time.perf_counter() - start
        x, u = rollout(task, result.policy, task.x0.mean)
        achieved = float(task.trajectory_cost(x, u).sum())
        start = time.perf_counter()
        ipopt = i2c.baselines.sqp(task, seed=0)
        ipopt_time = time.perf_counter() - start
        h = result.history
        before = h.rollout_cost[h.phase != "polish"][-1]  # EM and its refine phase alone
        print(f"| {name} | {achieved / best:.5f} | {before / best:.5f} | {fit_time:.2f} | {ipopt.cost / best:.5f} | "
              f"{ipopt_time:.2f} "
              f"| {fit_time / ipopt_time:.2f} | {first_within(h, best, 1.10)} | {first_within(h, best, 1.05)} "
              f"| {first_within(h, best, 1.01)} |", flush=True)


if __name__ == "__main__":
    main(sys.argv[1:] or list(BEST_KNOWN))
