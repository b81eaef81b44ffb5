"""Pictures for run directories: body images, controller animations and fitness plots (matplotlib)."""
from __future__ import annotations

import io
import os

import numpy as np

from misco_jax.io import atomic_write_bytes

# EvoGym's palette: empty, rigid, soft, horizontal actuator, vertical actuator
MATERIAL_COLOURS = ("#ffffff", "#262626", "#bfbfbf", "#fd8e3e", "#6cb0d6")
TERRAIN_COLOUR = "#5a4a3a"


def _pyplot():
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    return plt


def _save_figure(fig, path, **kwargs) -> None:
    buf = io.BytesIO()
    fig.savefig(buf, **kwargs)
    atomic_write_bytes(path, buf.getvalue())


def save_body_png(body, path, title: str | None = None) -> None:
    """The material grid as coloured squares, row 0 on top."""
    plt = _pyplot()
    from matplotlib.colors import ListedColormap
    grid = np.asarray(body)
    fig, ax = plt.subplots(figsize=(2.4, 2.6 if title else 2.4))
    ax.imshow(grid, cmap=ListedColormap(MATERIAL_COLOURS), vmin=-0.5, vmax=4.5)
    ax.set_xticks(np.arange(-0.5, grid.shape[1], 1), minor=True)
    ax.set_yticks(np.arange(-0.5, grid.shape[0], 1), minor=True)
    ax.grid(which="minor", color="#888888", linewidth=0.5)
    ax.tick_params(which="both", bottom=False, left=False, labelbottom=False, labelleft=False)
    if title:
        ax.set_title(title, fontsize=8)
    _save_figure(fig, path, dpi=100, bbox_inches="tight")
    plt.close(fig)


def robot_cell_materials(body) -> np.ndarray:
    """Materials of the robot's cells in EvoGym's cell order (non-empty voxels, row-major)."""
    grid = np.asarray(body)
    return grid[grid != 0]


def save_rollout_gif(frames: np.ndarray, body, robot_cells: np.ndarray, other_cells: np.ndarray,
                     terrain_polys: np.ndarray, path, fps: int = 20, title: str | None = None) -> None:
    """Animate point positions.

    frames (T, P, 2) mobile point positions; robot_cells (Cr, 4) point ids of the robot's cells in
    EvoGym order; other_cells (Co, 4) ids of movable objects' cells; terrain_polys (Ct, 4, 2) fixed."""
    plt = _pyplot()
    from matplotlib.animation import FuncAnimation, PillowWriter
    from matplotlib.collections import PolyCollection

    colours = [MATERIAL_COLOURS[m] for m in robot_cell_materials(body)]
    fig, ax = plt.subplots(figsize=(5, 2.6))
    ax.set_aspect("equal")
    ax.axis("off")
    if len(terrain_polys):
        ax.add_collection(PolyCollection(terrain_polys, facecolors=TERRAIN_COLOUR, edgecolors="none"))
    robot = PolyCollection(frames[0][robot_cells], facecolors=colours, edgecolors="#333333", linewidths=0.3)
    ax.add_collection(robot)
    other = PolyCollection(frames[0][other_cells] if len(other_cells) else np.zeros((0, 4, 2)),
                           facecolors="#8c6d31", edgecolors="#333333", linewidths=0.3)
    ax.add_collection(other)
    if title:
        ax.set_title(title, fontsize=8)

    def view(t):
        centre = frames[t][robot_cells].reshape(-1, 2).mean(axis=0)
        ax.set_xlim(centre[0] - 1.6, centre[0] + 1.6)
        ax.set_ylim(centre[1] - 0.6, centre[1] + 1.0)

    def draw(t):
        robot.set_verts(frames[t][robot_cells])
        if len(other_cells):
            other.set_verts(frames[t][other_cells])
        view(t)
        return robot, other

    view(0)
    anim = FuncAnimation(fig, draw, frames=len(frames), blit=False)
    folder = os.path.dirname(os.path.abspath(path))
    os.makedirs(folder, exist_ok=True)
    tmp = os.path.join(folder, f".tmp-{os.getpid()}-{os.path.basename(path)}")
    try:
        anim.save(tmp, writer=PillowWriter(fps=fps), dpi=60)
        os.replace(tmp, path)
    finally:
        if os.path.exists(tmp):
            os.unlink(tmp)
        plt.close(fig)


def plot_curves(curves: dict, path, ylabel: str, xlabel: str = "evaluations", title: str | None = None) -> None:
    """curves: label -> (x, y) or (x, y_runs (R, N)); with several runs a min-max band is drawn."""
    plt = _pyplot()
    fig, ax = plt.subplots(figsize=(5, 3.2))
    for label, (x, y) in curves.items():
        y = np.asarray(y, dtype=float)
        if y.ndim == 2 and y.shape[0] > 1:
            ax.plot(x, y.mean(axis=0), label=label)
            ax.fill_between(x, y.min(axis=0), y.max(axis=0), alpha=0.2)
        else:
            ax.plot(x, y.reshape(-1), label=label)
    ax.set_xlabel(xlabel)
    ax.set_ylabel(ylabel)
    if title:
        ax.set_title(title)
    ax.legend(fontsize=7)
    ax.grid(alpha=0.3)
    _save_figure(fig, path, dpi=110, bbox_inches="tight")
    plt.close(fig)
