"""Baselines the paper compares i2c with, on the same :class:`~i2c_fg.Task` and the same cost accounting.

    from i2c_fg import baselines
    result = baselines.ilqr(task)                     # or baselines.solve("ilqr", task, **options)

| name | method | controller |
|---|---|---|
| ``ilqr`` | control-limited iLQR / box-DDP, Levenberg-Marquardt, line search | feedback (certainty equivalent) |
| ``me_ilqg`` | maximum-entropy iLQG with a KL bound per iteration (dual on eta) | stochastic feedback |
| ``sqp`` | direct multiple shooting in CasADi, solved by IPOPT, TV-LQR about the optimum | feedback about the plan |
| ``cem`` | cross-entropy method over open-loop action sequences | open loop |

Each returns a :class:`BaselineResult`: the noise-free rollout of its controller from x0.mean, the controller as a
:class:`~i2c_fg.LinearGaussianPolicy` (evaluate it with :func:`i2c_fg.evaluate`), a per-iteration history and
the total cost ``task.trajectory_cost(states, actions).sum()``.
"""

from __future__ import annotations

from collections.abc import Callable
from types import MappingProxyType

from ..problem import Task
from ._common import BaselineHistory, BaselineResult
from .cem import cem
from .ilqr import ilqr
from .me_ilqg import me_ilqg

try:
    from .sqp import casadi_model, sqp
except ModuleNotFoundError as missing:  # casadi is the optional "bench" extra: everything else works without it
    if missing.name != "casadi":
        raise

    def _needs_casadi(*args, **kwargs):
        raise ModuleNotFoundError("i2c_fg.baselines.sqp needs casadi (pip install 'i2c_fg[bench]')")

    sqp = casadi_model = _needs_casadi

#: The registered baselines by name.
METHODS: MappingProxyType[str, Callable[..., BaselineResult]] = MappingProxyType(
    {"ilqr": ilqr, "me_ilqg": me_ilqg, "sqp": sqp, "cem": cem})


def solve(method: str, task: Task, **options) -> BaselineResult:
    """Run the baseline ``method`` (a name in :data:`METHODS`) on ``task`` with its keyword ``options``."""
    if method not in METHODS:
        raise ValueError(f"method must be one of {', '.join(sorted(METHODS))}, got {method!r}")
    return METHODS[method](task, **options)


__all__ = ["BaselineHistory", "BaselineResult", "casadi_model", "cem", "ilqr", "me_ilqg", "METHODS", "solve", "sqp"]
