"""E-step speed: per EM iteration against the dynamics floor, Gauss-Hermite(4) memory, the linear E-step.

For each task (pendulum T = 100, cart-pole T = 500, double cart-pole T = 250, quadcopter T = 100) and
backend: the median wall time of an EM iteration (the solver's own history) with the task's dynamics and
cost features as plain batched numpy callables (the user's case: the compiled sweep calls them back) and
with the compiled (numba) model functions (the whole sweep compiled); the dynamics floor, T calls of the
numpy f on the backend's points; and their ratio (then, for the tasks with cost features, the time of the
user's f and h together, T calls of each: h is called every step too). Beside them, as the recorded
reference, the research code's figures (the authors' public code JoeMWatson/input-inference-for-control,
which is not part of this project: measured side by side with i2c_fg on this machine class on 2026-12-14,
one BLAS thread, 44.7 / 254 / 186 ms per cubature iteration). Then Gauss-Hermite(4) on the double
cart-pole (16,384 points per step) with the peak resident memory of the process that runs it (the library
and numba included) and the time of its compiled f and h alone, the linear E-step per time step at dx = 4,
du = 2, T = 1000, the first-call compile time (empty numba cache vs. loaded from it), and multi-start: the
median wall time of one lock-step EM iteration of all B = 1, 8, 32 starts (``I2C(task, starts=B)``) on the
pendulum and the double cart-pole, with the built-in numba models and with the numpy models, batched (the
starts swept in one compiled call, each model function called once per step on all their points) and one
by one. One BLAS thread (OPENBLAS_NUM_THREADS=1 unless set): the matrices are tiny.

    python benchmarks/speed.py [--iterations N] [--skip-gh] [--multistart-iterations N] [--multistart-only]
"""

from __future__ import annotations

import argparse
import os
import resource
import subprocess
import sys
import time
from pathlib import Path

os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")  # one BLAS thread: tiny matrices (set before numpy loads)

import numpy as np  # noqa: E402

import i2c_fg as i2c
from i2c_fg import kernels
from i2c_fg.estep import estep
from i2c_fg.tasks import cartpole, double_cartpole, pendulum, poles, quadcopter

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "tests"))
from conftest import to_graph  # noqa: E402
from reference import random_problem  # noqa: E402

#: Research code ms per cubature EM iteration, recorded side by side (see the docstring).
RESEARCH_MS = {"pendulum": 44.7, "cartpole": 254.0, "double_cartpole": 186.0}
TASKS = ("pendulum", "cartpole", "double_cartpole", "quadcopter")
#: The issue's goals for the compiled model, ms per EM iteration (100x the research code's).
GOAL_MS = {"pendulum": 0.45, "cartpole": 2.5, "double_cartpole": 1.9}


def numpy_model(name: str):
    """The task's numpy dynamics and features (the user's case)."""
    if name == "quadcopter":  # an affine cost on [x; u]: only the dynamics are a function
        return quadcopter.PARAMS.step, None, None
    if name == "pendulum":
        def f(x, u):
            theta, thetadot = x[:, 0], x[:, 1]
            torque = np.clip(u[:, 0], -pendulum.U_MAX, pendulum.U_MAX)
            acc = (1.5 * pendulum.G / pendulum.LENGTH * np.sin(theta) - pendulum.DAMPING * thetadot
                   + 3.0 * torque / (pendulum.MASS * pendulum.LENGTH**2))
            v = thetadot + pendulum.DT * acc
            return np.stack([theta + pendulum.DT * v, v], axis=1)

        def h(x, u):
            return np.stack([np.sin(x[:, 0]), np.cos(x[:, 0]), x[:, 1], u[:, 0]], axis=1)

        def h_T(x):
            return np.stack([np.sin(x[:, 0]), np.cos(x[:, 0]), x[:, 1]], axis=1)

        return f, h, h_T
    module = {"cartpole": cartpole, "double_cartpole": double_cartpole}[name]
    params = module.PARAMS

    def f_chain(x, u):  # the closed form in numpy (PoleChainParams.accelerations), semi-implicit Euler
        k = params.poles + 1
        q, qd = x[:, :k], x[:, k:]
        qd = qd + params.dt * params.accelerations(q, qd, params.force(u))
        return np.concatenate([q + params.dt * qd, qd], axis=1)

    return f_chain, module.features, module.terminal_features


def compiled_model(name: str):
    if name == "quadcopter":
        return quadcopter.PARAMS.compiled_step(), None, None
    if name == "pendulum":
        return pendulum.dynamics, pendulum.features, pendulum.terminal_features
    params = {"cartpole": cartpole.PARAMS, "double_cartpole": double_cartpole.PARAMS}[name]
    return params.compiled_step(), poles.chain_features, poles.chain_terminal_features


def make_task(name: str, f, h, h_T):
    """The built-in task with its model functions replaced by (f, h, h_T)."""
    base = i2c.tasks.make(name)
    cost = base.cost
    dyn = i2c.FunctionDynamics(f, base.dim_x, base.dim_u, noise_cov=base.dynamics.noise_cov)
    cost = i2c.QuadraticCost(cost.target, cost.weight, h=h, terminal_target=cost.terminal_target,
                             terminal_weight=cost.terminal_weight, terminal_h=h_T)
    return i2c.Task(dyn, cost, base.x0, base.horizon, name=name, settings=base.settings,
                    action_limits=base.action_limits, dt=base.dt)


def per_iteration(task, backend, iterations: int) -> float:
    """Median seconds per EM iteration (E-step, M-step and the rollout-cost monitor; no polish)."""
    solver = i2c.I2C(task, inference=backend)
    solver.fit(iterations=2, refine=0, polish=0)  # warm-up (compilation)
    return float(np.median(solver.fit(iterations=iterations, refine=0, polish=0).history.time))


def multistart_per_iteration(task, starts: int, iterations: int, batched: bool = True) -> float:
    """Median wall time (s) of one lock-step EM iteration of all ``starts`` (E-steps, M-steps and rollouts)."""
    report = i2c.I2C(task, starts=starts, batched=batched).fit(iterations=iterations, refine=0, polish=0).starts
    return float(np.median(report.time[report.active == starts]))


MULTISTART = (1, 8, 32)


def print_multistart(iterations: int) -> None:
    print(f"\nmulti-start, cubature: ms per EM iteration of all B starts (median of {iterations}), and its ratio "
          "to B = 1")
    print("| task | model | " + " | ".join(f"B = {B}" for B in MULTISTART) + " |")
    print("|---|---|" + "---|" * len(MULTISTART))
    for name in ("pendulum", "double_cartpole"):
        numpy_task = make_task(name, *numpy_model(name))
        for label, task, batched in (("built-in numba", i2c.tasks.make(name), True),
                                     ("numpy, batched", numpy_task, True),
                                     ("numpy, one by one", numpy_task, False)):
            multistart_per_iteration(task, 2, 1, batched)  # warm-up
            ms = [1e3 * multistart_per_iteration(task, B, iterations, batched) for B in MULTISTART]
            cells = " | ".join(f"{m:.1f} ({m / ms[0]:.1f}x)" for m in ms)
            print(f"| {name} | {label} | {cells} |", flush=True)
    print("the user's numpy f and h, one call on B starts' stacked points (f: the cubature points and the rollout's "
          "row per start), us per call at B = " + " / ".join(str(B) for B in MULTISTART) + ":")
    for name in ("pendulum", "double_cartpole"):
        task, (f, h, _) = i2c.tasks.make(name), numpy_model(name)
        points = 2 * (task.dim_x + task.dim_u)
        calls = {label: [1e6 * dynamics_floor(task, B * (points + extra), g) / task.horizon for B in MULTISTART]
                 for label, g, extra in (("f", f, 1), ("h", h, 0))}
        print(f"  {name}: " + ", ".join(f"{g} " + " / ".join(f"{c:.1f}" for c in cs) for g, cs in calls.items()))


def dynamics_floor(task, points: int, f, repeats: int = 5) -> float:
    """Seconds for T calls of f on ``points`` points (the backend's points of one step)."""
    rng = np.random.default_rng(0)
    x, u = rng.standard_normal((points, task.dim_x)), rng.standard_normal((points, task.dim_u))
    best = np.inf
    for _ in range(repeats):
        start = time.perf_counter()
        for _ in range(task.horizon):
            f(x, u)
        best = min(best, time.perf_counter() - start)
    return best


def linear_per_step(repeats: int = 7) -> float:
    p = random_problem(np.random.default_rng(1000), 4, 2, T=1000, noise=0.01)
    graph = to_graph(p)
    estep(graph)
    times = []
    for _ in range(repeats):
        start = time.perf_counter()
        estep(graph)
        times.append(time.perf_counter() - start)
    return float(np.median(times)) / 1000


def gauss_hermite_child() -> tuple[float, int]:
    """Median seconds per GH(4) EM iteration on the compiled double cart-pole, and the peak RSS [KiB]."""
    task = make_task("double_cartpole", *compiled_model("double_cartpole"))
    solver = i2c.I2C(task, inference=i2c.GaussHermite(4, max_points=20_000))
    solver.fit(iterations=1, refine=0, polish=0)
    result = solver.fit(iterations=3, refine=0, polish=0)
    return float(np.median(result.history.time)), resource.getrusage(resource.RUSAGE_SELF).ru_maxrss


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--iterations", type=int, default=20)
    parser.add_argument("--skip-gh", action="store_true")
    parser.add_argument("--multistart-iterations", type=int, default=5)
    parser.add_argument("--multistart-only", action="store_true")
    parser.add_argument("--gh-child", action="store_true", help=argparse.SUPPRESS)
    args = parser.parse_args()
    if args.gh_child:
        print(*gauss_hermite_child())
        return
    if args.multistart_only:
        print_multistart(args.multistart_iterations)
        return
    start = time.perf_counter()
    warm = compiled_model("double_cartpole")
    per_iteration(make_task("double_cartpole", *warm), "cubature", 1)
    compile_s = time.perf_counter() - start
    stats = kernels._compiled_sweep().stats
    source = "loaded from the numba cache" if stats.cache_hits else "compiled (empty cache)"
    print(f"first call (double cart-pole, cubature, 3 EM iterations, kernels {source}): {compile_s:.2f} s\n")
    backends = {"cubature": lambda d: 2 * d, "unscented": lambda d: 2 * d + 1}
    print("| task | backend | numpy model ms / iter | dynamics floor ms | ratio | compiled model ms / iter | "
          "goal ms | research code ms / iter (recorded) |")
    print("|---|---|---|---|---|---|---|---|")
    with_h = []
    for name in TASKS:
        numpy_f = numpy_model(name)
        comp = compiled_model(name)
        for backend, points in backends.items():
            task = make_task(name, *numpy_f)
            ms = 1e3 * per_iteration(task, backend, args.iterations)
            floor = 1e3 * dynamics_floor(task, points(task.dim_x + task.dim_u), numpy_f[0])
            fast = 1e3 * per_iteration(make_task(name, *comp), backend, args.iterations)
            research = f"{RESEARCH_MS[name]:.1f}" if backend == "cubature" and name in RESEARCH_MS else "-"
            goal = f"{GOAL_MS[name]}" if backend == "cubature" and name in GOAL_MS else "-"
            print(f"| {name} | {backend} | {ms:.2f} | {floor:.2f} | {ms / floor:.2f} | {fast:.3f} | {goal} | "
                  f"{research} |", flush=True)
            if backend == "cubature" and numpy_f[1] is not None:  # the user's h is called T times too
                both = floor + 1e3 * dynamics_floor(task, points(task.dim_x + task.dim_u), numpy_f[1])
                with_h.append(f"{name} {both:.2f} ms ({both / floor:.2f}x the dynamics floor)")
    print("\nthe user's f and h alone (T calls of each on the cubature points): " + ", ".join(with_h))
    if not args.skip_gh:
        # in child processes, so that the peak resident memory (numba's allocations included) is the fit's own;
        # twice: the first compiles what the numba cache lacks, and LLVM's memory then counts in its peak
        (_, first_kib), (gh, peak_kib) = (
            map(float, subprocess.run([sys.executable, __file__, "--gh-child"], capture_output=True, text=True,
                                      check=True).stdout.split()) for _ in range(2))
        compiled = (f" (the first child, which compiled kernels missing from the cache: {first_kib / 2**20:.3f} GB)"
                    if first_kib > 1.2 * peak_kib else "")
        numpy_task = make_task("double_cartpole", *numpy_model("double_cartpole"))
        floor = dynamics_floor(numpy_task, 4**7, numpy_model("double_cartpole")[0], repeats=1)
        f, h, _ = compiled_model("double_cartpole")
        models = dynamics_floor(numpy_task, 4**7, f, repeats=3) + 2 * dynamics_floor(numpy_task, 4**7, h, repeats=3)
        print(f"\nGauss-Hermite(4), double cart-pole (16,384 points per step), compiled model: {gh:.3f} s per "
              f"iteration, peak resident memory of the process {peak_kib / 2**20:.3f} GB{compiled}; "
              f"numpy dynamics floor {floor:.2f} s (T calls of f on all points); the compiled f and h alone "
              f"{models:.2f} s (T calls of f and 2T of h, at the forward and at the smoothed beliefs)")
    print(f"\nlinear E-step, dx = 4, du = 2, T = 1000: {1e6 * linear_per_step():.2f} us per time step")
    print_multistart(args.multistart_iterations)


if __name__ == "__main__":
    main()
