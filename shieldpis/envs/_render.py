"""Offscreen rendering of a scene to an RGB array (matplotlib's Agg canvas; matplotlib imported on first use)."""

from __future__ import annotations

import numpy as np

from shieldpis.scene import Scene

FIGSIZE = (16.0, 1.6)  # [in] a wide strip at true aspect: the road is about 540 m long and 20 m wide
DPI = 100
CAV_COLOUR = "#1f77b4"
HV_COLOURS = ("#7f7f7f", "#ff7f0e", "#2ca02c")  # normal, aggressive, timid
CRASHED_COLOUR = "#d62728"


def _corners(x, y, heading, length, width) -> np.ndarray:
    """The 4 corners ``(4, 2)`` of a box [m]."""
    c, s = np.cos(heading), np.sin(heading)
    local = np.array([[-length / 2, -width / 2], [length / 2, -width / 2], [length / 2, width / 2],
                      [-length / 2, width / 2]])
    return local @ np.array([[c, s], [-s, c]]) + np.array([x, y])


def render_scene(scene: Scene, title: str | None = None, figsize=FIGSIZE, dpi: int = DPI) -> np.ndarray:
    """An ``(H, W, 3)`` uint8 image of ``scene``: lane centre lines and edges, the obstacles, the vehicles
    (CAVs blue, HVs by style, crashed red); y grows downwards as in highway-env's viewer."""
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure
    from matplotlib.patches import Polygon

    road = scene.road
    fig = Figure(figsize=figsize, dpi=dpi)
    canvas = FigureCanvasAgg(fig)
    ax = fig.add_axes((0.005, 0.0, 0.99, 0.85 if title else 1.0))
    for k in range(road.n_lanes):
        s = np.linspace(0.0, float(road.length[k]), 60)
        for r, style in ((0.0, ":"), (-road.width[k] / 2, "-"), (road.width[k] / 2, "-")):
            p = road.position(np.full(s.shape, k), s, np.full(s.shape, r))
            ax.plot(p[:, 0], p[:, 1], style, color="#bbbbbb" if r == 0 else "#555555", linewidth=0.6)
    for box in road.obstacle_boxes:
        ax.add_patch(Polygon(_corners(*box), closed=True, color="black"))
    for i in range(scene.n_vehicles):
        if scene.crashed[i]:
            colour = CRASHED_COLOUR
        elif scene.is_cav[i]:
            colour = CAV_COLOUR
        else:
            colour = HV_COLOURS[int(scene.style[i])]
        box = _corners(scene.x[i], scene.y[i], scene.heading[i], scene.length[i], scene.width[i])
        ax.add_patch(Polygon(box, closed=True, color=colour))
        ax.annotate(scene.ids[i], (scene.x[i], scene.y[i] - 1.6), fontsize=4, ha="center")
    ends = road.position(np.arange(road.n_lanes), road.length, 0.0)
    starts = road.position(np.arange(road.n_lanes), 0.0, 0.0)
    xs = np.concatenate([ends[:, 0], starts[:, 0], scene.x])
    ax.set_xlim(float(xs.min()) - 10.0, float(xs.max()) + 10.0)
    ys = np.concatenate([ends[:, 1], starts[:, 1], scene.y])
    ax.set_ylim(float(ys.max()) + 6.0, float(ys.min()) - 6.0)
    ax.set_aspect("equal")
    ax.set_axis_off()
    if title:
        fig.suptitle(title, fontsize=8)
    canvas.draw()
    image = np.asarray(canvas.buffer_rgba())[..., :3].copy()
    return image.astype(np.uint8)


__all__ = ["render_scene"]
