"""The ``i2c-fg`` command.

    i2c-fg solve TASK [--inference NAME] [--iterations N] [--horizon T] [--controller MODE] [--out DIR] [--seed S]
                      [--quiet]
    i2c-fg tasks
    i2c-fg study inference [--quick] [--out DIR]

``solve`` runs EM on a registered task with per-iteration progress (iteration,
expected cost, alpha, time), rolls the posterior feedback policy out from the mean
initial state on the task's PyBullet plant (or its model, for tasks without one),
prints a summary (final state, planned and simulated cost, success) and, with
``--out``, writes: ``trajectory.png`` (smoothed states and actions with 2-sigma
bands, and the rollout), ``history.png`` (cost and alpha per iteration),
``gains.png`` (the feedback gains), ``rollout.gif`` (the PyBullet rollout,
rendered headless), ``result.npz`` (the arrays) and ``summary.json``. For linear
tasks the summary compares with exact LQR. Bad arguments exit with status 2 and a
one-line message, before any work; outputs are written to a temporary directory
and moved into DIR only when complete.
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import sys
import tempfile
from pathlib import Path

import numpy as np

from . import tasks as task_registry
from .em import CONTROLLERS, I2C
from .inference import names as backend_names
from .lqr import task_lqr


class UsageError(Exception):
    """A bad command-line argument (reported in one line, exit status 2)."""


def _parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="i2c-fg", description="Stochastic optimal control as approximate "
                                     "Bayesian input inference (i2c) on a GTSAM factor graph.")
    sub = parser.add_subparsers(dest="command", required=True)
    solve = sub.add_parser(
        "solve", help="solve a registered task with EM and report the result",
        description="Run EM on a registered task (per-iteration progress: iteration, expected cost, alpha, "
                    "time), roll the feedback policy out from the mean initial state on the task's PyBullet "
                    "plant (or its model), and print the final state, planned and simulated cost and success. "
                    "With --out DIR also write trajectory.png (2-sigma bands and the rollout), history.png "
                    "(cost and alpha per iteration), gains.png, rollout.gif (PyBullet tasks), result.npz and "
                    "summary.json; files appear only when all are written.")
    solve.add_argument("task", help="task name (see 'i2c-fg tasks')")
    solve.add_argument("--inference", default=None, help=f"inference backend: {', '.join(backend_names())} "
                       "(default: the task's recommendation)")
    solve.add_argument("--iterations", type=int, default=None, help="EM iterations (default: the task's)")
    solve.add_argument("--horizon", type=int, default=None, help="time steps (default: the task's)")
    solve.add_argument("--controller", default=None, choices=sorted(CONTROLLERS),
                       help="control prior update between iterations (default: the task's)")
    solve.add_argument("--out", type=Path, default=None, help="directory for plots, arrays and summary.json")
    solve.add_argument("--seed", type=int, default=0, help="seed of every random draw (default 0)")
    solve.add_argument("--quiet", action="store_true", help="no per-iteration progress lines")
    sub.add_parser("tasks", help="list the registered tasks")
    study = sub.add_parser("study", help="run a reproducible study (figures, CSV and Markdown tables)")
    study.add_argument("name", choices=["inference"], help="inference: Gauss-Hermite against cubature and the rest")
    study.add_argument("--quick", action="store_true", help="a small version (minutes less; used by the tests)")
    study.add_argument("--out", type=Path, default=Path("out/inference_study"), help="output directory")
    return parser


def _check_out(out: Path | None) -> None:
    """--out must be a directory we can write, or creatable under the nearest existing ancestor."""
    if out is None:
        return
    if out.exists() and not out.is_dir():
        raise UsageError(f"--out {out} exists and is not a directory")
    ancestor = out.absolute()
    while not ancestor.exists():
        ancestor = ancestor.parent
    if not ancestor.is_dir() or not os.access(ancestor, os.W_OK | os.X_OK):
        raise UsageError(f"--out {out} is not writable ({ancestor} is not a writable directory)")


def solve(args) -> dict:
    if args.task not in task_registry.names():
        raise UsageError(f"unknown task {args.task!r}; available: {', '.join(task_registry.names())}")
    if args.iterations is not None and args.iterations < 1:
        raise UsageError(f"--iterations must be >= 1, got {args.iterations}")
    if args.horizon is not None and args.horizon < 1:
        raise UsageError(f"--horizon must be >= 1, got {args.horizon}")
    if args.inference is not None and args.inference not in backend_names():
        raise UsageError(f"--inference must be one of {', '.join(backend_names())}, got {args.inference!r}")
    _check_out(args.out)

    options = {"seed": args.seed} if "seed" in task_registry.parameters(args.task) else {}
    if args.horizon is not None:
        options["horizon"] = args.horizon
    task = task_registry.make(args.task, **options)
    solver = I2C(task, inference=args.inference, controller=args.controller)
    result = solver.fit(iterations=args.iterations, progress=not args.quiet)
    post = result.posterior
    on_plant = task.params is not None
    x, u, frames = _rollout(task, result.policy, render=args.out is not None)
    summary = {
        "task": task.name,
        "iterations": int(result.history.iterations),
        "alpha": float(result.alpha),
        "planned_expected_cost": post.total_cost,
        "rollout_on": "pybullet" if on_plant else "model",
        "rollout_cost": float(task.trajectory_cost(x, u).sum()),
        "final_state": x[-1].tolist(),
        "success": None if task.success is None else bool(task.success(x[-1])),
        "time_per_iteration_s": float(np.median(result.history.time)),
    }
    lqr = None
    try:
        lqr = task_lqr(task)
    except ValueError:
        pass
    if lqr is not None:
        x_lqr, u_lqr = lqr.rollout(task.x0.mean)
        summary["lqr_cost"] = float(task.trajectory_cost(x_lqr, u_lqr).sum())
        summary["relative_cost_gap_to_lqr"] = (summary["rollout_cost"] - summary["lqr_cost"]) / summary["lqr_cost"]
        summary["max_gain_gap_to_lqr"] = float(np.abs(result.policy.K - lqr.K).max())
    _print_summary(summary)
    if args.out is not None:
        _write(args.out, task, result, x, u, frames, lqr, summary)
    return summary


def _rollout(task, policy, render: bool, frames_wanted: int = 40):
    """Noiseless closed-loop rollout of the mean policy from the mean x_0: on the PyBullet plant
    when the task has one (with rendered frames), else on the model."""
    x = np.empty((task.horizon + 1, task.dim_x))
    u = np.empty((task.horizon, task.dim_u))
    x[0] = task.x0.mean
    frames = []
    if task.params is None:
        for t in range(task.horizon):
            u[t] = policy(t, x[t])
            x[t + 1] = task.dynamics(x[t][None], u[t][None], t)[0]
        return x, u, frames
    plant = task.make_plant()
    every = max(1, task.horizon // frames_wanted)
    try:
        plant.reset(x[0])
        for t in range(task.horizon):
            if render and t % every == 0:
                frames.append(plant.render(320, 240))
            u[t] = policy(t, x[t])
            x[t + 1] = plant.step(u[t])
        if render:
            frames.append(plant.render(320, 240))
    finally:
        plant.close()
    return x, u, frames


def _print_summary(summary: dict) -> None:
    print(f"task {summary['task']}: {summary['iterations']} EM iterations, "
          f"{1e3 * summary['time_per_iteration_s']:.2f} ms per iteration, final alpha {summary['alpha']:.4g}")
    print(f"  planned expected cost {summary['planned_expected_cost']:.6g}, "
          f"rollout cost on the {summary['rollout_on']} {summary['rollout_cost']:.6g}")
    print(f"  final state {np.array2string(np.array(summary['final_state']), precision=4)}"
          + ("" if summary["success"] is None else f"  success: {summary['success']}"))
    if "lqr_cost" in summary:
        print(f"  exact LQR cost {summary['lqr_cost']:.6g}: relative gap {summary['relative_cost_gap_to_lqr']:.3e}, "
              f"max |K - K_lqr| {summary['max_gain_gap_to_lqr']:.3e}")


def _write(out: Path, task, result, x, u, frames, lqr, summary) -> None:
    """Write every output into a temporary directory, then move the files into ``out``."""
    from . import plotting

    out.mkdir(parents=True, exist_ok=True)
    with tempfile.TemporaryDirectory(dir=out) as tmp:
        tmp = Path(tmp)
        reference, label = (lqr.rollout(task.x0.mean), "LQR") if lqr is not None else ((x, u), "rollout")
        if task.params is not None:
            label = "PyBullet rollout"
        plotting.save(plotting.trajectory(result.posterior, dt=task.dt, state_names=task.state_names,
                                          action_names=task.action_names, reference=reference,
                                          reference_label=label),
                      tmp / "trajectory.png")
        plotting.save(plotting.history(result.history), tmp / "history.png")
        plotting.save(plotting.gains(result.policy, None if lqr is None else lqr.K, dt=task.dt), tmp / "gains.png")
        if frames:
            plotting.gif(frames, tmp / "rollout.gif", fps=max(1, round(len(frames) / (task.horizon * task.dt))))
        post = result.posterior
        np.savez(tmp / "result.npz", mean=post.mean, cov=post.cov, terminal_mean=post.terminal.mean,
                 terminal_cov=post.terminal.cov, expected_cost=post.expected_cost, K=result.policy.K,
                 k=result.policy.k, policy_cov=result.policy.cov, rollout_x=x, rollout_u=u,
                 alpha=result.history.alpha, cost=result.history.cost,
                 log_likelihood=result.history.log_likelihood, time=result.history.time)
        (tmp / "summary.json").write_text(json.dumps(summary, indent=2))
        for item in tmp.iterdir():
            shutil.move(str(item), out / item.name)
    print(f"  wrote {', '.join(sorted(p.name for p in out.iterdir()))} to {out}")


def main(argv: list[str] | None = None) -> int:
    args = _parser().parse_args(argv)
    try:
        if args.command == "tasks":
            for name in task_registry.names():
                task = task_registry.make(name)
                print(f"{name:16s} dx={task.dim_x} du={task.dim_u} T={task.horizon}")
            return 0
        if args.command == "study":
            _check_out(args.out)
            from .studies import inference as inference_study

            inference_study.run(args.out, quick=args.quick)
            print(f"wrote {', '.join(sorted(p.name for p in args.out.iterdir()))} to {args.out}")
            return 0
        solve(args)
        return 0
    except UsageError as error:
        print(f"i2c-fg: error: {error}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())
