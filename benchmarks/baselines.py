"""The baselines on the swing-ups: planned (noise-free) cost, iterations and wall time, next to the best known.

    python benchmarks/baselines.py [pendulum cartpole double_cartpole]

Printed figures, never assertions. iLQR runs twice: the original's lambda_0 = 1 and lambda_0 = 100.
"""

from __future__ import annotations

import sys
import time

import i2c_fg as i2c
from i2c_fg import baselines

#: best known costs: CasADi + IPOPT multiple shooting on this library's task definitions
BEST = {"pendulum": 12586.49, "cartpole": 76617.14, "double_cartpole": 28.3735}
RUNS = [
    ("ilqr", {"lambda_init": 1.0}),
    ("ilqr", {"lambda_init": 100.0}),
    ("me_ilqg", {}),
    ("sqp", {}),
    ("cem", {"population": 200, "iterations": 100}),
]


def main(names: list[str]) -> None:
    print("| task | method | options | cost | / best | iterations | converged | time [s] | s / iteration |")
    print("|---|---|---|---|---|---|---|---|---|")
    for name in names:
        task = i2c.tasks.make(name)
        for method, options in RUNS:
            start = time.perf_counter()
            result = baselines.solve(method, task, **options)
            elapsed = time.perf_counter() - start
            print(f"| {name} | {method} | {options or ''} | {result.cost:.6g} | {result.cost / BEST[name]:.4f} | "
                  f"{result.iterations} | {result.converged} | {elapsed:.2f} | "
                  f"{elapsed / max(result.iterations, 1):.4f} |", flush=True)


if __name__ == "__main__":
    main(sys.argv[1:] or ["pendulum", "cartpole"])
