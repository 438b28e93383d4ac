"""Figures of the RL trigger (PNG, headless): the paper's Figs. 3 and 4, curves, paths, comparisons."""

from __future__ import annotations

import csv
from collections.abc import Mapping, Sequence
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt
import numpy as np

from shared.arm.kinematics import pose_from_tip
from shared.episode import EpisodeLog
from shared.errors import InputError

COLORS = plt.rcParams["axes.prop_cycle"].by_key()["color"]


def _errors(log: EpisodeLog) -> np.ndarray:
    return np.linalg.norm(np.asarray(log.y_mm) - log.reference[: len(log.y_mm)], axis=1)


def _trigger_rows(fig, grid, start: int, logs: Mapping[str, EpisodeLog], share) -> None:
    steps = np.arange(len(next(iter(logs.values())).solved))
    for k, (name, log) in enumerate(logs.items()):
        ax = fig.add_subplot(grid[start + k, 0], sharex=share)
        solved = np.asarray(log.solved)
        ax.vlines(steps[solved], 0, 1, color=COLORS[k % len(COLORS)], lw=0.8)
        ax.set_yticks([])
        ax.set_ylabel(f"{name}\n{solved.mean():.0%}", rotation=0, ha="right", va="center", fontsize=8)
    ax.set_xlabel("step (0.25 s)")


CURVE_COLUMNS = ("timesteps", "raw_return", "trigger_rate")


def read_curve(path: Path) -> dict[str, np.ndarray]:
    """The :data:`CURVE_COLUMNS` of a training curve (``curve.csv``, one row per episode), each (episodes,);
    an :class:`InputError` naming the file when it cannot be read as one."""
    try:
        with Path(path).open(newline="") as handle:
            rows = list(csv.DictReader(handle))
        curve = {key: np.array([float(row[key]) for row in rows]) for key in CURVE_COLUMNS}
    except (OSError, UnicodeDecodeError, csv.Error) as exc:
        raise InputError(str(path), f"cannot read it ({exc})") from None
    except (KeyError, TypeError, ValueError):
        raise InputError(str(path), f"not a training curve: a row without a number in {', '.join(CURVE_COLUMNS)}") \
            from None
    if not rows:
        raise InputError(str(path), "a training curve without episodes")
    return curve


def _save(fig, path: Path) -> Path:
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


def rho_effect(logs: Mapping[str, EpisodeLog], path: Path, title: str) -> Path:
    """Fig. 3: tracking error over the episode for each rho, then the trigger instants per rho."""
    fig = plt.figure(figsize=(10, 4 + 0.7 * len(logs)), layout="constrained")
    grid = fig.add_gridspec(3 + len(logs), 1)
    ax = fig.add_subplot(grid[:3, 0])
    for k, (name, log) in enumerate(logs.items()):
        ax.semilogy(np.maximum(_errors(log), 1e-4), color=COLORS[k % len(COLORS)], lw=1,
                    label=f"{name}: RMSE {log.metrics()['rmse_mm']:.3f} mm")
    ax.set_ylabel("||r - y|| (mm)")
    ax.set_title(title)
    ax.legend(fontsize=8)
    ax.grid(alpha=0.3, which="both")
    _trigger_rows(fig, grid, 3, logs, ax)
    return _save(fig, path)


def multistep_poses(logs: Mapping[str, EpisodeLog], path: Path, title: str) -> Path:
    """Fig. 4: bending angle and direction (deg) against the unseen multi-step, with triggers."""
    fig = plt.figure(figsize=(10, 6 + 0.7 * len(logs)), layout="constrained")
    grid = fig.add_gridspec(6 + len(logs), 1)
    first = next(iter(logs.values()))
    ref = np.degrees([pose_from_tip(*p) for p in first.reference[: len(first.y_mm)]])
    axes = [fig.add_subplot(grid[0:3, 0]), None]
    axes[1] = fig.add_subplot(grid[3:6, 0], sharex=axes[0])
    for i, label in enumerate(("bending angle (deg)", "bending direction (deg)")):
        axes[i].plot(ref[:, i], "k--", lw=1.2, label="reference")
        for k, (name, log) in enumerate(logs.items()):
            pose = np.degrees([pose_from_tip(*p) for p in log.y_mm])
            axes[i].plot(pose[:, i], color=COLORS[k % len(COLORS)], lw=1, label=name)
        axes[i].set_ylabel(label)
        axes[i].grid(alpha=0.3)
    axes[0].legend(fontsize=8, ncols=len(logs) + 1)
    axes[0].set_title(title)
    _trigger_rows(fig, grid, 6, logs, axes[0])
    return _save(fig, path)


def training_curves(curves: Mapping[str, Mapping[float, Sequence[dict[str, np.ndarray]]]], path: Path) -> Path:
    """Episode return and trigger rate against steps: one column per algorithm, mean +- std over seeds
    per rho, from :func:`read_curve`'s curves (those of one rho of equal length)."""
    algos = list(curves)
    fig, axes = plt.subplots(2, len(algos), figsize=(5 * len(algos), 7), squeeze=False, layout="constrained")
    for j, algo in enumerate(algos):
        for k, (rho, runs) in enumerate(sorted(curves[algo].items())):
            steps = runs[0]["timesteps"]
            for i, key in enumerate(("raw_return", "trigger_rate")):
                values = np.array([run[key] for run in runs])
                mean, std = values.mean(axis=0), values.std(axis=0)
                axes[i, j].plot(steps, mean, color=COLORS[k % len(COLORS)], lw=1,
                                label=f"rho={rho:g} ({len(runs)} seeds)")
                axes[i, j].fill_between(steps, mean - std, mean + std, color=COLORS[k % len(COLORS)], alpha=0.2)
        axes[0, j].set_title(algo.upper())
        axes[0, j].set_ylabel("episode return")
        axes[1, j].set_ylabel("trigger rate (training, stochastic)")
        axes[1, j].set_xlabel("environment steps")
        for ax in axes[:, j]:
            ax.grid(alpha=0.3)
        axes[0, j].legend(fontsize=8)
    return _save(fig, path)


def path_3d(logs: Mapping[str, EpisodeLog], path: Path, title: str) -> Path:
    """The tip path in 3-D against the reference."""
    fig = plt.figure(figsize=(8, 7), layout="constrained")
    ax = fig.add_subplot(projection="3d")
    ref = next(iter(logs.values())).reference
    ax.plot(*ref.T, "k--", lw=1.2, label="reference")
    for k, (name, log) in enumerate(logs.items()):
        ax.plot(*np.asarray(log.y_mm).T, color=COLORS[k % len(COLORS)], lw=1,
                label=f"{name} (RMSE {log.metrics()['rmse_mm']:.3f} mm)")
    ax.set_xlabel("x (mm)")
    ax.set_ylabel("y (mm)")
    ax.set_zlabel("z (mm)")
    ax.set_title(title)
    ax.legend(fontsize=8)
    return _save(fig, path)


def equal_rate(logs: Mapping[str, EpisodeLog], summary: Mapping[str, tuple[float, float]], path: Path,
               title: str) -> Path:
    """Learned vs threshold at the same trigger rate: error, triggers and mean RMSE over seeds."""
    fig = plt.figure(figsize=(12, 4 + 0.7 * len(logs)), layout="constrained")
    grid = fig.add_gridspec(3 + len(logs), 2, width_ratios=(3, 1))
    ax = fig.add_subplot(grid[:3, 0])
    for k, (name, log) in enumerate(logs.items()):
        ax.plot(_errors(log), color=COLORS[k % len(COLORS)], lw=1, label=name)
    ax.set_ylabel("||r - y|| (mm)")
    ax.set_title(title)
    ax.legend(fontsize=8)
    ax.grid(alpha=0.3)
    _trigger_rows(fig, grid, 3, logs, ax)
    bars = fig.add_subplot(grid[:, 1])
    names = list(summary)
    bars.bar(names, [summary[n][0] for n in names], yerr=[summary[n][1] for n in names],
             color=[COLORS[k % len(COLORS)] for k in range(len(names))])
    bars.set_ylabel("RMSE, last 144 steps (mm): mean ± std over seeds")
    bars.tick_params(axis="x", labelrotation=20, labelsize=8)
    return _save(fig, path)
