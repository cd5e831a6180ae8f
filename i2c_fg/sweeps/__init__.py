"""Registered sweeps, by name: ``i2c-fg sweep NAME`` or ``i2c_fg.sweep.run(build(quick).cells, out)``.

Each entry is the importable name of a builder ``build(quick: bool) -> i2c_fg.sweep.Sweep``
(the same "module:function" convention as a cell's function), so listing the sweeps
imports nothing heavy:

- ``paper-table``: the paper's stochastic swing-up table (pendulum, cart-pole; i2c S/CE with
  the expert, open-loop and feedback controllers, and the SQP, iLQR, ME-iLQG baselines);
- ``paper-time``: time per EM iteration on the double cart-pole by inference backend (and
  baseline), with the dynamics-evaluation floor, relative to iLQR;
- ``mpc``: the partially observed quadcopter flip under MPC (i2c and iLQR, open loop and feedback, low
  and high sensor noise), one seeded episode per cell.
"""

from __future__ import annotations

SWEEPS: dict[str, str] = {
    "paper-table": "i2c_fg.sweeps.paper:table_sweep",
    "paper-time": "i2c_fg.sweeps.paper:time_sweep",
    "mpc": "i2c_fg.sweeps.mpc:mpc_sweep",
}


def names() -> list[str]:
    """The registered sweep names."""
    return sorted(SWEEPS)
