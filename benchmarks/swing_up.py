"""Cart-pole and double cart-pole swing-ups: time per EM iteration, success, planned and plant costs.

For each task and backend: the median wall time per EM iteration next to the
time of the dynamics and cost evaluations alone (the same batched calls the
backend makes, without the inference), the first iteration whose smoothed
final state is upright, the planned expected cost, and the 10th / 50th / 90th cost
percentiles of 100 seeded rollouts of the feedback policy on the PyBullet plant
with the model's process noise injected (the paper's cart-pole numbers, i2c CE
expert: 81.83 / 83.87 x 10^3). For comparison, the authors' public research code
(github.com/JoeMWatson/input-inference-for-control), timed side by side with i2c_fg
on this machine class (Intel Xeon, 2026-12-14, one BLAS thread, both in one script),
took 254 ms (cart-pole) and 186 ms (double cart-pole) per cubature EM iteration,
against i2c_fg's 84 and 48 ms in the same run.

    python benchmarks/swing_up.py [--quick] [--rollouts N]
"""

from __future__ import annotations

import argparse
import time
import warnings

import numpy as np

import i2c_fg as i2c

#: Seconds per cubature EM iteration, research code and i2c_fg measured side by side (see the docstring).
SIDE_BY_SIDE_S = {"cartpole": (0.254, 0.084), "double_cartpole": (0.186, 0.048)}


def evaluation_floor(task, points: int, repeats: int = 3) -> float:
    """Seconds per E-step in f and h alone: per time step one f call and two h calls on `points` points."""
    rng = np.random.default_rng(0)
    x, u = rng.standard_normal((points, task.dim_x)), rng.standard_normal((points, task.dim_u))
    start = time.perf_counter()
    for _ in range(repeats):
        for t in range(task.horizon):
            task.dynamics(x, u, t)
            task.cost.features(x, u)
            task.cost.features(x, u)
    return (time.perf_counter() - start) / repeats


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--quick", action="store_true", help="cubature only")
    parser.add_argument("--rollouts", type=int, default=100)
    args = parser.parse_args()
    backends = {"cubature": (i2c.Cubature(), lambda d: 2 * d)}
    if not args.quick:
        backends.update({"linearize": (i2c.Linearize(), lambda d: 2 * d + 1),
                         "unscented": (i2c.Unscented(), lambda d: 2 * d + 1)})
    print("| task | backend | ms / iter | f, h alone ms | iterations (+refine) | first upright | planned cost | "
          "plant p10 | plant p50 | plant p90 | plant success |")
    print("|---|---|---|---|---|---|---|---|---|---|---|")
    for name in ("cartpole", "double_cartpole"):
        task = i2c.tasks.make(name)
        for label, (backend, points) in backends.items():
            first: list[int] = []

            def record(i, posterior, alpha, first=first, task=task):
                if not first and task.success(posterior.terminal.mean):
                    first.append(i)

            solver = i2c.I2C(task, inference=backend)
            with warnings.catch_warnings():
                warnings.simplefilter("ignore", RuntimeWarning)
                try:
                    result = solver.fit(callback=record)
                except i2c.NumericalError as error:
                    print(f"| {name} | {label} | failed: {error} |")
                    continue
            per_iter = float(np.median(result.history.time))
            floor = evaluation_floor(task, points(task.dim_x + task.dim_u))
            ev = i2c.evaluate(task, result.policy, rollouts=args.rollouts, seed=0, plant="pybullet")
            success = np.mean([task.success(s[-1]) for s in ev.states])
            iters = f"{task.settings.iterations} (+{task.settings.refine})"
            p10, p50, p90 = (ev.percentile(q) for q in (10, 50, 90))
            print(f"| {name} | {label} | {1e3 * per_iter:.1f} | {1e3 * floor:.1f} | {iters} | "
                  f"{first[0] + 1 if first else '-'} | {result.posterior.total_cost:.6g} | {p10:.6g} | {p50:.6g} | "
                  f"{p90:.6g} | {100 * success:.0f} % |", flush=True)
            if label == "cubature":
                research, ours = SIDE_BY_SIDE_S[name]
                print(f"\n{name} cubature: {1e3 * per_iter:.0f} ms per EM iteration in this run; side by side "
                      f"on this machine class the research code took {1e3 * research:.0f} ms and i2c_fg "
                      f"{1e3 * ours:.0f} ms ({research / ours:.1f}x); times on a shared machine vary by "
                      f"about +-30 %\n")


if __name__ == "__main__":
    main()
