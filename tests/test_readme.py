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
