"""The paper's partially observed MPC table as a sweep: the quadcopter flip, i2c and iLQR, open loop and feedback,
low and high sensor noise.

One cell is one seeded closed-loop episode (:meth:`i2c_fg.mpc.MPC.run` on the model plant, which equals the
PyBullet plant to 1e-9): the cubature Kalman filter over the end-point sensor gives the belief, the planner
(window H = 10, 2 sweeps or iLQR iterations per step, 25 warm-start iterations) acts, and the row holds the
episode's score (:func:`i2c_fg.tasks.quadcopter.evaluation_cost`), its success (``episode_success``), the median
wall time per control step and the warm start's. Seeds are shared across the 8 configurations (common random
numbers: the same sensor and process noise draws). The summary gives the 10th / 50th / 90th percentiles per
configuration beside the paper's (its plant is Box2D with walls and velocity caps: compare the shape, not the
digits).
"""

from __future__ import annotations

import numpy as np

from .. import tasks
from ..mpc import MPC
from ..sweep import Cell, Sweep, Table

#: The paper's Table 4 (10th, 90th percentiles over 50 seeds).
PAPER = {
    ("i2c", "open_loop", "low"): (40.59, 41.52), ("i2c", "feedback", "low"): (39.98, 41.03),
    ("ilqr", "open_loop", "low"): (111.73, 1968.39), ("ilqr", "feedback", "low"): (48.67, 68.35),
    ("i2c", "open_loop", "high"): (113.35, 125.96), ("i2c", "feedback", "high"): (113.41, 126.02),
    ("ilqr", "open_loop", "high"): (107.02, 1809.36), ("ilqr", "feedback", "high"): (53.85, 73.33),
}
CONFIGURATIONS = tuple(PAPER)
SEEDS, QUICK_SEEDS = 50, 2
LABEL = {"i2c": "i2c", "ilqr": "iLQR", "open_loop": "FF", "feedback": "FB"}


def episode_cell(method: str, controller: str, noise: str, seed: int, steps: int | None = None) -> dict:
    """One seeded episode of the quadcopter flip under MPC with state estimation."""
    task = tasks.make("quadcopter", noise=noise)
    episode = MPC(task, method=method, controller=controller).run(seed, steps=steps)
    return {"cost": episode.cost, "success": episode.success, "alpha": episode.alpha,
            "time_per_step": float(np.median(episode.step_time)), "time_warm_start": episode.warm_start_time}


def cells(quick: bool = False) -> list[Cell]:
    """8 configurations x seeds (2 seeds of 10 steps when quick)."""
    seeds = QUICK_SEEDS if quick else SEEDS
    extra = {"steps": 10} if quick else {}
    return [Cell(f"{noise}/{method}-{controller}/{seed:02d}", "i2c_fg.sweeps.mpc:episode_cell",
                 {"method": method, "controller": controller, "noise": noise, "seed": seed, **extra})
            for method, controller, noise in CONFIGURATIONS for seed in range(seeds)]


def summary(table: Table) -> str:
    """Markdown: percentiles, success rate and time per control step per configuration, beside the paper."""
    lines = ["# mpc: partially observed quadcopter flip", "",
             "Episode score sum_t (tau_t - z*_t)^T W (tau_t - z*_t) over seeded episodes (model plant = PyBullet "
             "plant; cubature Kalman filter over the end-point sensor; window 10, 2 sweeps / iLQR iterations per "
             "step, 25 warm-start iterations; i2c alpha = 1, see i2c_fg.mpc.DEFAULTS). The paper's plant is Box2D "
             "(walls, velocity caps): compare the shape, not the digits. Times depend on the machine's load.", "",
             "| noise | method | seeds | p10 | p50 | p90 | paper p10 | paper p90 | success | ms / step | "
             "warm start s | errors |",
             "|---|---|---|---|---|---|---|---|---|---|---|---|"]
    for method, controller, noise in sorted(CONFIGURATIONS, key=lambda c: (c[2] != "low", c[0], c[1])):
        prefix = f"{noise}/{method}-{controller}/"
        rows = [r for r in table.rows if r["id"].startswith(prefix)]
        ok = [r for r in rows if r["status"] == "ok" and isinstance(r.get("cost"), float)]
        paper = PAPER[(method, controller, noise)]
        name = f"{LABEL[method]} {LABEL[controller]}"
        if not ok:
            lines.append(f"| {noise} | {name} | 0 | | | | {paper[0]} | {paper[1]} | | | | {len(rows)} |")
            continue
        costs = np.array([r["cost"] for r in ok])
        p10, p50, p90 = np.percentile(costs, [10, 50, 90])
        flags = [r["success"] for r in ok if r.get("success") is not None]
        success = f"{np.mean(flags):.2f}" if flags else ""
        step = 1e3 * np.median([r["time_per_step"] for r in ok])
        warm = np.median([r["time_warm_start"] for r in ok])
        lines.append(f"| {noise} | {name} | {len(ok)} | {p10:.2f} | {p50:.2f} | {p90:.2f} | {paper[0]} | "
                     f"{paper[1]} | {success} | {step:.1f} | {warm:.2f} | {len(rows) - len(ok)} |")
    failed = [r for r in table.rows if r["status"] != "ok"]
    if failed:
        lines += ["", "## Failed cells", ""] + [f"- `{r['id']}`: {r['error']}" for r in failed]
    return "\n".join(lines) + "\n"


def mpc_sweep(quick: bool = False) -> Sweep:
    """The mpc sweep (module docstring)."""
    return Sweep("mpc", cells(quick), summary)
