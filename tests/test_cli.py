"""The i2c-fg command: outputs, summary consistency, and bad input."""

from __future__ import annotations

import json
import os
import subprocess
import sys

import numpy as np
import pytest

from i2c_fg.cli import main


def test_solve_linear_writes_every_output_and_summary_matches(tmp_path, capsys):
    out = tmp_path / "run"
    assert main(["solve", "linear", "--out", str(out), "--iterations", "5"]) == 0
    captured = capsys.readouterr()
    assert captured.err.count("iter ") == 5  # per-iteration progress
    assert "exact LQR cost" in captured.out
    names = {p.name for p in out.iterdir()}
    assert names == {"trajectory.png", "history.png", "gains.png", "result.npz", "summary.json"}
    summary = json.loads((out / "summary.json").read_text())
    arrays = np.load(out / "result.npz")
    assert summary["iterations"] == 5 == arrays["alpha"].shape[0]
    assert summary["planned_expected_cost"] == pytest.approx(arrays["expected_cost"].sum(), rel=1e-12)
    assert summary["final_state"] == pytest.approx(arrays["rollout_x"][-1].tolist())
    assert abs(summary["relative_cost_gap_to_lqr"]) < 1e-6


def test_solve_cartpole_on_a_short_horizon_writes_plots_gif_arrays_and_summary(tmp_path, capsys):
    out = tmp_path / "cp"
    assert main(["solve", "cartpole", "--horizon", "40", "--iterations", "3", "--out", str(out), "--seed", "2"]) == 0
    names = {p.name for p in out.iterdir()}
    assert names == {"trajectory.png", "history.png", "gains.png", "rollout.gif", "result.npz", "summary.json"}
    summary = json.loads((out / "summary.json").read_text())
    arrays = np.load(out / "result.npz")
    assert summary["rollout_on"] == "pybullet" and summary["iterations"] == 3 + 10  # + the task's refinement
    assert arrays["rollout_x"].shape == (41, 4) and arrays["K"].shape == (40, 1, 4)
    assert summary["rollout_cost"] == pytest.approx(_cost("cartpole", 40, arrays), rel=1e-12)
    assert summary["success"] is False  # 40 steps (0.16 s) cannot swing the pole up
    from PIL import Image

    gif = Image.open(out / "rollout.gif")
    assert gif.size == (320, 240) and gif.n_frames >= 1  # identical consecutive frames are merged


def _cost(name, horizon, arrays):
    import i2c_fg as i2c

    task = i2c.tasks.make(name, horizon=horizon)
    return task.trajectory_cost(arrays["rollout_x"], arrays["rollout_u"]).sum()


def test_tasks_lists_the_registry(capsys):
    assert main(["tasks"]) == 0
    out = capsys.readouterr().out
    assert all(name in out for name in ("linear", "pendulum", "cartpole", "double_cartpole"))


@pytest.mark.parametrize("argv, message", [
    (["solve", "unknown"], "unknown task 'unknown'"),
    (["solve", "linear", "--iterations", "-2"], "--iterations must be >= 1"),
    (["solve", "linear", "--inference", "psychic"], "--inference must be one of"),
    (["solve", "cartpole", "--horizon", "0"], "--horizon must be >= 1"),
])
def test_bad_input_exits_nonzero_with_one_line(argv, message, capsys, tmp_path):
    argv = argv + ["--out", str(tmp_path / "never")]
    assert main(argv) == 2
    err = capsys.readouterr().err.strip()
    assert message in err and len(err.splitlines()) == 1
    assert not (tmp_path / "never").exists()


def test_unwritable_out_dir(tmp_path, capsys):
    locked = tmp_path / "locked"
    locked.mkdir()
    locked.chmod(0o500)
    try:
        if os.access(locked, os.W_OK):  # root ignores permission bits: use a path under a file instead
            target = tmp_path / "a_file"
            target.write_text("x")
            out = target / "sub"
        else:
            out = locked / "sub"
        assert main(["solve", "linear", "--out", str(out)]) == 2
        assert "--out" in capsys.readouterr().err
    finally:
        locked.chmod(0o700)


def test_console_script_help():
    proc = subprocess.run([sys.executable, "-m", "i2c_fg.cli", "--help"], capture_output=True, text=True)
    assert proc.returncode == 0 and "solve" in proc.stdout
