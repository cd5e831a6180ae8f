"""Figures for notebooks, the CLI and benchmarks (the core never imports this module).

Every function takes data (posteriors, histories, policies) and returns a
matplotlib Figure; nothing here calls ``plt.show()``.
"""

from __future__ import annotations

from collections.abc import Sequence

import matplotlib.pyplot as plt
import numpy as np


def trajectory(posterior, dt: float = 1.0, state_names: Sequence[str] | None = None,
               action_names: Sequence[str] | None = None, reference: tuple[np.ndarray, np.ndarray] | None = None,
               reference_label: str = "LQR"):
    """Smoothed state and action means with 2-sigma bands; optional reference trajectory (x [T+1, dx], u [T, du])."""
    xm, xc = posterior.state_mean, posterior.state_cov
    um, uc = posterior.action_mean, posterior.action_cov
    dx, du = xm.shape[1], um.shape[1]
    state_names = state_names or [f"x{i}" for i in range(dx)]
    action_names = action_names or [f"u{i}" for i in range(du)]
    fig, axes = plt.subplots(dx + du, 1, figsize=(7, 1.8 * (dx + du)), sharex=True, squeeze=False)
    tx, tu = dt * np.arange(xm.shape[0]), dt * np.arange(um.shape[0])
    series = [(tx, xm[:, i], np.sqrt(np.maximum(xc[:, i, i], 0)), state_names[i], i) for i in range(dx)]
    series += [(tu, um[:, j], np.sqrt(np.maximum(uc[:, j, j], 0)), action_names[j], dx + j) for j in range(du)]
    for time, mean, std, name, row in series:
        ax = axes[row, 0]
        ax.plot(time, mean, color="C0", label="i2c posterior")
        ax.fill_between(time, mean - 2 * std, mean + 2 * std, color="C0", alpha=0.25, linewidth=0)
        if reference is not None:
            ref = reference[0][:, row] if row < dx else reference[1][:, row - dx]
            ax.plot(time, ref, "--", color="C3", label=reference_label)
        ax.set_ylabel(name)
    axes[0, 0].legend(loc="best", fontsize=8)
    axes[-1, 0].set_xlabel("time" if dt == 1.0 else "time [s]")
    fig.tight_layout()
    return fig


def history(hist):
    """Expected cost (log scale) and alpha per EM iteration."""
    fig, (ax_cost, ax_alpha) = plt.subplots(1, 2, figsize=(9, 3))
    it = np.arange(1, hist.iterations + 1)
    ax_cost.semilogy(it, hist.cost)
    ax_cost.set_xlabel("EM iteration")
    ax_cost.set_ylabel("expected cost")
    ax_alpha.semilogy(it, hist.alpha, color="C1")
    ax_alpha.set_xlabel("EM iteration")
    ax_alpha.set_ylabel("alpha (inverse temperature)")
    fig.tight_layout()
    return fig


def gains(policy, reference=None, reference_label: str = "LQR", dt: float = 1.0):
    """Every entry of the feedback gains K_t [T, du, dx] over time, with an optional reference [T, du, dx]."""
    T, du, dx = policy.K.shape
    fig, axes = plt.subplots(du, 1, figsize=(7, 2.4 * du), squeeze=False, sharex=True)
    time = dt * np.arange(T)
    for j in range(du):
        ax = axes[j, 0]
        for i in range(dx):
            ax.plot(time, policy.K[:, j, i], color=f"C{i}", label=f"i2c K[{j},{i}]")
            if reference is not None:
                ax.plot(time, reference[:, j, i], "--", color=f"C{i}", alpha=0.8, label=f"{reference_label} K[{j},{i}]")
        ax.set_ylabel(f"gain on u{j}")
        ax.legend(fontsize=7, ncol=2)
    axes[-1, 0].set_xlabel("time" if dt == 1.0 else "time [s]")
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


def gif(frames, path, fps: int = 20) -> None:
    """Write RGB frames [H, W, 3] (uint8) as a looping GIF."""
    from PIL import Image

    images = [Image.fromarray(np.asarray(f, dtype=np.uint8)) for f in frames]
    images[0].save(path, save_all=True, append_images=images[1:], duration=int(1000 / fps), loop=0, optimize=True)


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
