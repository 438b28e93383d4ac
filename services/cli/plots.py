"""Figures of closed-loop episodes (PNG, headless)."""

from __future__ import annotations

from collections.abc import Mapping
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt
import numpy as np

from shared.episode import EpisodeLog
from shared.metrics import RMSE_WINDOW

_AXES = ("x", "y", "z")


def plot_episodes(logs: Mapping[str, EpisodeLog], path: Path, title: str) -> Path:
    """Tracking in x, y, z, the 3-D error, trigger instants per policy and a top view of the path."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    names = list(logs)
    fig = plt.figure(figsize=(13, 9 + 0.5 * len(names)), layout="constrained")
    grid = fig.add_gridspec(5 + len(names), 2, width_ratios=(2.2, 1))
    first = next(iter(logs.values()))
    ref = first.reference[: len(first.y_mm)]
    steps = np.arange(len(ref))
    colors = plt.rcParams["axes.prop_cycle"].by_key()["color"]
    axis_rows = [fig.add_subplot(grid[i, 0]) for i in range(3)]
    for i, ax in enumerate(axis_rows):
        ax.plot(steps, ref[:, i], "k--", lw=1.2, label="reference")
        for k, name in enumerate(names):
            ax.plot(steps, np.array(logs[name].y_mm)[:, i], color=colors[k % len(colors)], lw=1, label=name)
        ax.set_ylabel(f"{_AXES[i]} (mm)")
        ax.grid(alpha=0.3)
    axis_rows[0].legend(loc="upper right", fontsize=8, ncols=len(names) + 1)
    axis_rows[0].set_title(title)
    err_ax = fig.add_subplot(grid[3:5, 0])
    for k, name in enumerate(names):
        err = np.linalg.norm(np.array(logs[name].y_mm) - ref, axis=1)
        rmse = logs[name].metrics()["rmse_mm"]
        err_ax.semilogy(steps, np.maximum(err, 1e-4), color=colors[k % len(colors)], lw=1,
                        label=f"{name}: RMSE {rmse:.3f} mm")
    err_ax.axvspan(len(steps) - RMSE_WINDOW, len(steps) - 1, color="0.9", label="RMSE window")
    err_ax.set_ylabel("||y - r|| (mm)")
    err_ax.legend(fontsize=8)
    err_ax.grid(alpha=0.3, which="both")
    for k, name in enumerate(names):
        ax = fig.add_subplot(grid[5 + k, 0], sharex=err_ax)
        solved = np.array(logs[name].solved)
        ax.vlines(steps[solved], 0, 1, color=colors[k % len(colors)], lw=0.8)
        ax.set_yticks([])
        ax.set_ylabel(f"{name}\n{solved.mean():.0%}", rotation=0, ha="right", va="center", fontsize=8)
    ax.set_xlabel("step (0.25 s)")
    top = fig.add_subplot(grid[:, 1])
    top.plot(ref[:, 0], ref[:, 1], "k--", lw=1.2, label="reference")
    for k, name in enumerate(names):
        y = np.array(logs[name].y_mm)
        top.plot(y[:, 0], y[:, 1], color=colors[k % len(colors)], lw=1, label=name)
    top.set_aspect("equal")
    top.set_xlabel("x (mm)")
    top.set_ylabel("y (mm)")
    top.set_title("top view")
    top.grid(alpha=0.3)
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path
