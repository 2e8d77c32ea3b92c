"""A PNG of one trial sample: map layers, agents, and the anchors coloured by the candidate's
verdict (green = compliant, red = violating). matplotlib Agg, shapely geometry drawn directly
(the devkit's descartes-based renderers are broken under shapely 2)."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import shapely

_LAYER_STYLE = {  # layer: (face colour, edge colour, z-order)
    "drivable_area": ("#d9d9d9", "none", 1),
    "walkway": ("#b9d3ee", "none", 2),
    "road_segment": ("none", "#bbbbbb", 2),
    "ped_crossing": ("#f6e27f", "#c9a800", 3),
    "stop_line": ("#e34a33", "#b30000", 4),
    "carpark_area": ("#e8dff5", "none", 2),
}


def _draw_polys(ax, geoms, face, edge, z, alpha=1.0):
    """Polygons with their holes (drivable areas are rings around blocks), drawn by the one
    shapely-to-matplotlib converter (:func:`pipeline.devkit.polygon_patch`)."""
    from pipeline.devkit import polygon_patch

    for g in geoms:
        for p in getattr(g, "geoms", [g]):
            if p.is_empty or p.geom_type != "Polygon":
                continue
            ax.add_patch(polygon_patch(p, facecolor=face, edgecolor=edge, linewidth=0.6, zorder=z, alpha=alpha))


def render_trial_png(ctx, compliant: np.ndarray, path: Path, title: str = "",
                     margin_m: float = 12.0) -> Path:
    """Draw ``ctx`` with ``compliant`` [K] and write ``path`` (atomically)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from pipeline.atomic import atomic_write_bytes

    pts = np.concatenate([ctx.anchors_global.reshape(-1, 2), ctx.agent.xy[None, :2]])
    lo, hi = pts.min(0) - margin_m, pts.max(0) + margin_m
    view = shapely.box(lo[0], lo[1], hi[0], hi[1])
    fig, ax = plt.subplots(figsize=(7, 7), dpi=110)
    for layer, (face, edge, z) in _LAYER_STYLE.items():
        if layer in ctx.map.layers:
            lay = ctx.map[layer]
            idx = lay.tree.query(view, predicate="intersects")
            _draw_polys(ax, lay.geoms[idx], face, edge, z)
    ag = ctx.agents
    if len(ag):
        near = shapely.intersects(ag.boxes, view)
        _draw_polys(ax, ag.boxes[near & ag.is_pedestrian], "#ff7f0e", "k", 6)
        _draw_polys(ax, ag.boxes[near & ~ag.is_pedestrian], "#6baed6", "k", 6)
    _draw_polys(ax, [ctx.agent.box], "#111111", "k", 7)
    compliant = np.asarray(compliant, dtype=bool)
    origin = np.asarray(ctx.agent.xy[:2], dtype=float)
    for ok, colour, z in ((True, "#2ca02c", 8), (False, "#d62728", 9)):
        for k in np.flatnonzero(compliant == ok):
            xy = np.vstack([origin, ctx.anchors_global[k]])
            ax.plot(xy[:, 0], xy[:, 1], color=colour, linewidth=0.9, alpha=0.8, zorder=z)
    ax.set_xlim(lo[0], hi[0])
    ax.set_ylim(lo[1], hi[1])
    ax.set_aspect("equal")
    n_ok = int(compliant.sum())
    ax.set_title(f"{title}\n{n_ok}/{len(compliant)} anchors compliant (green), "
                 f"{len(compliant) - n_ok} violating (red)", fontsize=9)
    ax.set_xlabel("x (m, east)")
    ax.set_ylabel("y (m, north)")
    import io

    buf = io.BytesIO()
    fig.savefig(buf, format="png")
    plt.close(fig)
    atomic_write_bytes(Path(path), buf.getvalue())
    return Path(path)


def pick_sample(per_sample: list[dict]) -> int:
    """The most informative sample: mixed verdicts first (fraction nearest 0.5), else the first."""
    best, score = 0, -1.0
    for i, row in enumerate(per_sample):
        f = row.get("fraction_compliant")
        if f is None:
            continue
        s = 1.0 - abs(f - 0.5) * 2 if 0.0 < f < 1.0 else 0.0
        if s > score:
            best, score = i, s
    return best
