"""Plots shared by the CLI, the experiments and the reports (matplotlib, no screen)."""
from __future__ import annotations

from pathlib import Path
from typing import Iterable, Sequence

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

from .config import RobotConfig  # noqa: E402
from .outcome import BUMP, SONAR_ABORT, TIME_LIMIT  # noqa: E402

#: the marker at the end of a path, by why the case ended
REASON_STYLE = {TIME_LIMIT: ("o", "tab:green"), SONAR_ABORT: ("x", "tab:orange"), BUMP: ("X", "tab:red")}
START_ARROW_M = 0.3          # length of the arrow that marks a start pose
FIGURE_INCHES = 6.0          # the longer side of the environment, drawn
DPI = 130


def draw_world(ax, world, start_poses: bool = True) -> None:
    """Walls as lines, free space shaded, start poses as arrows."""
    segs = world.segments
    ax.plot(np.stack([segs[:, 0], segs[:, 2]]), np.stack([segs[:, 1], segs[:, 3]]),
            color="black", lw=1.2)
    ext = world.free_space.exterior.xy
    ax.fill(ext[0], ext[1], color="0.95", zorder=0)
    for ring in world.free_space.interiors:
        x, y = ring.xy
        ax.fill(x, y, color="0.6", zorder=0)
    if start_poses:
        for x, y, th in world.start_poses:
            ax.annotate("", xy=(x + START_ARROW_M * np.cos(th), y + START_ARROW_M * np.sin(th)), xytext=(x, y),
                        arrowprops=dict(arrowstyle="->", color="0.4"))
    ax.set_aspect("equal")
    ax.set_xlabel("x (m)")
    ax.set_ylabel("y (m)")


def draw_path(ax, pose: np.ndarray, reason: str = "", radius_m: float = RobotConfig().radius_m, label: str | None = None,
              color=None) -> None:
    """A path with the robot's disc where it ended, marked by why it ended."""
    line, = ax.plot(pose[:, 0], pose[:, 1], lw=0.8, label=label, color=color)
    x, y, th = pose[-1]
    c = line.get_color()
    ax.add_patch(plt.Circle((x, y), radius_m, fill=False, color=c, lw=0.8))
    ax.plot([x, x + radius_m * np.cos(th)], [y, y + radius_m * np.sin(th)], color=c, lw=0.8)
    if reason in REASON_STYLE:
        m, col = REASON_STYLE[reason]
        ax.plot([x], [y], marker=m, color=col, ms=6)


def paths_figure(world, trajectories: Sequence, title: str = "", labels: Iterable[str] | None = None,
                 ax=None):
    """The environment and every trajectory's path; returns the figure."""
    fig = None
    if ax is None:
        w, h = np.ptp(world.segments[:, [0, 2]]), np.ptp(world.segments[:, [1, 3]])
        scale = FIGURE_INCHES / max(w, h)
        fig, ax = plt.subplots(figsize=(max(3.0, w * scale + 1.5), max(3.0, h * scale + 0.8)))
    draw_world(ax, world)
    labels = list(labels) if labels is not None else [None] * len(trajectories)
    for tr, lab in zip(trajectories, labels):
        draw_path(ax, tr.pose, tr.reason, label=lab)
    if any(labels):
        ax.legend(fontsize=7, loc="best")
    if title:
        ax.set_title(title, fontsize=9)
    return fig if fig is not None else ax.figure


def save(fig, path: str | Path) -> Path:
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.tight_layout()
    fig.savefig(path, dpi=DPI)
    plt.close(fig)
    return path
