"""The i2c-fg command as a user meets it: outputs, summaries, bad input, unwritable targets, interrupts."""

from __future__ import annotations

import json
import os
import re
import signal
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from PIL import Image, ImageSequence

import i2c_fg as i2c
from i2c_fg import plotting
from i2c_fg.cli import main

ROOT = Path(__file__).resolve().parents[1]
ENV = {**os.environ, "PYTHONPATH": str(ROOT) + os.pathsep + os.environ.get("PYTHONPATH", "")}
LINEAR = ["solve", "linear", "--iterations", "2", "--horizon", "10", "--quiet"]


def cli(*argv: str, cwd: Path | None = None) -> subprocess.CompletedProcess:
    """The command as a user runs it: a fresh interpreter."""
    return subprocess.run([sys.executable, "-m", "i2c_fg.cli", *argv], capture_output=True, text=True, env=ENV,
                          cwd=cwd, timeout=300)


def one_line_error(proc: subprocess.CompletedProcess, code: int, message: str) -> str:
    err = proc.stderr.strip()
    assert proc.returncode == code, proc.stderr
    assert len(err.splitlines()) == 1 and "Traceback" not in err, err
    assert message in err, err
    return err


def no_leftovers(parent: Path) -> None:
    """Nothing half-written: no staging or probe directories beside the target."""
    assert not [p.name for p in parent.iterdir() if p.name.startswith(".i2c-fg-")]


# ---- outputs --------------------------------------------------------------------------------------------------

def test_solve_linear_writes_every_output_and_summary_matches(tmp_path, capsys):
    out = tmp_path / "run"
    assert main(["solve", "linear", "--out", str(out), "--iterations", "5"]) == 0
    captured = capsys.readouterr()
    assert captured.err.count("iter ") == 5  # per-iteration progress
    assert "linear: 5 EM iterations (feedback controller" in captured.out  # the plan, up front
    assert "exact LQR cost" in captured.out and "rollout cost on the model" in captured.out
    names = {"trajectory.png", "history.png", "gains.png", "result.npz", "summary.json"}
    assert {p.name for p in out.iterdir()} == names
    assert f"wrote {', '.join(sorted(names))} to {out}" in captured.out  # exactly what was written
    summary = json.loads((out / "summary.json").read_text())
    arrays = np.load(out / "result.npz")
    assert summary["iterations"] == 5 == arrays["alpha"].shape[0]
    assert summary["planned_expected_cost"] == pytest.approx(arrays["expected_cost"].sum(), rel=1e-12)
    assert summary["final_state"] == pytest.approx(arrays["rollout_x"][-1].tolist())
    assert abs(summary["relative_cost_gap_to_lqr"]) < 1e-6
    assert summary["version"] == i2c.__version__ and summary["seed"] == 0 and summary["backend"] == "Cubature()"
    assert summary["settings"]["controller"] == "feedback" and summary["settings"]["initial_alpha"] == 300.0
    assert summary["task_parameters"]["horizon"] == 60 and summary["task_parameters"]["plant"] is None
    assert summary["phases"]["em"]["iterations"] == 5 and summary["phases"]["refine"]["iterations"] == 0
    assert summary["phases"]["em"]["wall_time_s"] == pytest.approx(arrays["time"].sum(), rel=1e-12)
    # every column of the history, under its own name
    assert set(i2c.em.History._fields) <= set(arrays.files)
    assert arrays["phase"].tolist() == ["em"] * 5 and arrays["rollout_cost"].shape == (5,)
    assert np.isnan(arrays["beta"]).all() and np.isnan(arrays["terminal_kl"]).all()  # no terminal distribution


def test_the_summary_reports_what_the_polish_ran(tmp_path, capsys):
    out = tmp_path / "pendulum"
    assert main(["solve", "pendulum", "--quiet", "--out", str(out)]) == 0
    stdout = capsys.readouterr().out
    polish = json.loads((out / "summary.json").read_text())["phases"]["polish"]
    direct = i2c.I2C(i2c.tasks.make("pendulum")).fit()
    assert direct.polish.iterations > 1 and direct.history.phase[-1] == "polish"  # measured: 67 iterations, kept
    assert (polish["iterations"], polish["converged"], polish["kept"]) == (direct.polish.iterations,
                                                                           direct.polish.converged, True)
    assert f"+ polish ({direct.polish.iterations} Gauss-Newton iterations, kept)" in stdout


def test_cartpole_writes_a_real_time_gif_and_a_refine_phase(tmp_path, capsys):
    out = tmp_path / "cp"
    assert main(["solve", "cartpole", "--horizon", "40", "--iterations", "3", "--refine", "1", "--out", str(out),
                 "--seed", "2", "--quiet", "--polish", "0"]) == 0
    stdout = capsys.readouterr().out
    assert "then 1 refining iteration (feedback controller, alpha fixed)" in stdout
    assert "rollout cost on the PyBullet plant" in stdout
    names = {p.name for p in out.iterdir()}
    assert names == {"trajectory.png", "history.png", "gains.png", "rollout.gif", "result.npz", "summary.json"}
    summary = json.loads((out / "summary.json").read_text())
    arrays = np.load(out / "result.npz")
    assert summary["rollout_on"] == "pybullet" and summary["iterations"] == 4
    assert summary["phases"]["em"]["iterations"] == 3 and summary["phases"]["refine"]["iterations"] == 1
    assert summary["task_parameters"]["plant"]["gear"] == 1.0 and summary["seed"] == 2
    assert arrays["rollout_x"].shape == (41, 4) and arrays["K"].shape == (40, 1, 4)
    task = i2c.tasks.make("cartpole", horizon=40)
    assert summary["rollout_cost"] == pytest.approx(task.trajectory_cost(arrays["rollout_x"], arrays["rollout_u"])
                                                    .sum(), rel=1e-12)
    assert summary["success"] is False  # 40 steps (0.16 s) cannot swing the pole up
    gif = Image.open(out / "rollout.gif")
    durations = [frame.info["duration"] for frame in ImageSequence.Iterator(gif)]
    # 40 steps of 4 ms shown in real time (0.16 s), then the final state held for 1 s
    assert sum(durations[:-1]) == 160 and durations[-1] == 1000


@pytest.mark.parametrize("horizon, dt", [(500, 0.004), (250, 0.008), (100, 0.05), (37, 0.0133)])
def test_gif_frame_durations_sum_to_the_rollout_duration(horizon, dt):
    steps, durations = plotting.frame_times(horizon, dt)
    assert steps[0] == 0 and np.all(np.diff(steps) == steps[1] - steps[0])
    assert np.all(durations % 10 == 0) and np.all(durations >= 20)  # the GIF clock; no browser slow-down
    # cumulative rounding: the total is the rollout's duration to the nearest 10 ms, whatever the frame count
    assert abs(durations.sum() - 1e3 * horizon * dt) <= 5.0


def test_chain_frames_have_a_fixed_camera_and_real_time_durations():
    x = np.zeros((26, 4))
    x[:, 0] = np.linspace(0.0, 1.0, 26)  # the cart travels a metre
    frames, durations = plotting.chain_frames(x, 0.04, (0.5,), hold_s=0.0)
    assert sum(durations) == 1000 and len(frames) == 25
    held, held_durations = plotting.chain_frames(x, 0.04, (0.5,), hold_s=0.5)
    assert held_durations[-1] == 500 and sum(held_durations[:-1]) == 1000
    # fixed camera: the rail's tick marks stay put, so the first and last frame differ where the cart is,
    # and a frame's bottom strip (tick labels) is the same in every frame
    first, last = frames[0].astype(int), frames[-1].astype(int)
    assert np.abs(first - last).sum() > 0
    assert np.array_equal(frames[0][-40:], frames[-1][-40:])


def test_history_marks_the_refine_phase_and_keeps_nearly_constant_series_readable():
    n = 12
    hist = i2c.History(np.full(n, 300.0), 28144.8 + 1e-3 * np.arange(n)[::-1], -4.2e6 + np.arange(n), np.ones(n))
    fig = plotting.history(hist, refine_from=9)
    cost_ax, alpha_ax, ll_ax = fig.axes
    assert cost_ax.get_yscale() == "linear" and "log p(z*" in ll_ax.get_title()
    fig.canvas.draw()
    labels = [t.get_text() for t in cost_ax.get_yticklabels() if t.get_text()]
    assert len(set(labels)) == len(labels) > 2  # distinct ticks, the 2.81448e4 carried by the offset
    assert any("refine" in str(h.get_label()) for h in cost_ax.patches)
    plotting.plt.close(fig)
    steep = i2c.History(np.ones(3), np.array([1e5, 1e3, 1e1]), np.zeros(3), np.ones(3))
    fig = plotting.history(steep)
    assert fig.axes[0].get_yscale() == "log" and not fig.axes[0].patches
    plotting.plt.close(fig)


# ---- targets: probed, fresh, replaced as a whole --------------------------------------------------------------

def test_out_where_files_cannot_be_created_is_refused_before_any_work(tmp_path):
    proc = cli(*LINEAR[:-1], "--out", "/proc/i2c_fg_out")  # /proc: even root cannot create files there
    one_line_error(proc, 2, "--out /proc/i2c_fg_out is not writable: cannot create files in /proc")
    assert "iter " not in proc.stderr and proc.stdout == ""


@pytest.mark.parametrize("target, message", [
    ("a_file/sub", "is not a directory"),
    ("", "--out must name a directory, got an empty string"),
    (".", "is the current directory"),
])
def test_out_that_names_no_new_directory_is_refused(target, message, tmp_path, capsys, monkeypatch):
    (tmp_path / "a_file").write_text("x")
    monkeypatch.chdir(tmp_path)
    assert main([*LINEAR, "--out", target]) == 2
    captured = capsys.readouterr()
    assert message in captured.err and len(captured.err.strip().splitlines()) == 1 and captured.out == ""


def test_a_reused_directory_is_refused_without_force_and_replaced_as_a_whole_with_it(tmp_path, capsys):
    out = tmp_path / "run"
    (out / "summary.json").mkdir(parents=True)  # a directory in the way of the summary
    (out / "rollout.gif").write_bytes(b"stale")
    one_line_error(cli(*LINEAR, "--out", str(out)), 2, "is not empty; use --force")
    assert (out / "rollout.gif").read_bytes() == b"stale"
    assert main([*LINEAR, "--out", str(out), "--force"]) == 0
    written = ["gains.png", "history.png", "result.npz", "summary.json", "trajectory.png"]
    assert sorted(p.name for p in out.iterdir()) == written
    assert f"wrote {', '.join(written)} to {out}" in capsys.readouterr().out
    assert json.loads((out / "summary.json").read_text())["task"] == "linear"
    no_leftovers(tmp_path)
    empty = tmp_path / "empty"
    empty.mkdir()
    assert main([*LINEAR, "--out", str(empty)]) == 0 and (empty / "summary.json").is_file()


def test_a_write_failure_after_the_solve_is_one_line_and_the_result_is_kept(tmp_path, capsys, monkeypatch):
    def disk_full(fig, path):
        raise OSError(28, "No space left on device")

    monkeypatch.setattr(plotting, "save", disk_full)
    out = tmp_path / "deep" / "run"
    assert main([*LINEAR, "--out", str(out)]) == 1
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and f"could not write --out {out} (No space left on device)" in err
    kept = Path(re.search(r"is kept in (\S+)$", err).group(1))
    try:
        assert sorted(p.name for p in kept.iterdir()) == ["result.npz", "summary.json"]
        assert json.loads((kept / "summary.json").read_text())["task"] == "linear"
    finally:
        for p in kept.iterdir():
            p.unlink()
        kept.rmdir()
    assert not (tmp_path / "deep").exists()
    no_leftovers(tmp_path)


# ---- interrupts: one line, exit 130, nothing half-written --------------------------------------------------------

def _interrupt_after(argv: list[str], marker: str, cwd: Path) -> subprocess.CompletedProcess:
    """Start the command, send SIGINT once ``marker`` appears on its stderr or stdout, wait."""
    proc = subprocess.Popen([sys.executable, "-u", "-m", "i2c_fg.cli", *argv], stdout=subprocess.PIPE,
                            stderr=subprocess.STDOUT, text=True, env=ENV, cwd=cwd)
    seen = []
    for line in proc.stdout:
        seen.append(line)
        if marker in line:
            proc.send_signal(signal.SIGINT)
            break
    rest, _ = proc.communicate(timeout=120)
    return subprocess.CompletedProcess(argv, proc.returncode, "".join(seen), rest)


def test_ctrl_c_during_the_solve_prints_one_line_and_writes_nothing(tmp_path):
    out = tmp_path / "run"
    proc = _interrupt_after(["solve", "pendulum", "--out", str(out)], "iter    3/", tmp_path)
    assert proc.returncode == 130, proc.stderr
    # an iteration takes ~1 ms: the solve's own lines may still come before the signal lands; then exactly
    # one line, the last, and no traceback
    lines = proc.stderr.strip().splitlines()
    assert lines[-1] == "i2c-fg: interrupted; nothing written", proc.stderr
    assert lines.count(lines[-1]) == 1 and "Traceback" not in proc.stderr, proc.stderr
    assert not out.exists()
    no_leftovers(tmp_path)


def test_ctrl_c_while_writing_leaves_no_directory(tmp_path, capsys, monkeypatch):
    def interrupted(fig, path):
        raise KeyboardInterrupt

    monkeypatch.setattr(plotting, "save", interrupted)
    out = tmp_path / "new" / "run"
    assert main([*LINEAR, "--out", str(out)]) == 130
    assert capsys.readouterr().err.strip() == "i2c-fg: interrupted; nothing written"
    assert not (tmp_path / "new").exists()
    no_leftovers(tmp_path)


def test_ctrl_c_during_a_study_leaves_no_partial_output(tmp_path):
    out = tmp_path / "study"
    proc = _interrupt_after(["study", "inference", "--quick", "--out", str(out)], "1/4", tmp_path)
    assert proc.returncode == 130, proc.stderr
    lines = proc.stderr.strip().splitlines()  # a later stage's line may come before the signal lands
    assert lines[-1] == "i2c-fg: interrupted; nothing written", proc.stderr
    assert lines.count(lines[-1]) == 1 and "Traceback" not in proc.stderr, proc.stderr
    assert not out.exists()
    no_leftovers(tmp_path)


# ---- inputs ----------------------------------------------------------------------------------------------------

@pytest.mark.parametrize("argv, message", [
    (["solve", "unknown"], "unknown task 'unknown'"),
    (["solve", "linear", "--iterations", "-2"], "--iterations must be >= 1"),
    (["solve", "linear", "--refine", "-1"], "--refine must be >= 0, got -1"),
    (["solve", "linear", "--tol", "0"], "--tol must be a finite number > 0"),
    (["solve", "linear", "--max-time", "-5"], "--max-time must be a finite number > 0"),
    (["solve", "linear", "--inference", "psychic"], "--inference must be one of"),
    (["solve", "cartpole", "--horizon", "0"], "--horizon must be >= 1"),
    (["solve", "linear", "--seed", "-1"], "--seed must be >= 0, got -1"),
    (["solve", "pendulum", "--seed", "-1"], "--seed must be >= 0, got -1"),
    (["solve", "pendulum", "--starts", "0"], "--starts must be >= 1, got 0"),
    (["solve", "pendulum", "--method", "ilqr", "--starts", "2"], "--starts are options of i2c, not of ilqr"),
])
def test_bad_input_exits_2_with_one_line_before_any_work(argv, message, capsys, tmp_path):
    assert main(argv + ["--out", str(tmp_path / "never")]) == 2
    captured = capsys.readouterr()
    assert message in captured.err and len(captured.err.strip().splitlines()) == 1
    assert captured.out == "" and not (tmp_path / "never").exists()


def test_the_plan_shows_the_refine_phase_and_refine_can_be_turned_off(capsys):
    assert main(["solve", "double_cartpole", "--horizon", "4", "--iterations", "1", "--quiet"]) == 0
    out = capsys.readouterr().out
    assert out.startswith("double_cartpole: 1 EM iteration (expert controller")
    assert "then 10 refining iterations (feedback controller, alpha fixed)" in out.splitlines()[0]
    assert re.search(r"1 EM iterations \+ ([1-9]|10) refining", out)  # refine stops when the rollout stalls
    assert main(["solve", "double_cartpole", "--horizon", "4", "--iterations", "1", "--refine", "0",
                 "--quiet"]) == 0
    assert "no refining iterations" in capsys.readouterr().out


def test_tol_stops_the_first_phase_as_fit_does(tmp_path):
    out = tmp_path / "tol"
    assert main(["solve", "linear", "--iterations", "30", "--tol", "1e-7", "--quiet", "--out", str(out)]) == 0
    summary = json.loads((out / "summary.json").read_text())
    direct = i2c.I2C(i2c.tasks.make("linear")).fit(iterations=30, tol=1e-7)
    assert summary["iterations"] == direct.history.iterations < 30
    assert summary["planned_expected_cost"] == direct.posterior.total_cost


def test_max_time_bounds_the_solve(tmp_path):
    """5000 pendulum iterations take about 10 s: the budget stops them."""
    out = tmp_path / "budget"
    proc = cli("solve", "pendulum", "--iterations", "5000", "--max-time", "0.3", "--quiet", "--out", str(out))
    assert proc.returncode == 0, proc.stderr
    summary = json.loads((out / "summary.json").read_text())
    assert summary["settings"]["max_time_s"] == 0.3 and summary["iterations"] < 5000


def test_seed_reaches_the_monte_carlo_backend(tmp_path):
    costs = {}
    for seed in (1, 2):
        out = tmp_path / f"seed{seed}"
        argv = ["solve", "pendulum", "--horizon", "15", "--iterations", "2", "--inference", "monte_carlo",
                "--seed", str(seed), "--quiet", "--out", str(out)]
        assert main(argv) == 0
        summary = json.loads((out / "summary.json").read_text())
        task = i2c.tasks.make("pendulum", horizon=15, seed=seed)
        direct = i2c.I2C(task, inference=i2c.MonteCarlo(seed=seed)).fit(iterations=2)
        assert summary["planned_expected_cost"] == direct.posterior.total_cost
        assert summary["backend"] == f"MonteCarlo(samples=1000, seed={seed})"
        costs[seed] = summary["planned_expected_cost"]
    assert costs[1] != costs[2]


def test_starts_runs_a_seeded_multi_start_and_reports_every_start(tmp_path):
    out = tmp_path / "starts"
    proc = cli("solve", "pendulum", "--horizon", "30", "--iterations", "4", "--polish", "0", "--starts", "3",
               "--seed", "1", "--out", str(out))
    assert proc.returncode == 0, proc.stderr
    assert "; 3 starts in lock step (seeded prior means)" in proc.stdout.splitlines()[0]
    assert proc.stderr.count("start 2/3  iter") == 4 and "start 2/3  final rollout" in proc.stderr
    summary = json.loads((out / "summary.json").read_text())
    direct = i2c.I2C(i2c.tasks.make("pendulum", horizon=30, seed=1), starts=3, seed=1).fit(iterations=4, polish=0)
    assert summary["starts"]["count"] == 3 and summary["starts"]["best"] == direct.starts.best
    assert summary["starts"]["rollout_costs"] == direct.starts.rollout_cost.tolist()
    assert summary["planned_expected_cost"] == direct.posterior.total_cost
    assert f"kept start {direct.starts.best}" in proc.stdout


# ---- what people look at ------------------------------------------------------------------------------------------

def test_version_module_entry_point_and_help_texts(capsys):
    version = subprocess.run([sys.executable, "-m", "i2c_fg", "--version"], capture_output=True, text=True, env=ENV)
    assert version.returncode == 0 and version.stdout.strip() == f"i2c-fg {i2c.__version__}"
    for command, expected in ((["solve"], ["--refine", "--tol", "--max-time", "--force",
                                             "same points and weights as cubature",
                                             "when the noise-free rollout cost of the posterior controller changes"]),
                              (["study"], ["moment accuracy", "(default: out/inference_study)"])):
        with pytest.raises(SystemExit) as exit_:
            main([*command, "--help"])
        text = " ".join(capsys.readouterr().out.split())
        assert exit_.value.code == 0 and all(e in text for e in expected), text


def test_unscented_with_its_defaults_is_the_cubature_rule_as_the_help_says():
    rng = np.random.default_rng(0)
    m, L = rng.standard_normal(3), rng.standard_normal((3, 3))
    P = L @ L.T + np.eye(3)
    g = lambda x: np.stack([np.sin(x[:, 0]) * x[:, 1], np.exp(0.3 * x[:, 2])], axis=1)
    for a, b in zip(i2c.Unscented().moments(g, m, P), i2c.Cubature().moments(g, m, P)):
        assert np.abs(a - b).max() < 1e-12


def test_tasks_lists_the_registry_with_one_line_each():
    proc = cli("tasks")
    lines = proc.stdout.strip().splitlines()
    assert proc.returncode == 0 and [line.split()[0] for line in lines] == i2c.tasks.names()
    assert "Pendulum swing-up" in proc.stdout and "rollouts on the PyBullet plant" in proc.stdout
    # the descriptions start in one column, past the longest name
    starts = {len(line) - len(line[len(line.split()[0]):].lstrip()) for line in lines}
    assert len(starts) == 1 and starts.pop() > max(len(name) for name in i2c.tasks.names())


def test_solve_with_a_baseline_method_writes_the_same_outputs(tmp_path):
    """--method ilqr on the linear task: Gauss-Newton steps on a linear-quadratic problem go straight to LQR
    (the default Levenberg-Marquardt damping leaves 3e-6 relative after 3 iterations; never below LQR)."""
    out = tmp_path / "ilqr"
    proc = cli("solve", "linear", "--method", "ilqr", "--iterations", "3", "--quiet", "--out", str(out))
    assert proc.returncode == 0, proc.stderr
    summary = json.loads((out / "summary.json").read_text())
    task = i2c.tasks.make("linear")
    x, u = i2c.task_lqr(task).rollout(task.x0.mean)
    assert summary["method"] == "ilqr"
    lqr_cost = float(task.trajectory_cost(x, u).sum())
    assert lqr_cost * (1 - 1e-12) <= summary["rollout_cost"] <= lqr_cost * (1 + 1e-5)
    assert {p.name for p in out.iterdir()} == {"gains.png", "history.png", "result.npz", "summary.json",
                                               "trajectory.png"}


def test_unknown_method_and_unknown_sweep_are_one_line_errors(tmp_path):
    one_line_error(cli("solve", "linear", "--method", "newton"), 2,
                   "--method must be i2c or one of cem, ilqr, me_ilqg, sqp, got 'newton'")
    one_line_error(cli("solve", "linear", "--method", "ilqr", "--controller", "feedback"), 2,
                   "--inference, --controller, --refine, --polish, --tol and --starts are options of i2c, not of ilqr")
    one_line_error(cli("sweep", "no-such-sweep", "--out", str(tmp_path / "s")), 2, "unknown sweep 'no-such-sweep'")


def test_covariance_control_solve_writes_the_kl_and_distribution_figures(tmp_path):
    out = tmp_path / "cov"
    proc = cli("solve", "linear_covariance", "--quiet", "--out", str(out))
    assert proc.returncode == 0, proc.stderr
    summary = json.loads((out / "summary.json").read_text())
    assert summary["terminal_kl"] <= 1e-6 and "lqr_cost" not in summary  # control energy alone: no LQR reference
    assert {"kl.png", "distribution.png"} <= {p.name for p in out.iterdir()}


def test_an_output_directory_filled_while_the_run_works_is_not_replaced(tmp_path, monkeypatch):
    """--out checked empty at the start, then filled by someone else (another run, say) before the results
    are committed: without --force it is left as it is and the run says so."""
    from i2c_fg.output import OutputDir, OutputError

    monkeypatch.chdir(tmp_path)
    out = OutputDir("race", False)
    (tmp_path / "race").mkdir()
    (tmp_path / "race" / "theirs.txt").write_text("keep me")
    with pytest.raises(OutputError, match="filled while this run worked"):
        out.write(lambda staging: (staging / "ours.txt").write_text("ours"))
    assert [p.name for p in (tmp_path / "race").iterdir()] == ["theirs.txt"]
    assert not any(p.name.startswith(".i2c-fg-") for p in tmp_path.iterdir())  # no staging left behind
    forced = OutputDir("race", True)
    forced.write(lambda staging: (staging / "ours.txt").write_text("ours"))
    assert [p.name for p in (tmp_path / "race").iterdir()] == ["ours.txt"]
