"""The ``i2c-fg`` command (also ``python -m i2c_fg``).

    i2c-fg solve TASK [--inference NAME] [--iterations N] [--refine N] [--tol TOL] [--max-time S]
                      [--horizon T] [--controller MODE] [--starts B] [--seed S] [--out DIR [--force]] [--quiet]
    i2c-fg tasks
    i2c-fg study inference [--quick] [--out DIR [--force]]
    i2c-fg --version

``solve`` prints its plan (the EM phases and their controllers), runs EM on a
registered task with per-iteration progress, rolls the posterior feedback policy
out from the mean initial state without noise on the task's PyBullet plant (or its
model, for tasks without one), and prints a summary (final state, planned and
simulated cost, success; the gap to exact LQR on linear tasks).

Output directories are written as a whole: every file goes into a fresh hidden
directory beside DIR, which replaces DIR only when complete. A non-empty DIR is
refused unless ``--force`` (then it is replaced, old files and all); whether files
can be created there is probed before any work. Exit status: 0 done, 1 the
solve or the writing failed (one line on stderr; if writing fails after the solve
the result is kept in a stated temporary directory), 2 a bad argument (one line,
before any work), 130 interrupted (one line; nothing is left half-written).
"""

from __future__ import annotations

import argparse
import dataclasses
import importlib
import json
import math
import signal
import sys
import threading
from pathlib import Path

import numpy as np

from . import __version__
from . import tasks as task_registry
from .baselines import METHODS as BASELINES
from .baselines import solve as solve_baseline
from .em import CONTROLLERS, I2C
from .evaluate import evaluate
from .gaussian import NumericalError
from .inference import MonteCarlo
from .inference import names as backend_names
from .lqr import task_lqr
from .output import OutputDir, OutputError, UsageError
from .plant import make_plant
from .rollout import rollout

#: Interrupted by the user (SIGINT): the shell's 128 + 2.
EXIT_INTERRUPTED = 130
SOLVE_OUTPUTS = "trajectory.png, history.png, gains.png, rollout.gif (tasks with a plant), result.npz, summary.json"


# ---- arguments ----------------------------------------------------------------------------------------------------

def _parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="i2c-fg", description="Stochastic optimal control as approximate "
                                     "Bayesian input inference (i2c) on a GTSAM factor graph.")
    parser.add_argument("--version", action="version", version=f"%(prog)s {__version__}")
    sub = parser.add_subparsers(dest="command", required=True)
    solve = sub.add_parser(
        "solve", help="solve a registered task with EM and report the result",
        description="Print the plan (EM phases), run EM on a registered task (per-iteration progress: "
                    "iteration, expected cost, alpha, log-likelihood, time), roll the feedback policy out "
                    "without noise from the mean initial state on the task's PyBullet plant (or its model), and "
                    f"print the final state, planned and simulated cost and success. With --out DIR also write "
                    f"{SOLVE_OUTPUTS}; DIR appears only when every file is written.")
    solve.add_argument("task", help="task name (see 'i2c-fg tasks')")
    solve.add_argument("--method", default="i2c",
                       help="i2c (default) or a baseline on the same task: " + ", ".join(sorted(BASELINES))
                            + " (iLQR/box-DDP, maximum-entropy iLQG, multiple shooting with IPOPT + LQR, "
                              "cross-entropy method)")
    solve.add_argument("--inference", default=None,
                       help=f"inference backend: {', '.join(backend_names())} (default: the task's "
                            "recommendation). 'unscented' takes its defaults (alpha 1, beta 0, kappa 0), which "
                            "give the same points and weights as cubature plus a zero-weight centre: the same "
                            "rule; use the Python API (i2c_fg.Unscented(alpha, beta, kappa)) for another")
    solve.add_argument("--iterations", type=int, default=None, help="EM iterations of the first phase "
                       "(default: the task's)")
    solve.add_argument("--refine", type=int, default=None, help="refining iterations after EM: feedback "
                       "controller, alpha held fixed (default: the task's, 0 for most)")
    solve.add_argument("--polish", type=int, default=None, help="Gauss-Newton iterations about the rollout after "
                       "EM and refine, then one E-step (default: the task's; 0 turns the phase off)")
    solve.add_argument("--tol", type=float, default=None, help="stop the first phase early when the noise-free "
                       "rollout cost of the posterior controller changes by less than this relative amount "
                       "(default: run every iteration)")
    solve.add_argument("--max-time", type=float, default=None, help="wall-time budget of the solve in seconds "
                       "(default: none)")
    solve.add_argument("--horizon", type=int, default=None, help="time steps (default: the task's)")
    solve.add_argument("--controller", default=None, choices=sorted(CONTROLLERS),
                       help="control prior update between iterations (default: the task's)")
    solve.add_argument("--starts", type=int, default=None, help="multi-start: B independent EM runs in lock step, "
                       "start 0 from the task's prior, starts 1.. from seeded draws of its mean; the lowest final "
                       "rollout cost is kept and every start's cost reported (default: one ordinary fit)")
    solve.add_argument("--seed", type=int, default=0, help="seed (>= 0) of every random draw: the task's random "
                       "initial action mean (pendulum, cart-poles), the Monte Carlo backend's samples and the "
                       "priors of --starts; the linear task with a deterministic backend draws nothing (default 0)")
    solve.add_argument("--out", default=None, help="directory for plots, arrays and summary.json "
                       "(new or empty, or replaced with --force)")
    solve.add_argument("--force", action="store_true", help="replace a non-empty --out directory as a whole")
    solve.add_argument("--quiet", action="store_true", help="no per-iteration progress lines")
    sub.add_parser("tasks", help="list the registered tasks, one line each",
                   description="List the registered tasks: name, one line of description, dimensions, "
                               "horizon, time step and where rollouts run.")
    for name, (_, text) in DELEGATED.items():
        sub.add_parser(name, help=text, add_help=False)
    study = sub.add_parser(
        "study", help="run a reproducible study (figures, CSV and Markdown tables)",
        description="Run a reproducible study. inference: the inference backends (linearisation, cubature, "
                    "unscented, Gauss-Hermite, Monte Carlo) compared by moment accuracy on the paper's 2-D "
                    "example, by propagation through the double cart-pole dynamics, and in control (planned and "
                    "PyBullet costs, time per iteration); writes PNG figures, CSV tables and summary.md. The full "
                    "study takes a long time; --quick runs a small version.",
        formatter_class=argparse.ArgumentDefaultsHelpFormatter)
    study.add_argument("name", choices=["inference"], help="inference: Gauss-Hermite against cubature and the rest")
    study.add_argument("--quick", action="store_true", help="a small version (minutes less; used by the tests)")
    study.add_argument("--out", default="out/inference_study", help="output directory (new or empty, or "
                       "replaced with --force)")
    study.add_argument("--force", action="store_true", help="replace a non-empty --out directory as a whole")
    return parser


def _check_solve_arguments(args) -> None:
    if args.task not in task_registry.names():
        raise UsageError(f"unknown task {args.task!r}; available: {', '.join(task_registry.names())}")
    for name, value, minimum in (("--iterations", args.iterations, 1), ("--refine", args.refine, 0),
                                 ("--horizon", args.horizon, 1), ("--seed", args.seed, 0),
                                 ("--polish", args.polish, 0), ("--starts", args.starts, 1)):
        if value is not None and value < minimum:
            raise UsageError(f"{name} must be >= {minimum}, got {value}")
    for name, value in (("--tol", args.tol), ("--max-time", args.max_time)):
        if value is not None and not (math.isfinite(value) and value > 0):
            raise UsageError(f"{name} must be a finite number > 0, got {value}")
    if args.method != "i2c" and args.method not in BASELINES:
        raise UsageError(f"--method must be i2c or one of {', '.join(sorted(BASELINES))}, got {args.method!r}")
    if args.method != "i2c" and (args.inference, args.controller, args.refine, args.tol, args.polish,
                                 args.starts) != (None,) * 6:
        raise UsageError(f"--inference, --controller, --refine, --polish, --tol and --starts are options of i2c, "
                         f"not of {args.method}")
    if args.inference is not None and args.inference not in backend_names():
        raise UsageError(f"--inference must be one of {', '.join(backend_names())}, got {args.inference!r}")


# ---- solve --------------------------------------------------------------------------------------------------------

def solve(args) -> dict:
    _check_solve_arguments(args)
    out = None if args.out is None else OutputDir(args.out, args.force)

    make_args = {"seed": args.seed} if "seed" in task_registry.parameters(args.task) else {}
    if args.horizon is not None:
        make_args["horizon"] = args.horizon
    task = task_registry.make(args.task, **make_args)
    if args.method != "i2c":
        return _solve_baseline(args, task, make_args, out)
    inference = args.inference if args.inference is not None else task.settings.inference
    if inference == "monte_carlo":  # the only backend with random draws: --seed seeds its samples
        inference = MonteCarlo(seed=args.seed)
    elif args.inference is None:
        inference = None  # the task's recommendation, resolved by I2C
    solver = I2C(task, inference=inference, controller=args.controller, starts=args.starts,
                 seed=None if args.starts is None else args.seed)
    iterations = args.iterations if args.iterations is not None else task.settings.iterations
    refine = args.refine if args.refine is not None else task.settings.refine
    print(_plan(task, solver, iterations, refine, args.tol, args.max_time, args.polish), flush=True)
    polish = args.polish if args.polish is not None else task.settings.polish
    fit_args = {"iterations": iterations, "refine": refine, "tol": args.tol, "progress": not args.quiet,
                "polish": polish, "callback": _raise_if_interrupted}
    if args.max_time is not None:
        fit_args["max_time"] = args.max_time
    try:
        result = solver.fit(**fit_args)
    except NumericalError as error:
        raise OutputError(f"the solve failed: {error}") from None

    x, u = _rollout(task, result.policy)
    phases = _phases(result)
    summary = _summary(task, solver, result, x, u, args, make_args, iterations, refine, phases)
    lqr = None
    try:
        # a covariance-control task's cost is control energy alone: LQR's answer is u = 0, no reference
        lqr = task_lqr(task) if task.terminal_distribution is None else None
    except ValueError:
        pass
    if lqr is not None:
        x_lqr, u_lqr = lqr.rollout(task.x0.mean)
        summary["lqr_cost"] = float(task.trajectory_cost(x_lqr, u_lqr).sum())
        summary["relative_cost_gap_to_lqr"] = (summary["rollout_cost"] - summary["lqr_cost"]) / summary["lqr_cost"]
        summary["max_gain_gap_to_lqr"] = float(np.abs(result.policy.K - lqr.K).max())
    _print_summary(summary)
    if out is not None:
        arrays = _arrays(result, x, u)

        def keep(directory: Path) -> None:
            np.savez(directory / "result.npz", **arrays)
            (directory / "summary.json").write_text(json.dumps(summary, indent=2))

        names = out.write(lambda staging: _write(staging, task, result, x, u, lqr, phases, keep), keep)
        print(f"  wrote {', '.join(names)} to {out.shown}")
    return summary


def _solve_baseline(args, task, make_args: dict, out) -> dict:
    """``solve --method NAME``: a baseline on the same task, with the same rollout, summary and files."""
    options = {"seed": args.seed, "progress": not args.quiet}
    if args.iterations is not None:
        options["iterations"] = args.iterations
    print(f"{task.name}: {args.method}" + (f", {args.iterations} iterations" if args.iterations else "")
          + ", then a noise-free rollout of its controller", flush=True)
    try:
        result = solve_baseline(args.method, task, **options)
    except (NumericalError, np.linalg.LinAlgError) as error:
        raise OutputError(f"the solve failed: {error}") from None
    x, u = _rollout(task, result.policy)
    hist = result.history
    plant = task.params
    summary = {
        "task": task.name, "method": args.method, "version": __version__, "seed": args.seed,
        "settings": {"iterations": args.iterations},
        "task_parameters": {"make_arguments": _json(make_args), "horizon": task.horizon, "dt": task.dt,
                            "dim_x": task.dim_x, "dim_u": task.dim_u},
        "iterations": int(result.iterations), "converged": bool(result.converged),
        "planned_cost": float(result.cost),
        "rollout_on": "pybullet" if plant is not None else "model",
        "rollout_cost": float(task.trajectory_cost(x, u).sum()),
        "final_state": x[-1].tolist(),
        "success": None if task.success is None else bool(task.success(x[-1])),
        "wall_time_s": float(hist.time[-1]) if hist.time.size else 0.0,
    }
    where = "the PyBullet plant" if plant is not None else "the model"
    print(f"task {task.name}: {args.method}, {summary['iterations']} iterations in {summary['wall_time_s']:.3g} s, "
          f"planned cost {summary['planned_cost']:.6g}, noise-free rollout cost on {where} "
          f"{summary['rollout_cost']:.6g}" + ("" if summary["success"] is None else f", success: {summary['success']}"))
    if out is not None:
        arrays = dict(states=result.states, actions=result.actions, K=result.policy.K, k=result.policy.k,
                      policy_cov=result.policy.cov, rollout_x=x, rollout_u=u, cost=hist.cost, time=hist.time)

        def keep(directory: Path) -> None:
            np.savez(directory / "result.npz", **arrays)
            (directory / "summary.json").write_text(json.dumps(summary, indent=2))

        def fill(staging: Path) -> None:
            from . import plotting  # matplotlib only when files are written

            label = "PyBullet rollout" if plant is not None else "model rollout"
            plotting.save(plotting.rollout(x, u, dt=task.dt, state_names=task.state_names,
                                           action_names=task.action_names, label=label,
                                           title=f"{task.name}: {args.method}, noise-free {label}",
                                           note=_force_note(task)), staging / "trajectory.png")
            plotting.save(plotting.curves(np.arange(1, hist.cost.shape[0] + 1), {"cost": hist.cost}, "iteration",
                                          "cost", logy=True, title=f"{task.name}: {args.method} cost per iteration"),
                          staging / "history.png")
            if np.any(result.policy.K):
                plotting.save(plotting.gains(result.policy, None, dt=task.dt, state_names=task.state_names,
                                             action_names=task.action_names), staging / "gains.png")
            _write_gif(staging, task, x)
            keep(staging)

        names = out.write(fill, keep)
        print(f"  wrote {', '.join(names)} to {out.shown}")
    return summary


def _write_gif(staging: Path, task, x: np.ndarray) -> None:
    """The rollout as a GIF for the pole chains (the tasks with a drawing)."""
    from . import plotting

    lengths = getattr(task.params, "pole_lengths", None)  # only pole chains are drawn
    if lengths is not None:
        frames, durations = plotting.chain_frames(x, task.dt, lengths, title=f"{task.name}, PyBullet rollout "
                                                                          "(real time)")
        plotting.gif(frames, staging / "rollout.gif", durations)


def _plan(task, solver, iterations: int, refine: int, tol: float | None, max_time: float | None,
          polish: int | None = None) -> str:
    """The phases fit will run, in one line."""
    update = type(solver.alpha_update).__name__
    plan = (f"{task.name}: {iterations} EM iteration{'s' * (iterations != 1)} ({solver.controller} controller, "
            f"{update} from {solver.alpha:.4g}, {type(solver.backend).__name__})")
    plan += (f", then {refine} refining iteration{'s' * (refine != 1)} (feedback controller, alpha fixed)"
             if refine else ", no refining iterations")
    polish = solver.task.settings.polish if polish is None else polish
    polish = polish if task.terminal_distribution is None else 0
    if polish:
        plan += f", then up to {polish} Gauss-Newton iterations about the rollout and one E-step (polish)"
    if tol is not None:
        plan += f"; EM stops early at a relative change of the rollout cost below {tol:g}"
    if max_time is not None:
        plan += f"; time budget {max_time:g} s"
    if solver.starts is not None:
        plan += (f"; {len(solver.starts)} starts in lock step (seeded prior means), the lowest final rollout cost "
                 "kept")
    return plan


def _phases(result) -> dict:
    """Iterations and wall time per phase: "em" and "refine" from the history's phase column; "polish" what it
    ran (``result.polish``): its Gauss-Newton iterations, whether they converged, whether the polished
    controller was kept (then the history's last entry is its E-step, and the wall time that entry's)."""
    history = result.history
    phases = {name: {"iterations": int(np.sum(history.phase == name)),
                     "wall_time_s": float(history.time[history.phase == name].sum())} for name in ("em", "refine")}
    polished, kept = result.polish, bool(np.any(history.phase == "polish"))
    phases["polish"] = {"iterations": 0 if polished is None else int(polished.iterations),
                        "converged": None if polished is None else bool(polished.converged),
                        "kept": kept,
                        "wall_time_s": (float(history.time[history.phase == "polish"].sum()) if kept
                                        else 0.0 if polished is None else float(polished.time))}
    return phases


def _rollout(task, policy) -> tuple[np.ndarray, np.ndarray]:
    """The noiseless closed-loop rollout of the mean policy from the mean x_0: on the PyBullet plant
    when the task has one, else on the model."""
    if task.params is None:
        return rollout(task, policy, task.x0.mean)
    plant = make_plant(task)
    try:
        return rollout(task, policy, task.x0.mean, plant=plant)
    finally:
        plant.close()


def _json(value):
    """A JSON-ready copy: arrays as lists, numpy scalars as numbers, other objects by their repr."""
    if isinstance(value, dict):
        return {str(k): _json(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [_json(v) for v in value]
    if isinstance(value, np.ndarray):
        return value.tolist()
    if isinstance(value, (np.integer, np.floating, np.bool_)):
        return value.item()
    if value is None or isinstance(value, (bool, int, float, str)):
        return value
    return repr(value)


def _summary(task, solver, result, x, u, args, make_args, iterations, refine, phases) -> dict:
    post = result.posterior
    plant = task.params
    stochastic = solver.stochastic
    return {
        "task": task.name,
        "version": __version__,
        "seed": args.seed,
        "backend": repr(solver.backend),
        "settings": {"iterations": iterations, "refine": refine, "tol": args.tol, "max_time_s": args.max_time,
                     "controller": solver.controller, "alpha_update": repr(solver.alpha_update),
                     "initial_alpha": solver.alpha, "stochastic": bool(stochastic),
                     "control_prior_mean_0": _json(solver.prior.k[0]),
                     "control_prior_cov_0": _json(solver.prior.cov[0])},
        "task_parameters": {"make_arguments": _json(make_args), "horizon": task.horizon, "dt": task.dt,
                            "dim_x": task.dim_x, "dim_u": task.dim_u,
                            "action_limits": None if task.action_limits is None else _json(task.action_limits),
                            "x0_mean": _json(task.x0.mean),
                            "plant": None if plant is None else _json(dataclasses.asdict(plant))},
        "phases": phases,
        "iterations": int(result.history.iterations),
        "alpha": float(result.alpha),
        "terminal_kl": (None if task.terminal_distribution is None
                        else float(result.history.terminal_kl[-1])),
        "planned_expected_cost": post.total_cost,
        "rollout_on": "pybullet" if plant is not None else "model",
        "rollout_cost": float(task.trajectory_cost(x, u).sum()),
        "final_state": x[-1].tolist(),
        "success": None if task.success is None else bool(task.success(x[-1])),
        "time_per_iteration_s": float(np.median(result.history.time)),
        "starts": None if result.starts is None else {
            "count": result.starts.count, "best": result.starts.best,
            "rollout_costs": [None if not math.isfinite(c) else float(c) for c in result.starts.rollout_cost],
            "failed": list(result.starts.failed),
            "time_per_iteration_s": float(np.median(result.starts.time))},
    }


def _print_summary(summary: dict) -> None:
    phases = summary["phases"]
    refine = phases["refine"]["iterations"]
    polish = phases["polish"]
    polished = (f" + polish ({polish['iterations']} Gauss-Newton iterations, "
                f"{'kept' if polish['kept'] else 'not kept: no lower rollout cost'})") if polish["iterations"] else ""
    print(f"task {summary['task']}: {phases['em']['iterations']} EM iterations"
          + (f" + {refine} refining" if refine else "") + polished
          + f", {1e3 * summary['time_per_iteration_s']:.2f} ms per iteration, final alpha {summary['alpha']:.4g}")
    where = "the PyBullet plant" if summary["rollout_on"] == "pybullet" else "the model"
    print(f"  planned expected cost {summary['planned_expected_cost']:.6g}, "
          f"noise-free rollout cost on {where} {summary['rollout_cost']:.6g}")
    print(f"  final state {np.array2string(np.array(summary['final_state']), precision=4)}"
          + ("" if summary["success"] is None else f"  success: {summary['success']}"))
    starts = summary["starts"]
    if starts is not None:
        costs = ", ".join("failed" if c is None else f"{c:.6g}" for c in starts["rollout_costs"])
        print(f"  {starts['count']} starts, {1e3 * starts['time_per_iteration_s']:.2f} ms per iteration of all: "
              f"final rollout costs (model) {costs}; kept start {starts['best']}")
    if "lqr_cost" in summary:
        print(f"  exact LQR cost {summary['lqr_cost']:.6g}: relative gap {summary['relative_cost_gap_to_lqr']:.3e}, "
              f"max |K - K_lqr| {summary['max_gain_gap_to_lqr']:.3e}")


def _arrays(result, x, u) -> dict:
    """result.npz: the posterior, the policy, the rollout and every column of the history (alpha, cost,
    log_likelihood, time, beta, terminal_kl, rollout_cost, phase), under the history's own names."""
    post = result.posterior
    history = {name: column for name, column in result.history._asdict().items() if column is not None}
    return dict(mean=post.mean, cov=post.cov, terminal_mean=post.terminal.mean, terminal_cov=post.terminal.cov,
                expected_cost=post.expected_cost, K=result.policy.K, k=result.policy.k,
                policy_cov=result.policy.cov, rollout_x=x, rollout_u=u, **history)


def _force_note(task) -> str | None:
    """What a cart's force command means in newtons."""
    plant = task.params
    if plant is None or not hasattr(plant, "gear"):  # only the cart-pole chains have a force command
        return None
    gear = "" if plant.gear == 1 else f"{plant.gear:g} "
    return (f"u is the force command: the cart is pushed with {gear}clip(u, -{plant.force_limit:g}, "
            f"{plant.force_limit:g}) N")


def _write(staging: Path, task, result, x, u, lqr, phases, keep) -> None:
    """Every output of ``solve`` into the staging directory."""
    from . import plotting  # matplotlib only when files are written

    on_plant = task.params is not None
    reference, label = ((x, u), "PyBullet rollout") if on_plant else (
        (lqr.rollout(task.x0.mean), "exact LQR") if lqr is not None else ((x, u), "model rollout"))
    plotting.save(plotting.trajectory(result.posterior, dt=task.dt, state_names=task.state_names,
                                      action_names=task.action_names, reference=reference, reference_label=label,
                                      title=f"{task.name}: smoothed states and actions ({plotting.BAND} bands) "
                                            f"and the {label}", note=_force_note(task)),
                  staging / "trajectory.png")
    refine_from = phases["em"]["iterations"] if phases["refine"]["iterations"] else None
    plotting.save(plotting.history(result.history, refine_from=refine_from, title=f"{task.name}: EM history"),
                  staging / "history.png")
    plotting.save(plotting.gains(result.policy, None if lqr is None else lqr.K, reference_label="exact LQR",
                                 dt=task.dt, state_names=task.state_names, action_names=task.action_names),
                  staging / "gains.png")
    if task.terminal_distribution is not None:  # covariance control: the distribution and the KL per iteration
        plotting.save(plotting.kl_history(result.history, title=f"{task.name}: KL(closed-loop x_T || target)"),
                      staging / "kl.png")
        sampled = evaluate(task, result.policy, rollouts=200, seed=0, sample_policy=True).states
        plotting.save(plotting.state_distribution(result.posterior, task.terminal_distribution, sampled,
                                                  state_names=task.state_names,
                                                  title=f"{task.name}: plan, target, 200 stochastic rollouts"),
                      staging / "distribution.png")
    _write_gif(staging, task, x)
    keep(staging)


# ---- tasks and study ------------------------------------------------------------------------------------------------

def _description(name: str) -> str:
    """The first line of the task module's docstring."""
    try:
        doc = importlib.import_module(f"{task_registry.__name__}.{name}").__doc__ or ""
    except ImportError:
        return ""
    return doc.strip().splitlines()[0].rstrip(".") if doc.strip() else ""


def list_tasks() -> None:
    names = task_registry.names()
    width = max(len(name) for name in names)  # the descriptions start in one column
    for name in names:
        task = task_registry.make(name)
        where = "PyBullet plant" if task.params is not None else "model"
        step = "discrete time" if task.dt == 1.0 else f"dt={task.dt:g} s"  # Task: dt = 1.0 for discrete time
        print(f"{name:{width}s}  {_description(name)}; dx={task.dim_x} du={task.dim_u} T={task.horizon} {step}, "
              f"rollouts on the {where}")


def study(args) -> None:
    out = OutputDir(args.out, args.force)
    from .studies import inference as inference_study  # the study's modules only when it runs

    names = out.write(lambda staging: inference_study.run(staging, quick=args.quick))
    print(f"wrote {', '.join(names)} to {out.shown}")


#: Commands implemented in their own modules (each has main(argv) -> int), listed in --help.
DELEGATED = {"sweep": ("i2c_fg.sweep", "run a sweep of seeded cells on dask.distributed ('i2c-fg sweep --help')"),
             "mpc": ("i2c_fg.mpc", "closed-loop receding-horizon episodes with state estimation ('i2c-fg mpc --help')")}


def main(argv: list[str] | None = None) -> int:
    argv = sys.argv[1:] if argv is None else list(argv)
    if argv and argv[0] in DELEGATED:
        try:
            return importlib.import_module(DELEGATED[argv[0]][0]).main(argv[1:])
        except KeyboardInterrupt:
            print("i2c-fg: interrupted", file=sys.stderr)
            return EXIT_INTERRUPTED
    args = _parser().parse_args(argv)
    interrupted, restore = _watch_interrupts()
    try:
        if args.command == "tasks":
            list_tasks()
        elif args.command == "study":
            study(args)
        else:
            solve(args)
        return 0
    except UsageError as error:
        print(f"i2c-fg: error: {error}", file=sys.stderr)
        return 2
    except OutputError as error:
        print(f"i2c-fg: error: {error}", file=sys.stderr)
        return 1
    except KeyboardInterrupt:
        print("i2c-fg: interrupted; nothing written", file=sys.stderr)
        return EXIT_INTERRUPTED
    except Exception:
        # a Ctrl-C that lands inside a library's own Python machinery (numba's dispatch of a compiled call
        # turns it into a TypeError, measured) is still an interruption, not a crash
        if interrupted():
            print("i2c-fg: interrupted; nothing written", file=sys.stderr)
            return EXIT_INTERRUPTED
        raise
    finally:
        restore()


#: Set by the SIGINT handler of ``main``: an interrupt that a library swallowed (numba's dispatch can, seen in a
#: clean-clone run) is raised again at the next iteration.
_INTERRUPTS: list[int] = []


def _raise_if_interrupted(*_) -> None:
    if _INTERRUPTS:
        raise KeyboardInterrupt


def _watch_interrupts():
    """Install a SIGINT handler that remembers the interrupt (then raises KeyboardInterrupt as usual);
    returns (whether one came, a function restoring the previous handler)."""
    seen = _INTERRUPTS
    seen.clear()

    def handler(signum, frame):
        seen.append(signum)
        raise KeyboardInterrupt

    if threading.current_thread() is not threading.main_thread():
        return (lambda: False), (lambda: None)
    previous = signal.signal(signal.SIGINT, handler)
    return (lambda: bool(seen)), (lambda: signal.signal(signal.SIGINT, previous))


if __name__ == "__main__":
    sys.exit(main())
