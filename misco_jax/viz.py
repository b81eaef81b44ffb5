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


def plot_band_curves(curves: dict, path, ylabel: str, xlabel: str = "evaluations", title: str | None = None,
                     band: str = "minmax", colours: dict | None = None, integer_x: bool = False) -> None:
    """curves: label -> (x, y) with y (N,) or (R, N) runs; the mean line, and with R > 1 a band over runs.

    band "minmax" shades min..max over runs, "std" mean +- the sample standard deviation (ddof 1), "none"
    no band. Line and band share one colour per label (`colours` label -> colour, else the tab cycle);
    `integer_x` puts x ticks at whole numbers only (evaluation counts); the legend goes outside the axes
    when there are many labels."""
    if band not in ("minmax", "std", "none"):
        raise ValueError(f"band must be 'minmax', 'std' or 'none', got {band!r}")
    plt = _pyplot()
    fig, ax = plt.subplots(figsize=(5.6, 3.4))
    cycle = plt.get_cmap("tab10" if len(curves) <= 10 else "tab20").colors
    for i, (label, (x, y)) in enumerate(curves.items()):
        colour = (colours or {}).get(label, cycle[i % len(cycle)])
        x = np.asarray(x, dtype=float)
        y = np.atleast_2d(np.asarray(y, dtype=float))
        ax.plot(x, y.mean(axis=0), label=label, color=colour, linewidth=1.4)
        if y.shape[0] > 1 and band == "minmax":
            ax.fill_between(x, y.min(axis=0), y.max(axis=0), color=colour, alpha=0.18, linewidth=0)
        elif y.shape[0] > 1 and band == "std":
            m, s = y.mean(axis=0), y.std(axis=0, ddof=1)
            ax.fill_between(x, m - s, m + s, color=colour, alpha=0.18, linewidth=0)
    if integer_x:
        from matplotlib.ticker import MaxNLocator
        ax.xaxis.set_major_locator(MaxNLocator(integer=True))
    ax.set_xlabel(xlabel)
    ax.set_ylabel(ylabel)
    if title:
        ax.set_title(title, fontsize=9)
    if len(curves) > 6:
        ax.legend(fontsize=7, loc="upper left", bbox_to_anchor=(1.01, 1.0), borderaxespad=0)
    elif curves:
        ax.legend(fontsize=7)
    ax.grid(alpha=0.3)
    _save_figure(fig, path, dpi=110, bbox_inches="tight")
    plt.close(fig)


def plot_radar(values: dict, axes_labels, path, title: str | None = None, colours: dict | None = None) -> None:
    """values: label -> (K,) numbers on the K spokes `axes_labels` (NaN = missing, drawn as a gap); one
    closed polygon per label, radius 0 (or the smallest negative value) at the centre. With K < 3 the
    polygon degenerates to a line; with K = 0 the figure holds only the title and a line saying so (a
    report keeps its file list fixed)."""
    plt = _pyplot()
    labels = list(axes_labels)
    k = len(labels)
    if k == 0:
        fig, ax = plt.subplots(figsize=(5.2, 1.6))
        ax.axis("off")
        ax.text(0.5, 0.5, "nothing to draw: no axis", ha="center", va="center", fontsize=9)
        if title:
            ax.set_title(title, fontsize=9)
        _save_figure(fig, path, dpi=110, bbox_inches="tight")
        plt.close(fig)
        return
    angles = np.linspace(0.0, 2.0 * np.pi, k, endpoint=False)
    fig, ax = plt.subplots(figsize=(5.2, 4.4), subplot_kw={"projection": "polar"})
    cycle = plt.get_cmap("tab10" if len(values) <= 10 else "tab20").colors
    top, bottom = 0.0, 0.0
    for i, (label, v) in enumerate(values.items()):
        v = np.asarray(v, dtype=float).reshape(k)
        colour = (colours or {}).get(label, cycle[i % len(cycle)])
        closed_a, closed_v = np.append(angles, angles[0]), np.append(v, v[0])
        ax.plot(closed_a, closed_v, color=colour, linewidth=1.3, label=label, marker="o", markersize=3)
        if np.isfinite(v).all():
            ax.fill(closed_a, closed_v, color=colour, alpha=0.08)
        if np.isfinite(v).any():
            top = max(top, float(np.nanmax(v)))
            bottom = min(bottom, float(np.nanmin(v)))
    ax.set_xticks(angles)
    ax.set_xticklabels(labels, fontsize=7)
    # a negative ratio (a negative fitness against a positive reference) moves the centre below 0
    ax.set_ylim(bottom * 1.1, max(top * 1.1, 1e-9))
    ax.tick_params(axis="y", labelsize=6)
    if title:
        ax.set_title(title, fontsize=9, pad=14)
    ax.legend(fontsize=7, loc="upper left", bbox_to_anchor=(1.08, 1.05), borderaxespad=0)
    _save_figure(fig, path, dpi=110, bbox_inches="tight")
    plt.close(fig)
