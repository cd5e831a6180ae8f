"""Figures for notebooks, the CLI and benchmarks (the core never imports this module).

Every function takes data (posteriors, histories, policies) and returns a
matplotlib Figure; nothing here calls ``plt.show()``.
"""

from __future__ import annotations

from collections.abc import Sequence

import matplotlib.pyplot as plt
import numpy as np
from matplotlib.ticker import MaxNLocator

BAND = "\u00b12\u03c3"  # the label of every uncertainty band: mean +- 2 standard deviations


def trajectory(posterior, dt: float = 1.0, state_names: Sequence[str] | None = None,
               action_names: Sequence[str] | None = None, reference: tuple[np.ndarray, np.ndarray] | None = None,
               reference_label: str = "LQR", title: str | None = None, note: str | None = None):
    """Smoothed state and action means with +-2 sigma bands; optional reference trajectory (x [T+1, dx], u [T, du]).

    title: the figure title (default: what the panels show); note: a caption under the panels
    (e.g. how a force command maps to newtons).
    """
    xm, xc = posterior.state_mean, posterior.state_cov
    um, uc = posterior.action_mean, posterior.action_cov
    dx, du = xm.shape[1], um.shape[1]
    state_names = state_names or [f"x{i}" for i in range(dx)]
    action_names = action_names or [f"u{i}" for i in range(du)]
    fig, axes = plt.subplots(dx + du, 1, figsize=(7, 1.8 * (dx + du) + 0.8), sharex=True, squeeze=False)
    tx, tu = dt * np.arange(xm.shape[0]), dt * np.arange(um.shape[0])
    series = [(tx, xm[:, i], np.sqrt(np.maximum(xc[:, i, i], 0)), state_names[i], i) for i in range(dx)]
    series += [(tu, um[:, j], np.sqrt(np.maximum(uc[:, j, j], 0)), action_names[j], dx + j) for j in range(du)]
    for time, mean, std, name, row in series:
        ax = axes[row, 0]
        ax.plot(time, mean, color="C0", label="i2c posterior mean")
        ax.fill_between(time, mean - 2 * std, mean + 2 * std, color="C0", alpha=0.25, linewidth=0,
                        label=f"posterior {BAND}")
        if reference is not None:
            ref = reference[0][:, row] if row < dx else reference[1][:, row - dx]
            ax.plot(dt * np.arange(ref.shape[0]), ref, "--", color="C3", label=reference_label)
        ax.set_ylabel(name)
    axes[0, 0].legend(loc="best", fontsize=8)
    axes[-1, 0].set_xlabel("time step" if dt == 1.0 else "time [s]")
    fig.suptitle(title or f"smoothed states and actions (mean, {BAND} band)", fontsize=10)
    if note:
        fig.text(0.01, 0.005, note, fontsize=8, va="bottom")
    fig.tight_layout(rect=(0, 0.03 if note else 0, 1, 1))
    return fig


def rollout(x: np.ndarray, u: np.ndarray, dt: float = 1.0, state_names: Sequence[str] | None = None,
            action_names: Sequence[str] | None = None, label: str = "rollout", title: str | None = None,
            note: str | None = None):
    """States x [T+1, dx] and actions u [T, du] of one trajectory, one panel each."""
    dx, du = x.shape[1], u.shape[1]
    state_names = state_names or [f"x{i}" for i in range(dx)]
    action_names = action_names or [f"u{i}" for i in range(du)]
    fig, axes = plt.subplots(dx + du, 1, figsize=(7, 1.8 * (dx + du) + 0.8), sharex=True, squeeze=False)
    for row in range(dx + du):
        values = x[:, row] if row < dx else u[:, row - dx]
        axes[row, 0].plot(dt * np.arange(values.shape[0]), values, color="C0", label=label)
        axes[row, 0].set_ylabel(state_names[row] if row < dx else action_names[row - dx])
    axes[0, 0].legend(loc="best", fontsize=8)
    axes[-1, 0].set_xlabel("time step" if dt == 1.0 else "time [s]")
    fig.suptitle(title or "states and actions", fontsize=10)
    if note:
        fig.text(0.01, 0.005, note, fontsize=8, va="bottom")
    fig.tight_layout(rect=(0, 0.03 if note else 0, 1, 1))
    return fig


def _readable(ax, values: np.ndarray) -> None:
    """Log scale only when the positive series spans more than a decade; otherwise a linear axis whose
    ticks carry an offset, so a nearly constant series reads as its variation, not as one repeated label."""
    values = np.asarray(values, dtype=np.float64)
    finite = values[np.isfinite(values)]
    if finite.size and np.all(finite > 0) and finite.max() > 10.0 * finite.min():
        ax.set_yscale("log")
    else:
        ax.ticklabel_format(axis="y", style="sci", scilimits=(-3, 4), useOffset=True)


def history(hist, refine_from: int | None = None, title: str | None = None):
    """Expected cost, alpha and log p(z* | alpha) per EM iteration.

    refine_from: the index of the first refining iteration (shaded), None when there is none.
    """
    fig, axes = plt.subplots(1, 3, figsize=(12, 3.4))
    it = np.arange(1, hist.iterations + 1)
    panels = [(hist.cost, "expected cost E_q[C]", "C0"), (hist.alpha, "alpha (inverse temperature)", "C1"),
              (hist.log_likelihood, "log p(z* | alpha)", "C2")]
    for ax, (values, label, color) in zip(axes, panels):
        ax.plot(it, values, color=color, marker="." if hist.iterations <= 30 else None)
        _readable(ax, values)
        if refine_from is not None and refine_from < hist.iterations:
            ax.axvspan(refine_from + 0.5, hist.iterations + 0.5, color="0.85", zorder=0,
                       label="refine (feedback, alpha fixed)")
            ax.legend(fontsize=7, loc="best")
        ax.xaxis.set_major_locator(MaxNLocator(integer=True))
        ax.set_xlabel("EM iteration")
        ax.set_title(label, fontsize=9)
    fig.suptitle(title or "EM history", fontsize=10)
    fig.tight_layout()
    return fig


def gains(policy, reference=None, reference_label: str = "LQR", dt: float = 1.0,
          state_names: Sequence[str] | None = None, action_names: Sequence[str] | None = None):
    """Every entry of the feedback gains K_t [T, du, dx] over time, labelled by the state each multiplies,
    with an optional reference [T, du, dx]."""
    T, du, dx = policy.K.shape
    state_names = state_names or [f"x{i}" for i in range(dx)]
    action_names = action_names or [f"u{j}" for j in range(du)]
    fig, axes = plt.subplots(du, 1, figsize=(7, 2.6 * du + 0.5), squeeze=False, sharex=True)
    time = dt * np.arange(T)
    for j in range(du):
        ax = axes[j, 0]
        for i in range(dx):
            ax.plot(time, policy.K[:, j, i], color=f"C{i}", label=f"i2c, on {state_names[i]}")
            if reference is not None:
                ax.plot(time, reference[:, j, i], "--", color=f"C{i}", alpha=0.8,
                        label=f"{reference_label}, on {state_names[i]}")
        ax.set_ylabel(f"gain of {action_names[j]}", fontsize=8)
        ax.legend(fontsize=7, ncol=2)
    axes[-1, 0].set_xlabel("time step" if dt == 1.0 else "time [s]")
    fig.suptitle("feedback gains K_t of u_t = K_t x_t + k_t, one curve per state", fontsize=10)
    fig.tight_layout()
    return fig


def save(fig, path) -> None:
    """Write a figure and release it."""
    fig.savefig(path, dpi=110)
    plt.close(fig)


def curves(x, ys: dict, xlabel: str, ylabel: str, logy: bool = False, logx: bool = False, title: str | None = None,
           styles: dict | None = None):
    """Several labelled curves on one axis (ys: label -> values)."""
    fig, ax = plt.subplots(figsize=(6.5, 3.2))
    for label, y in ys.items():
        ax.plot(x, y, (styles or {}).get(label, "-"), label=label)
    if logy:
        ax.set_yscale("log")
    if logx:
        ax.set_xscale("log")
    ax.set_xlabel(xlabel)
    ax.set_ylabel(ylabel)
    if title:
        ax.set_title(title)
    ax.legend(fontsize=8)
    fig.tight_layout()
    return fig


def gif(frames, path, durations_ms: int | Sequence[int] = 50) -> None:
    """Write RGB frames [H, W, 3] (uint8) as a looping GIF; durations_ms: one per frame, or one for all.

    GIF stores durations in hundredths of a second: give multiples of 10 ms (and at least 20 ms,
    below which browsers slow the frame down to 100 ms).
    """
    from PIL import Image

    images = [Image.fromarray(np.asarray(f, dtype=np.uint8)) for f in frames]
    durations = [int(durations_ms)] * len(images) if np.ndim(durations_ms) == 0 else [int(d) for d in durations_ms]
    if len(durations) != len(images):
        raise ValueError(f"durations_ms must have one entry per frame ({len(images)}), got {len(durations)}")
    images[0].save(path, save_all=True, append_images=images[1:], duration=durations, loop=0, optimize=False)


def frame_times(horizon: int, dt: float, frame_ms: float = 40.0) -> tuple[np.ndarray, np.ndarray]:
    """Real-time playback of a rollout of T steps of dt seconds.

    Returns the time steps shown, k [F] (every s-th step, s the multiple of dt nearest frame_ms),
    and their durations [F] in ms: frame f is on screen from t_f = k_f dt to t_{f+1} (t_F = T dt),
    rounded on the GIF's 10 ms clock by cumulative rounding, so the durations sum to T dt
    (to the nearest 10 ms) instead of accumulating each frame's rounding error; a last interval
    shorter than 20 ms is merged into the frame before.
    """
    every = max(1, round(frame_ms / (1e3 * dt)))
    steps = np.arange(0, horizon, every)
    if steps.size > 1 and 1e3 * (horizon - steps[-1]) * dt < 20.0:
        steps = steps[:-1]  # a last sliver below 20 ms (which browsers stretch to 100 ms) joins the frame before
    edges = np.append(steps * dt, horizon * dt)
    ticks = np.round(100.0 * edges).astype(int)  # centiseconds
    return steps, 10 * np.diff(ticks)


def chain_frames(x: np.ndarray, dt: float, pole_lengths: Sequence[float], cart: bool = True,
                 title: str = "", hold_s: float = 1.0, size: tuple[int, int] = (480, 300),
                 frame_ms: float = 40.0) -> tuple[list[np.ndarray], list[int]]:
    """Frames and durations (ms) of a cart (or a fixed pivot) with a chain of poles, in real time.

    x [T+1, dx] = [cart position, absolute pole angles (0 upright, + towards +x), velocities] (without a cart:
    [angles, velocities]). The camera is fixed: the whole trajectory stays in view, the rail carries tick
    marks in metres, and every frame shows its time stamp. The moving frames last T dt in total
    (:func:`frame_times`); then the final state is held for ``hold_s`` seconds (0: no hold), stamped "end".
    """
    x = np.asarray(x, dtype=np.float64)
    poles = len(pole_lengths)
    reach = float(sum(pole_lengths))
    T = x.shape[0] - 1
    cart_x = x[:, 0] if cart else np.zeros(T + 1)
    angles = x[:, 1: 1 + poles] if cart else x[:, :poles]
    low, high = float(cart_x.min()) - reach - 0.15, float(cart_x.max()) + reach + 0.15
    width, height = size
    fig = plt.figure(figsize=(width / 100, height / 100), dpi=100)
    ax = fig.add_axes((0.04, 0.16, 0.92, 0.74))
    ax.set_xlim(low, high)
    ax.set_ylim(-1.15 * reach, 1.15 * reach)
    ax.set_aspect("equal", adjustable="box")
    for side in ("left", "right", "top"):
        ax.spines[side].set_visible(False)
    ax.spines["bottom"].set_position(("data", 0.0))
    ax.set_yticks([])
    span = high - low
    step = 0.25 if span <= 3 else (0.5 if span <= 6 else 1.0)
    ax.set_xticks(np.arange(np.ceil(low / step) * step, high, step))
    ax.tick_params(axis="x", labelsize=7, direction="inout", length=6)
    ax.set_xlabel("rail position [m]" if cart else "[m]", fontsize=7)
    ax.set_title(title, fontsize=9)
    body = ax.add_patch(plt.Rectangle((0, 0), 0.16, 0.08, color="0.25", zorder=3))
    chain, = ax.plot([], [], "-o", color="C0", linewidth=3, markersize=4, zorder=4)
    stamp = ax.text(0.01, 0.98, "", transform=ax.transAxes, va="top", fontsize=8, family="monospace")

    def draw(k: int, label: str) -> np.ndarray:
        px, py = [cart_x[k]], [0.0]
        for i, length in enumerate(pole_lengths):
            px.append(px[-1] + length * np.sin(angles[k, i]))
            py.append(py[-1] + length * np.cos(angles[k, i]))
        chain.set_data(px, py)
        body.set_xy((cart_x[k] - 0.08, -0.04))
        body.set_visible(cart)
        stamp.set_text(label)
        fig.canvas.draw()
        return np.asarray(fig.canvas.buffer_rgba())[:, :, :3].copy()

    steps, durations = frame_times(T, dt, frame_ms)
    frames = [draw(int(k), f"t = {k * dt:5.2f} s") for k in steps]
    durations = [int(d) for d in durations]
    if hold_s > 0:
        frames.append(draw(T, f"t = {T * dt:5.2f} s  end"))
        durations.append(int(10 * round(100 * hold_s)))
    plt.close(fig)
    return frames, durations


def moment_ellipses(samples: np.ndarray, truth, fits: dict, show: Sequence[str]):
    """The paper's figure: samples of g(x) and each method's 2-sigma ellipse against the truth."""
    fig, ax = plt.subplots(figsize=(5.5, 5))
    ax.scatter(samples[:, 0], samples[:, 1], s=2, alpha=0.25, color="0.5", label="samples")
    angles = np.linspace(0, 2 * np.pi, 200)
    circle = np.stack([np.cos(angles), np.sin(angles)])
    for i, (label, (mean, cov)) in enumerate([("Monte Carlo truth", truth)] + [(k, fits[k]) for k in show]):
        ellipse = mean[:, None] + 2 * np.linalg.cholesky(cov) @ circle
        ax.plot(ellipse[0], ellipse[1], "--" if i == 0 else "-", color="k" if i == 0 else f"C{i - 1}", label=label)
        ax.plot(*mean, "x", color="k" if i == 0 else f"C{i - 1}")
    ax.set_xlabel("y1")
    ax.set_ylabel("y2")
    ax.legend(fontsize=7)
    ax.set_aspect("equal", adjustable="datalim")
    fig.tight_layout()
    return fig


def propagation_errors(rows: list[dict]):
    """Covariance error relative to the truth over sigma, one panel per (steps, state)."""
    keys = sorted({(r["steps"], r["state"]) for r in rows})
    fig, axes = plt.subplots(2, len(keys) // 2, figsize=(4 * (len(keys) // 2), 6), squeeze=False, sharex=True)
    for ax, (steps, state) in zip(axes.ravel(), keys):
        sel = [r for r in rows if r["steps"] == steps and r["state"] == state]
        for i, method in enumerate(dict.fromkeys(r["method"] for r in sel)):
            pts = [(r["sigma"], r["relative_cov_error"]) for r in sel if r["method"] == method]
            ax.loglog(*zip(*pts), "o-", color=f"C{i}", label=method, markersize=3)
        ax.set_title(f"{state}, {steps} step{'s' if steps > 1 else ''}", fontsize=9)
        ax.set_xlabel("sigma")
        ax.set_ylabel("relative covariance error")
    axes[0, 0].legend(fontsize=7)
    fig.tight_layout()
    return fig


def _ellipse(ax, mean: np.ndarray, cov: np.ndarray, **style) -> None:
    """The 2-sigma ellipse of N(mean, cov) in 2-D."""
    lam, V = np.linalg.eigh(0.5 * (cov + cov.T))
    angle = np.linspace(0.0, 2.0 * np.pi, 100)
    circle = np.stack([np.cos(angle), np.sin(angle)])
    points = mean[:, None] + 2.0 * V @ (np.sqrt(np.maximum(lam, 0.0))[:, None] * circle)
    ax.plot(points[0], points[1], **style)


def state_distribution(posterior, target, rollouts: np.ndarray | None = None, every: int = 5,
                       state_names: Sequence[str] | None = None, dims: tuple[int, int] = (0, 1),
                       title: str | None = None):
    """Covariance control's picture: the planned (smoothed) state distribution in the plane of two states,
    means with 2-sigma ellipses every ``every`` steps, the target's 2-sigma ellipse and optional rollouts
    (states [N, T+1, dx], e.g. ``evaluate(..., sample_policy=True).states``)."""
    i, j = dims
    mean, cov = posterior.state_mean, posterior.state_cov
    names = state_names or [f"x{k}" for k in range(mean.shape[1])]
    fig, ax = plt.subplots(figsize=(6, 5))
    if rollouts is not None:
        for n, x in enumerate(rollouts):
            ax.plot(x[:, i], x[:, j], color="C0", alpha=0.15, linewidth=0.6, label="rollouts" if n == 0 else None)
    ax.plot(mean[:, i], mean[:, j], color="C2", marker=".", markersize=3, label="planned mean")
    sub = np.ix_([i, j], [i, j])
    for t in range(0, mean.shape[0], every):
        _ellipse(ax, mean[t, [i, j]], cov[t][sub], color="C2", linewidth=0.8, alpha=0.7)
    _ellipse(ax, np.asarray(target.mean)[[i, j]], np.asarray(target.cov)[sub], color="C3", linewidth=2.0,
             label=f"target ({BAND})")
    ax.plot(*mean[0, [i, j]], "kx", markersize=8, label="x_0")
    ax.set_xlabel(names[i])
    ax.set_ylabel(names[j])
    ax.legend(fontsize=8, loc="best")
    ax.set_title(title or f"planned state distribution ({BAND} every {every} steps), target and rollouts", fontsize=9)
    fig.tight_layout()
    return fig


def kl_history(hist, title: str | None = None):
    """KL(closed-loop x_T || target) per EM iteration on a log scale (``History.terminal_kl``), with beta."""
    if hist.terminal_kl is None or not np.any(np.isfinite(hist.terminal_kl)):
        raise ValueError("the history has no terminal KL: fit a task with a terminal_distribution")
    it = np.arange(1, hist.iterations + 1)
    fig, ax = plt.subplots(figsize=(6, 3.4))
    ax.semilogy(it, np.maximum(hist.terminal_kl, 1e-300), color="C0", label="KL(closed-loop x_T || target)")
    if hist.beta is not None and np.any(hist.beta > 0):
        ax.semilogy(it, hist.beta, "--", color="C1", label="beta (annealing)")
    ax.xaxis.set_major_locator(MaxNLocator(integer=True))
    ax.set_xlabel("EM iteration")
    ax.legend(fontsize=8)
    ax.set_title(title or "terminal KL per EM iteration", fontsize=9)
    fig.tight_layout()
    return fig
