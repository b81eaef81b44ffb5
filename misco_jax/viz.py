"""Pictures for run directories: body images and fitness plots (matplotlib), controller animations (Pillow)."""

from __future__ import annotations

import io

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


def save_rollout_gif(
    frames: np.ndarray,
    body,
    robot_cells: np.ndarray,
    other_cells: np.ndarray,
    terrain_polys: np.ndarray,
    path,
    fps: int = 20,
    title: str | None = None,
    pixels_per_unit: float = 100.0,
) -> None:
    """Animate point positions, drawn straight with Pillow (matplotlib's animation writer takes ~10 s for
    one episode; this takes well under one).

    frames (T, P, 2) mobile point positions; robot_cells (Cr, 4) point ids of the robot's cells in
    EvoGym order; other_cells (Co, 4) ids of movable objects' cells; terrain_polys (Ct, 4, 2) fixed.
    The view follows the robot's centre: 3.2 x 1.6 sim units, 0.6 below and 1.0 above it."""
    from PIL import Image, ImageDraw

    # one fixed palette, drawn in directly (quantising RGB frames would cost more than drawing them)
    palette = ["#ffffff", "#000000", "#333333", TERRAIN_COLOUR, "#8c6d31", *MATERIAL_COLOURS]
    white, black, outline, terrain, box = range(5)
    colours = [5 + int(m) for m in robot_cell_materials(body)]
    flat = [int(c[i : i + 2], 16) for c in palette for i in (1, 3, 5)]
    half_w, below, above = 1.6, 0.6, 1.0
    width, height = int(2 * half_w * pixels_per_unit), int((below + above) * pixels_per_unit)
    top = 14 if title else 0
    terrain_polys = np.asarray(terrain_polys, dtype=np.float64).reshape(-1, 4, 2)
    images = []
    for pos in np.asarray(frames, dtype=np.float64):
        robot = pos[robot_cells]
        centre = robot.reshape(-1, 2).mean(axis=0)
        origin = np.array([centre[0] - half_w, centre[1] + above])

        def to_pixels(poly):
            xy = (poly - origin) * np.array([pixels_per_unit, -pixels_per_unit]) + np.array([0.0, top])
            return [tuple(p) for p in xy]

        img = Image.new("P", (width, height + top), white)
        img.putpalette(flat)
        draw = ImageDraw.Draw(img)
        if len(terrain_polys):
            near = np.abs(terrain_polys[:, :, 0].mean(axis=1) - centre[0]) < half_w + 0.2
            for poly in terrain_polys[near]:
                draw.polygon(to_pixels(poly), fill=terrain)
        for poly, colour in zip(robot, colours):
            draw.polygon(to_pixels(poly), fill=colour, outline=outline)
        for poly in pos[other_cells] if len(other_cells) else ():
            draw.polygon(to_pixels(poly), fill=box, outline=outline)
        if title:
            draw.rectangle([0, 0, width, top - 1], fill=white)
            draw.text((4, 1), title, fill=black)
        images.append(img)
    buf = io.BytesIO()
    images[0].save(buf, format="GIF", save_all=True, append_images=images[1:], duration=int(1000 / fps), loop=0)
    atomic_write_bytes(path, buf.getvalue())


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


def plot_band_curves(
    curves: dict,
    path,
    ylabel: str,
    xlabel: str = "evaluations",
    title: str | None = None,
    band: str = "minmax",
    colours: dict | None = None,
    integer_x: bool = False,
) -> None:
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
