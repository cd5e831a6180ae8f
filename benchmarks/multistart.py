"""Multi-start quality: what B seeded starts buy on a swing-up, by the spread of the starts' prior means.

For each spread, one multi-start fit ``I2C(tasks.make(TASK), starts=B, seed=SEED, spread=spread).fit()``
with the task's settings (every phase: EM, refine, polish) and/or (``--phases``) the same without the
Gauss-Newton polish (EM and refine alone, where the basin EM finds shows). Start 0 is the ordinary
fit, so "start 0" is what ``I2C(task).fit()`` returns and "best" what ``starts=B`` returns. Printed: the
final noise-free rollout cost of start 0, the best, the median and the worst start, how many starts end
within 1 % of the best, the failed starts, and the wall time of the whole multi-start fit.

    python benchmarks/multistart.py [--task double_cartpole] [--starts 8] [--spreads 0.01 0.1 1]
                                    [--seeds 0 1 2] [--phases all|no-polish|both]
"""

from __future__ import annotations

import argparse
import time

import numpy as np

import i2c_fg as i2c


def run(task_name: str, starts: int, spread: float, seed: int, polish: int | None) -> dict:
    task = i2c.tasks.make(task_name)
    started = time.perf_counter()
    result = i2c.I2C(task, starts=starts, seed=seed, spread=spread).fit(polish=polish)
    wall = time.perf_counter() - started
    cost = result.starts.rollout_cost
    finite = cost[np.isfinite(cost)]
    return {"start0": cost[0], "best": cost[result.starts.best], "best_index": result.starts.best,
            "median": float(np.median(finite)), "worst": float(finite.max()),
            "near": int(np.sum(finite <= 1.01 * finite.min())), "failed": len(result.starts.failed), "wall": wall,
            "per_iteration": float(np.median(result.starts.time))}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--task", default="double_cartpole")
    parser.add_argument("--starts", type=int, default=8)
    parser.add_argument("--spreads", type=float, nargs="+", default=[0.01, 0.1, 1.0])
    parser.add_argument("--seeds", type=int, nargs="+", default=[0], help="seeds of the starts' draws")
    parser.add_argument("--phases", choices=["all", "no-polish", "both"], default="all")
    args = parser.parse_args()
    print(f"{args.task}, {args.starts} starts: final noise-free rollout costs\n")
    print("| phases | spread | seed | start 0 | best (start) | median | worst | within 1 % of best | failed | wall s | "
          "ms / iteration of all |")
    print("|---|---|---|---|---|---|---|---|---|---|---|")
    phases = {"all": [(None, "task's (EM, refine, polish)")], "no-polish": [(0, "EM and refine, no polish")]}
    phases["both"] = phases["all"] + phases["no-polish"]
    for polish, label in phases[args.phases]:
        for spread in args.spreads:
            for seed in args.seeds:
                r = run(args.task, args.starts, spread, seed, polish)
                print(f"| {label} | {spread:g} | {seed} | {r['start0']:.4f} | {r['best']:.4f} ({r['best_index']}) | "
                      f"{r['median']:.4f} | {r['worst']:.4f} | {r['near']} / {args.starts} | {r['failed']} | "
                      f"{r['wall']:.1f} | {1e3 * r['per_iteration']:.1f} |", flush=True)


if __name__ == "__main__":
    main()
