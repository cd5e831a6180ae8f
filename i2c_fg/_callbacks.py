"""The compiled sweeps' calls of Python model functions (see :mod:`i2c_fg.kernels`, "Python model functions").

A module of its own, and short, on purpose: numba hands the object-mode block a pickle that holds the
source lines of the block's module, copied on every entry (from kernels.py: 104 KB, ~2 us a call).
numba's disk cache of the kernels that call :func:`stage` / :func:`state` checks kernels.py only: after
editing these two, touch kernels.py (or clear ``__pycache__``).
"""

from __future__ import annotations

import threading

import numba as nb
import numpy as np

current = threading.local()  # .functions: the python_functions block's ((fn, width) for f, h, h_T)
NAMES = ("f(x, u)", "h(x, u)", "h_T(x)")


class ShapeError(ValueError):
    """A Python model function returned an array of the wrong shape: ``slot`` (0 f, 1 h, 2 h_T), time step
    ``t``, ``shape`` and ``expected``."""

    def __init__(self, slot: int, t: int, shape, expected) -> None:
        super().__init__(f"{NAMES[slot]} returned shape {list(shape)} for {expected[0]} points, expected "
                         f"{list(expected)} (time step {t})")
        self.slot, self.t, self.shape, self.expected = slot, t, tuple(shape), tuple(expected)


def _checked(slot: int, t: int, rows: int, y):
    if y.shape != (rows, current.functions[slot][1]):
        raise ShapeError(slot, t, y.shape, (rows, current.functions[slot][1]))
    return y


def call_stage(slot: int, t: int, rows: int, x, u):
    """Function ``slot`` (0 f, 1 h) on the leading rows of x and u, sliced here: an array numba got from
    Python goes back as that object, a slice taken in compiled code as a new one (~0.3 us more, measured)."""
    try:
        y = np.ascontiguousarray(current.functions[slot][0](x[:rows], u[:rows]), dtype=np.float64)
    except Exception as error:  # the user's: its own type, with where it happened
        error.add_note(f"(raised by {NAMES[slot]} at time step {t})")
        raise
    return _checked(slot, t, rows, y)


def call_state(t: int, rows: int, x):
    """h_T on the leading rows of x."""
    try:
        y = np.ascontiguousarray(current.functions[2][0](x[:rows]), dtype=np.float64)
    except Exception as error:
        error.add_note(f"(raised by {NAMES[2]} at time step {t})")
        raise
    return _checked(2, t, rows, y)


@nb.njit(cache=True)  # no nogil: the Python branch needs the GIL
def stage(fn, python, slot, t, rows, x, u):
    """fn(x, u) on the leading ``rows`` of x and u, or the block's Python function ``slot`` when ``python``."""
    if python:
        with nb.objmode(y="float64[:, ::1]"):
            y = call_stage(slot, t, rows, x, u)
        return y
    return fn(x[:rows], u[:rows])


@nb.njit(cache=True)
def state(fn, python, t, rows, x):
    """fn(x) on the leading ``rows`` of x, or the block's Python h_T when ``python``."""
    if python:
        with nb.objmode(y="float64[:, ::1]"):
            y = call_state(t, rows, x)
        return y
    return fn(x[:rows])
