"""The README's quickstart runs, its numbers hold, and .ci/run runs the README's test command."""

from __future__ import annotations

import re
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
README = (ROOT / "README.md").read_text()


def test_quickstart_runs_and_matches_lqr(capsys):
    block = re.search(r"## Quickstart\s+```python\n(.*?)```", README, re.S).group(1)
    namespace: dict = {}
    exec(compile(block, "README quickstart", "exec"), namespace)
    result, lqr = namespace["result"], namespace["lqr"]
    assert np.abs(result.policy.K - lqr.K).max() < 1e-5
    assert namespace["u0"].shape == (1,)
    assert "max |K_i2c - K_lqr|" in capsys.readouterr().out


def test_ci_runs_the_readme_test_command():
    test_command = re.search(r"Install and run the tests.*?\n\n    (.+?)\n", README, re.S).group(1)
    ci = (ROOT / ".ci" / "run").read_text()
    # .ci/run splits the command into two lines joined by '&&'
    ci_command = " && ".join(line.strip().rstrip("&").strip() for line in ci.splitlines()
                             if line.startswith((".venv/", "python3 -m venv")))
    assert ci_command.replace(" && ", " ") .split() == test_command.replace(" && ", " ").split()


def test_the_multi_start_figures_without_the_polish_are_what_the_fits_give():
    """The README's best of 8 against start 0 without the polish (``benchmarks/multistart.py``, the default
    spread, seeds 0-2): each task's range of the best over the seeds and its start 0 (a pendulum fit takes
    0.1 s, a double cart-pole one ~2 s)."""
    import i2c_fg as i2c

    text = " ".join(README.split())
    quoted = re.search(r"seed: ([\d.]+)-([\d.]+) against ([\d.]+) on the double cart-pole, ([\d,]+)-([\d,]+) "
                       r"against ([\d,]+) on the pendulum \(seeds 0-2", text).groups()
    numbers = [float(q.replace(",", "")) for q in quoted]
    for name, (low, high, start0), digits in (("double_cartpole", numbers[:3], 2), ("pendulum", numbers[3:], 0)):
        task = i2c.tasks.make(name)
        fits = [i2c.I2C(task, starts=8, seed=seed).fit(polish=0).starts for seed in range(3)]
        best = [starts.rollout_cost[starts.best] for starts in fits]
        assert (round(min(best), digits), round(max(best), digits)) == (low, high), name
        assert {round(starts.rollout_cost[0], digits) for starts in fits} == {start0}, name
