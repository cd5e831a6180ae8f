"""The paper's experiments as sweeps: the stochastic swing-up table and the time per iteration.

**paper-table.** For each task (pendulum, cart-pole) and method, fit a policy pi_t(u | x)
(the posterior feedback controller N(K_t x + k_t, Sigma_t) for i2c, the baseline's linear
controller otherwise), then run N = 100 seeded rollouts of its mean action under process
noise, x_{t+1} = f(x_t, sat(u_t)) + eta_t, eta_t ~ N(0, Sigma_eta), x_0 ~ N(m_0, P_0), and
report the 10th / 50th / 90th percentiles of the total cost C(tau) = sum_t C_t + C_T. The
methods are the paper's Table 2:

- i2c (S | CE, E | FF | FB): S plans with Sigma_eta in the dynamics factors, CE without
  (certainty equivalent); E / FF / FB is the control prior EM uses between iterations
  (``controller="expert" | "open_loop" | "feedback"``); the executed policy is always the
  posterior feedback controller of the last E-step;
- SQP (CE, FF), iLQR (CE, FB), ME-iLQG (S, FB): ``i2c_fg.baselines.solve`` with the options of
  BASELINE_OPTIONS. SQP executes its open-loop optimum with TV-LQR feedback about it (as the paper's
  table note says), iLQR its box-DDP feedback controller, ME-iLQG the mean of its stochastic controller,
  planned with the same Sigma_eta as i2c's S rows.

Every method of a task sees the same rollout seed, so the percentiles are computed on common
random numbers (the same x_0 and eta draws). Alongside: ``nominal_cost``, the noise-free
closed-loop cost from m_0 (what a deterministic solver would report), and for i2c the
posterior's expected cost ``planned_cost`` = sum_t E_q[C_t].

**paper-time.** On the double cart-pole, the wall time of one EM iteration for i2c with
linearisation, cubature and Gauss-Hermite of degree 4 (4^7 = 16,384 points per factor and
step), the time per iteration of iLQR and ME-iLQG, and a floor: T batched calls of the task's
f on exactly the points each backend evaluates (counted by running it once), i.e. the
cost of the dynamics alone. A baseline's time per iteration is the median of the increments of its
``history.time`` (so setup, e.g. building the CasADi graph, is left out, and iLQR's line search is in),
the i2c one the median of ``history.time``; the mean is recorded beside it (``time_mean_iteration``,
the paper's "average iteration time"). The summary divides each by iLQR's median time per iteration.
"""

from __future__ import annotations

import dataclasses
import statistics
import time

import numpy as np

from .. import inference as backends
from .. import tasks
from ..em import I2C
from ..evaluate import evaluate
from ..sweep import Cell, Sweep, Table

#: Rollout (and S planning) process noise, Sigma_eta = NOISE I per step. Measured on 2026-12-15 with the
#: current EM (Gauss-Newton polish) and the expert controller, pendulum i2c p10 / p90 (x 10^3) and success:
#: at the task's own 1e-5 S and CE plan the same optimal swing-up (12.55 / 71.61, 58 % upright: it is on a
#: knife edge); at 1e-4 S plans a slower, robust one (16.14 / 16.52, 93 %) while CE keeps the fragile optimum
#: (12.57 / 78.05, 24 %), the S-against-CE trade-off of the paper's table; at 1e-3 and 1e-2 neither swings
#: up reliably (success <= 13 %). Cart-pole at 1e-6: every method rolls out at 76.2-77.2 (the optimum's
#: spread); the cart-pole level was not re-chosen for the current EM. NOISE_LEVELS repeats the pendulum rows.
NOISE = {"pendulum": 1e-4, "cartpole": 1e-6}

#: The paper's Table 2: 10th and 90th cost percentiles (x 10^3) over 100 rollouts.
PAPER_TABLE = {
    "i2c (S, E)": {"pendulum": (13.46, 21.53), "cartpole": (85.06, 87.43)},
    "i2c (CE, E)": {"pendulum": (12.81, 17.11), "cartpole": (81.83, 83.87)},
    "i2c (S, FF)": {"pendulum": (17.72, 21.94), "cartpole": (89.53, 94.67)},
    "i2c (S, FB)": {"pendulum": (19.23, 21.43), "cartpole": (93.53, 95.71)},
    "i2c (CE, FF)": {"pendulum": (13.97, 26.77), "cartpole": (86.93, 89.75)},
    "i2c (CE, FB)": {"pendulum": (19.49, 22.31), "cartpole": (121.89, 123.88)},
    "SQP (CE, FF)": {"pendulum": (18.10, 26.31), "cartpole": (111.31, 118.57)},
    "iLQR (CE, FB)": {"pendulum": (23.33, 26.46), "cartpole": (142.23, 145.78)},
    "ME-iLQG (S, FB)": {"pendulum": (19.45, 20.91), "cartpole": (120.80, 122.45)},
}

#: The paper's Table 3: double cart-pole time per iteration relative to iLQR.
PAPER_TIME = {"ilqr": 1.0, "me_ilqg": 0.21, "linearize": 0.35, "cubature": 0.03, "gauss_hermite:4": 0.69}

#: i2c methods: label -> (controller, stochastic).
I2C_METHODS = {
    "i2c (S, E)": ("expert", True), "i2c (CE, E)": ("expert", False),
    "i2c (S, FF)": ("open_loop", True), "i2c (S, FB)": ("feedback", True),
    "i2c (CE, FF)": ("open_loop", False), "i2c (CE, FB)": ("feedback", False),
}
#: Baselines: label -> the method name of ``i2c_fg.baselines.solve``.
BASELINES = {"SQP (CE, FF)": "sqp", "iLQR (CE, FB)": "ilqr", "ME-iLQG (S, FB)": "me_ilqg"}
#: Baseline options by task and method (the rest are the method's defaults). iLQR on the pendulum: from
#: the default lambda_0 = 1 it stops in a local minimum (nominal 17,320 after 200 iterations); lambda_0 =
#: 100 damps the first steps and reaches the best known 12,586.49 from the same seed-0 guess as i2c (208
#: iterations), as in tests/test_baselines.py. ME-iLQG: the paper's KL bounds (me_ilqg.KL_BOUNDS).
BASELINE_OPTIONS = {"pendulum": {"ilqr": {"iterations": 300, "lambda_init": 100.0}}}

TABLE_TASKS = ("pendulum", "cartpole")
#: --quick: short horizons, few iterations and rollouts, i2c only.
QUICK_TABLE = {"pendulum": {"horizon": 40, "iterations": 5, "refine": 0},
               "cartpole": {"horizon": 50, "iterations": 3, "refine": 0}}
QUICK_ROLLOUTS = 10
TIME_BACKENDS = ("linearize", "cubature", "gauss_hermite:4")
#: EM iterations timed per backend in the full paper-time sweep (Gauss-Hermite(4) is ~0.1 s per step).
TIME_ITERATIONS = {"linearize": 10, "cubature": 10, "gauss_hermite:4": 3}


# ---- building blocks ---------------------------------------------------------------------------

def make_task(name: str, seed: int = 0, horizon: int | None = None, noise: float | None = None):
    """Task ``name`` with its default parameters, except horizon and the process noise Sigma_eta = noise I.

    Tasks whose ``make`` takes no ``noise`` get the same Sigma_eta by replacing the noise of their dynamics.
    """
    accepted = tasks.parameters(name)
    overrides = {"seed": seed} if "seed" in accepted else {}
    if horizon is not None:
        overrides["horizon"] = horizon
    if noise is not None and "noise" in accepted:
        overrides["noise"] = noise
    task = tasks.make(name, **overrides)
    if noise is not None and "noise" not in accepted:
        dynamics = dataclasses.replace(task.dynamics, noise_cov=noise * np.eye(task.dim_x))
        task = dataclasses.replace(task, dynamics=dynamics)
    return task


def backend(name: str):
    """An inference backend from a JSON-able name: a registered name, or "gauss_hermite:DEGREE"."""
    base, _, degree = name.partition(":")
    if base == "gauss_hermite" and degree:
        return backends.GaussHermite(degree=int(degree))
    return backends.resolve(name)


def nominal_cost(task, policy) -> float:
    """Noise-free closed-loop cost of the policy's mean action from the mean initial state."""
    x = np.empty((task.horizon + 1, task.dim_x))
    u = np.empty((task.horizon, task.dim_u))
    x[0] = task.x0.mean
    for t in range(task.horizon):
        u[t] = policy(t, x[t][None])[0]
        x[t + 1] = task.transition(x[t][None], u[t][None], t)[0]
    return float(task.trajectory_cost(x, u).sum())


def rollout_stats(task, policy, rollouts: int, seed: int) -> dict[str, float]:
    """Cost percentiles of seeded noisy rollouts, the nominal cost and the success rate."""
    evaluation = evaluate(task, policy, rollouts=rollouts, seed=seed)
    stats = {"rollouts": rollouts, **{f"p{q}": value for q, value in evaluation.percentiles.items()}}
    stats["nominal_cost"] = nominal_cost(task, policy)
    if task.success is not None:
        stats["success_rate"] = float(np.mean([task.success(x) for x in evaluation.states[:, -1]]))
    return stats


# ---- cell functions ------------------------------------------------------------------------------

def i2c_cell(task: str, controller: str, stochastic: bool, seed: int, rollouts: int, noise: float | None = None,
             horizon: int | None = None, iterations: int | None = None, refine: int | None = None,
             inference: str | None = None) -> dict:
    """Fit i2c on ``task`` (its recommended settings unless given), then evaluate the posterior controller."""
    problem = make_task(task, seed=seed, horizon=horizon, noise=noise)
    solver = I2C(problem, controller=controller, stochastic=stochastic,
                 inference=None if inference is None else backend(inference))
    start = time.perf_counter()
    result = solver.fit(iterations=iterations, refine=refine)  # the default fit, polish included
    elapsed = time.perf_counter() - start
    return {"planned_cost": float(result.posterior.total_cost), **rollout_stats(problem, result.policy, rollouts, seed),
            "iterations": result.history.iterations, "time_fit": elapsed,
            "time_per_iteration": statistics.median(result.history.time.tolist())}


def baseline_cell(task: str, method: str, seed: int, rollouts: int, noise: float | None = None,
                  horizon: int | None = None, options: dict | None = None) -> dict:
    """Fit a baseline with ``i2c_fg.baselines.solve(method, task, seed=seed, **options)``, then evaluate its policy."""
    # imported here, not at the top: the baselines package is optional for the i2c cells (and
    # was written alongside this one), so only the cells that use it need it to exist
    from .. import baselines

    problem = make_task(task, seed=seed, horizon=horizon, noise=noise)
    start = time.perf_counter()
    result = baselines.solve(method, problem, seed=seed, **(options or {}))
    elapsed = time.perf_counter() - start
    return {"planned_cost": float(result.cost), **rollout_stats(problem, result.policy, rollouts, seed),
            "iterations": int(result.iterations), "converged": bool(result.converged), "time_fit": elapsed,
            **_iteration_times(result.history.time)}


def _iteration_times(cumulative: np.ndarray) -> dict[str, float]:
    """Median and mean wall time per iteration from a baseline's cumulative history.time [n]."""
    steps = np.diff(np.r_[0.0, cumulative])
    if steps.size == 0:
        return {"time_per_iteration": float("nan"), "time_mean_iteration": float("nan")}
    return {"time_per_iteration": float(np.median(steps)), "time_mean_iteration": float(steps.mean())}


def i2c_time_cell(task: str, inference: str, iterations: int, seed: int, horizon: int | None = None) -> dict:
    """Median wall time of one EM iteration with backend ``inference`` (no refinement)."""
    problem = make_task(task, seed=seed, horizon=horizon)
    result = I2C(problem, inference=backend(inference)).fit(iterations=iterations, refine=0, polish=0)
    return {"planned_cost": float(result.posterior.total_cost), "iterations": result.history.iterations,
            "time_per_iteration": statistics.median(result.history.time.tolist()),
            "time_mean_iteration": float(np.mean(result.history.time))}


def baseline_time_cell(task: str, method: str, seed: int, horizon: int | None = None,
                       options: dict | None = None) -> dict:
    """Average wall time per iteration of a baseline's fit."""
    from .. import baselines  # optional, see baseline_cell

    problem = make_task(task, seed=seed, horizon=horizon)
    start = time.perf_counter()
    result = baselines.solve(method, problem, seed=seed, **(options or {}))
    elapsed = time.perf_counter() - start
    return {"planned_cost": float(result.cost), "iterations": int(result.iterations), "time_fit": elapsed,
            **_iteration_times(result.history.time)}


def floor_cell(task: str, inference: str, seed: int, horizon: int | None = None, repeats: int = 5) -> dict:
    """The dynamics floor of one iteration: T calls of f on as many points as the backend evaluates.

    The point count is measured by running the backend once on the joint [x; u] belief
    N([m_0; 0], diag(P_0, I)); the floor is the fastest of ``repeats`` timings of T calls.
    """
    problem = make_task(task, seed=seed, horizon=horizon)
    dx, du = problem.dim_x, problem.dim_u
    m = np.r_[problem.x0.mean, np.zeros(du)]
    P = np.block([[problem.x0.cov, np.zeros((dx, du))], [np.zeros((du, dx)), np.eye(du)]])
    sizes = []

    def f(points: np.ndarray) -> np.ndarray:
        sizes.append(points.shape[0])
        return problem.dynamics(points[:, :dx], points[:, dx:], 0)

    backend(inference).moments(f, m, P)
    points = m + np.random.default_rng(seed).standard_normal((sum(sizes), dx + du)) @ np.linalg.cholesky(P).T
    x, u = points[:, :dx], points[:, dx:]
    best = np.inf
    for _ in range(repeats):
        start = time.perf_counter()
        for t in range(problem.horizon):
            problem.dynamics(x, u, t)
        best = min(best, time.perf_counter() - start)
    return {"points": sum(sizes), "time_floor": best}


# ---- the sweeps ----------------------------------------------------------------------------------

#: Pendulum noise levels of the full sweep's sensitivity rows (i2c S / CE with the expert), which
#: show where S and CE part (the reason for NOISE["pendulum"]).
NOISE_LEVELS = (1e-5, 1e-4, 1e-3, 1e-2)
ROLLOUT_SEED = 0


def _slug(label: str) -> str:
    """"i2c (S, E)" -> "i2c-S-E"."""
    return "-".join(label.replace("(", " ").replace(")", " ").replace(",", " ").split())


def table_cells(quick: bool = False) -> list[Cell]:
    """Cells of paper-table: every task x method (i2c only when quick), plus the pendulum noise rows."""
    cells = []
    rollouts = QUICK_ROLLOUTS if quick else 100
    for task in TABLE_TASKS:
        common = {"task": task, "seed": ROLLOUT_SEED, "rollouts": rollouts, "noise": NOISE[task]}
        if quick:
            common.update(QUICK_TABLE[task])
        for label, (controller, stochastic) in I2C_METHODS.items():
            cells.append(Cell(f"{task}/{_slug(label)}", "i2c_fg.sweeps.paper:i2c_cell",
                              {**common, "controller": controller, "stochastic": stochastic}))
        if quick:
            continue
        for label, method in BASELINES.items():
            options = BASELINE_OPTIONS.get(task, {}).get(method)
            cells.append(Cell(f"{task}/{_slug(label)}", "i2c_fg.sweeps.paper:baseline_cell",
                              {**common, "method": method, **({"options": options} if options else {})}))
    if not quick:
        for noise in NOISE_LEVELS:
            for label in ("i2c (S, E)", "i2c (CE, E)"):
                controller, stochastic = I2C_METHODS[label]
                cells.append(Cell(f"noise/pendulum/{noise:.0e}/{_slug(label)}", "i2c_fg.sweeps.paper:i2c_cell",
                                  {"task": "pendulum", "seed": ROLLOUT_SEED, "rollouts": 100, "noise": noise,
                                   "controller": controller, "stochastic": stochastic}))
    return cells


def _thousands(row: dict, key: str) -> str:
    value = row.get(key)
    return f"{value / 1e3:.2f}" if isinstance(value, float) else ""


def table_summary(table: Table) -> str:
    """Markdown: our percentiles beside the paper's, the noise rows, and the failures."""
    rows = {row["id"]: row for row in table.rows}
    lines = [
        "# paper-table: stochastic input-constrained swing-ups", "",
        "Costs x 10^3 (no 1/2): percentiles over seeded rollouts (100; fewer with --quick) of the executed "
        "policy's mean action on the task's model with process noise, on common random numbers across "
        "methods. i2c executes the posterior feedback controller of its last E-step; E / FF / FB is the "
        "controller EM used between iterations; other settings are the task's recommended ones (cart-pole: "
        "10 refining feedback iterations at the end). nominal: the noise-free closed-loop cost from the mean "
        "start; planned: i2c's posterior expected cost.", "",
        f"Process noise Sigma_eta = sigma^2 I per step: pendulum {NOISE['pendulum']:g}, cart-pole "
        f"{NOISE['cartpole']:g}; S plans with it, CE without, rollouts always have it. Why these levels: at "
        "the tasks' own (pendulum 1e-5, cart-pole 1e-8) S and CE plan the same policy to within the rollouts' "
        "spread; on the pendulum at 1e-4 they differ most (S plans a slower, robust swing-up, CE the fragile "
        "optimum; the rows by noise below show where they part). The cart-pole level separates nothing with the "
        "current EM. The paper does not record its noise. **The paper's numbers are "
        "printed for reference only: different noise, code and machine, not the same experiment.**", "",
        "| task | method | ours p10 | p50 | p90 | paper p10 | paper p90 | nominal | planned | success | "
        "iterations | fit s | status |",
        "|---|---|---|---|---|---|---|---|---|---|---|---|---|",
    ]
    for task in TABLE_TASKS:
        for label in (*I2C_METHODS, *BASELINES):
            row = rows.get(f"{task}/{_slug(label)}")
            if row is None:
                continue
            paper = PAPER_TABLE[label][task]
            success = row.get("success_rate")
            fit = row.get("time_fit")
            lines.append(
                f"| {task} | {label} | {_thousands(row, 'p10')} | {_thousands(row, 'p50')} | "
                f"{_thousands(row, 'p90')} | {paper[0]:.2f} | {paper[1]:.2f} | {_thousands(row, 'nominal_cost')} | "
                f"{_thousands(row, 'planned_cost')} | {'' if success is None else f'{success:.2f}'} | "
                f"{row.get('iterations') or ''} | {'' if fit is None else f'{fit:.1f}'} | {row['status']} |")
    noise_rows = [row for row in table.rows if row["id"].startswith("noise/")]
    if noise_rows:
        lines += ["", "## Pendulum, i2c with the expert controller, by process noise", "",
                  "| sigma^2 | method | p10 | p50 | p90 | planned | success | status |",
                  "|---|---|---|---|---|---|---|---|"]
        for row in noise_rows:
            _, _, noise, slug = row["id"].split("/")
            success = row.get("success_rate")
            lines.append(f"| {noise} | {slug} | {_thousands(row, 'p10')} | {_thousands(row, 'p50')} | "
                         f"{_thousands(row, 'p90')} | {_thousands(row, 'planned_cost')} | "
                         f"{'' if success is None else f'{success:.2f}'} | {row['status']} |")
    lines += _failures(table)
    return "\n".join(lines) + "\n"


def time_cells(quick: bool = False) -> list[Cell]:
    """Cells of paper-time: i2c per backend, the dynamics floor per backend, iLQR and ME-iLQG (not when quick)."""
    common = {"task": "double_cartpole", "seed": ROLLOUT_SEED}
    if quick:
        common["horizon"] = 5
    cells = []
    for name in TIME_BACKENDS:
        slug = name.replace(":", "")
        iterations = 2 if quick else TIME_ITERATIONS[name]
        cells.append(Cell(f"i2c/{slug}", "i2c_fg.sweeps.paper:i2c_time_cell",
                          {**common, "inference": name, "iterations": iterations}))
        cells.append(Cell(f"floor/{slug}", "i2c_fg.sweeps.paper:floor_cell", {**common, "inference": name}))
    if not quick:
        for method in ("ilqr", "me_ilqg"):
            cells.append(Cell(f"baseline/{method}", "i2c_fg.sweeps.paper:baseline_time_cell",
                              {**common, "method": method}))
    return cells


def time_summary(table: Table) -> str:
    """Markdown: time per iteration and floor, each over iLQR's time (over linearised i2c's without iLQR)."""
    rows = {row["id"]: row for row in table.rows}
    ilqr = rows.get("baseline/ilqr", {})
    if ilqr.get("status") == "ok":
        reference, reference_name, paper_reference = ilqr["time_per_iteration"], "iLQR", 1.0
    else:
        reference, reference_name = rows.get("i2c/linearize", {}).get("time_per_iteration"), "i2c linearised"
        paper_reference = PAPER_TIME["linearize"]
    lines = [
        "# paper-time: double cart-pole, time per iteration", "",
        f"Median wall time of one iteration (EM for i2c; backward pass, line search and rollout for the "
        f"baselines; mean beside it) and the dynamics floor (T batched calls of f on the backend's own number "
        f"of points, fastest of 5), relative to {reference_name}'s median. The paper's ratios (averages) are "
        f"relative to iLQR"
        + ("" if reference_name == "iLQR" else f", divided here by its linearised i2c's {paper_reference}")
        + ". Wall times depend on what else the cores run (run with --workers 1 on a quiet machine for "
        "timing); the paper's ratios are from other code and another machine, not the same experiment.", "",
        "| method | points | iterations | ms / iteration | mean ms | relative | paper | floor ms | floor relative | "
        "floor / iteration | status |",
        "|---|---|---|---|---|---|---|---|---|---|---|",
    ]
    entries = [(f"i2c {name}", f"i2c/{name.replace(':', '')}", f"floor/{name.replace(':', '')}", name)
               for name in TIME_BACKENDS] + [(m, f"baseline/{m}", None, m) for m in ("ilqr", "me_ilqg")]
    for label, key, floor_key, paper_key in entries:
        row = rows.get(key)
        if row is None:
            continue
        floor = rows.get(floor_key, {}) if floor_key else {}
        per = row.get("time_per_iteration")
        floor_time = floor.get("time_floor")
        relative = f"{per / reference:.3f}" if per is not None and reference else ""
        mean = row.get("time_mean_iteration")
        lines.append(
            f"| {label} | {floor.get('points', '')} | {row.get('iterations') or ''} | "
            f"{'' if per is None else f'{1e3 * per:.2f}'} | {'' if mean is None else f'{1e3 * mean:.2f}'} | "
            f"{relative} | "
            f"{PAPER_TIME[paper_key] / paper_reference:.2f} | "
            f"{'' if floor_time is None else f'{1e3 * floor_time:.3f}'} | "
            f"{f'{floor_time / reference:.4f}' if floor_time is not None and reference else ''} | "
            f"{f'{floor_time / per:.3f}' if floor_time is not None and per else ''} | {row['status']} |")
    lines += _failures(table)
    return "\n".join(lines) + "\n"


def _failures(table: Table) -> list[str]:
    if not table.failed:
        return []
    return ["", "## Failed cells", ""] + [f"- `{row['id']}`: {row['error']}" for row in table.failed]


def table_sweep(quick: bool = False) -> Sweep:
    """The paper-table sweep (see the module docstring)."""
    return Sweep("paper-table", table_cells(quick), table_summary)


def time_sweep(quick: bool = False) -> Sweep:
    """The paper-time sweep (see the module docstring)."""
    return Sweep("paper-time", time_cells(quick), time_summary)
