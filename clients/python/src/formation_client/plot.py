"""Figures like the paper's: the vehicles' paths among the obstacles, and
the formation error over time. Needs matplotlib (``pip install
'./clients/python[plot]'``)."""

from __future__ import annotations

from typing import Any, Dict, List, Optional

import numpy as np

from .arrays import Trajectory


def _matplotlib():
    try:
        import matplotlib
    except ImportError as e:  # pragma: no cover - depends on the install
        raise RuntimeError("plots need matplotlib: pip install 'formation-client[plot]'") from e
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def draw_obstacle(ax: Any, o: Dict[str, Any]) -> None:
    from matplotlib import patches

    style = dict(facecolor="#c8a070", edgecolor="#8a6a40", alpha=0.6)
    if o["type"] == "circle":
        ax.add_patch(patches.Circle((o["center"]["x"], o["center"]["y"]), o["radius"], **style))
    elif o["type"] == "rectangle":
        c, s = np.cos(o.get("angle", 0.0)), np.sin(o.get("angle", 0.0))
        hx, hy = o["half_extents"]["x"], o["half_extents"]["y"]
        pts = [(o["center"]["x"] + c * x - s * y, o["center"]["y"] + s * x + c * y) for x, y in [(-hx, -hy), (hx, -hy), (hx, hy), (-hx, hy)]]
        ax.add_patch(patches.Polygon(pts, closed=True, **style))
    elif o["type"] == "polygon":
        ax.add_patch(patches.Polygon([(v["x"], v["y"]) for v in o["vertices"]], closed=True, **style))
    else:  # polyline
        v = np.array([(p["x"], p["y"]) for p in o["vertices"]])
        ax.plot(v[:, 0], v[:, 1], color="#8a6a40", lw=3)


def figure(traj: Trajectory, path: Any, obstacles: Optional[List[Dict[str, Any]]] = None, title: str = "") -> None:
    """Saves the paths (start ○, end ▶ pointing along the heading, the
    leader dashed) and the error curves (max and RMS) to ``path``."""
    plt = _matplotlib()
    fig, (a, b) = plt.subplots(1, 2, figsize=(12, 5), gridspec_kw={"width_ratios": [1.25, 1]})
    for o in obstacles or []:
        draw_obstacle(a, o)
    n = traj.positions.shape[1] if len(traj) else 0
    colours = plt.cm.tab20(np.linspace(0, 1, max(n, 1)))
    for i in range(n):
        p = traj.positions[:, i, :]
        a.plot(p[:, 0], p[:, 1], color=colours[i], lw=1.2)
        a.plot(*p[0], "o", color=colours[i], ms=4, mfc="none")
        h = traj.headings[-1, i]
        a.plot(*p[-1], marker=(3, 0, np.degrees(h) - 90), color=colours[i], ms=8)
    if len(traj):
        a.plot(traj.leader[:, 0], traj.leader[:, 1], "--", color="k", lw=1, label="leader")
        a.plot(*traj.leader[-1], "D", color="k", ms=5)
        a.legend(loc="best", fontsize=8)
    a.set_aspect("equal", adjustable="datalim")
    a.set_xlabel("x")
    a.set_ylabel("y")
    a.set_title(title or "paths")
    b.plot(traj.times, traj.error_max, label="max", color="tab:red")
    b.plot(traj.times, traj.error_rms, label="RMS", color="tab:blue")
    if len(traj) and np.nanmin(traj.error_max) > 0:
        b.set_yscale("log")
    b.set_xlabel("sim time (s)")
    b.set_ylabel("formation error")
    b.set_title("formation error")
    b.grid(alpha=0.3)
    b.legend()
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)
