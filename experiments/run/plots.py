"""Figures of a run: the trajectories, drawn like the paper's Fig. 2 and Fig. 3."""

from __future__ import annotations

from pathlib import Path

import matplotlib

matplotlib.use("Agg")  # headless: files only, never a window

import matplotlib.pyplot as plt
import numpy as np
from matplotlib.axes import Axes


def robot_colours(n: int) -> np.ndarray:
    """One colour per robot, the same in every figure of the project ((n, 4) RGBA)."""
    cmap = plt.get_cmap("tab20" if n <= 20 else "turbo")
    if n <= 20:
        return np.array([cmap(i % 20) for i in range(n)])
    return cmap(np.linspace(0.0, 1.0, n))


def draw_sites(ax: Axes, sites: np.ndarray, size: float = 110, label: str | None = None) -> None:
    """Draw lattice sites as grey rings around where the robots should be."""
    ax.scatter(
        sites[:, 0],
        sites[:, 1],
        marker="o",
        s=size,
        facecolors="none",
        edgecolors="0.4",
        linewidths=0.8,
        zorder=2,
        label=label,
    )


def plot_trajectories(
    trajectory: np.ndarray,
    path: str | Path,
    title: str,
    sites: np.ndarray | None = None,
) -> Path:
    """Draw paths (lines), initial positions (triangles) and final positions (dots).

    Args:
        trajectory: (frames, n, 2) positions over time, first frame = initial.
        path: the PNG file to write.
        title: the figure's title.
        sites: (n, 2) the fitted lattice sites at the end, drawn as rings, or None.

    Returns:
        The path written.
    """
    n = trajectory.shape[1]
    colours = robot_colours(n)
    fig, ax = plt.subplots(figsize=(7.0, 6.0), dpi=120)
    for i in range(n):
        ax.plot(trajectory[:, i, 0], trajectory[:, i, 1], "-", color=colours[i], lw=0.8, alpha=0.7)
    first, last = trajectory[0], trajectory[-1]
    for at, marker, size, z, label in ((first, "^", 46, 3, "initial"), (last, "o", 30, 4, "final")):
        ax.scatter(at[:, 0], at[:, 1], marker=marker, s=size, zorder=z, label=label, c=colours,
                   edgecolors="k", linewidths=0.5)  # fmt: skip
    if sites is not None:
        draw_sites(ax, sites, label="fitted lattice")
    ax.set_aspect("equal", adjustable="datalim")
    ax.set_xlabel("x (m)")
    ax.set_ylabel("y (m)")
    ax.set_title(title)
    ax.grid(True, lw=0.3, alpha=0.5)
    ax.legend(loc="best", fontsize=8)
    fig.tight_layout()
    out = Path(path)
    fig.savefig(out)
    plt.close(fig)
    return out
