"""Pictures of point clouds (PNG), so users can see what the policy sees."""

from __future__ import annotations

import os
from typing import Sequence

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt
import numpy as np


def plot_clouds(
    clouds: Sequence[np.ndarray],
    titles: Sequence[str],
    out_png: str | os.PathLike,
    colors: Sequence[np.ndarray | None] | None = None,
    suptitle: str = "",
    elev: float = 25.0,
    azim: float = -60.0,
) -> None:
    """One 3-D scatter panel per cloud, sharing axis limits; colour by rgb when given, else by height."""
    n = len(clouds)
    allpts = np.concatenate(clouds)
    lo, hi = allpts.min(0), allpts.max(0)
    centre, half = (lo + hi) / 2, (hi - lo).max() / 2
    fig = plt.figure(figsize=(4.0 * n, 4.2))
    for i, (pts, title) in enumerate(zip(clouds, titles)):
        ax = fig.add_subplot(1, n, i + 1, projection="3d")
        col = colors[i] if colors is not None else None
        if col is not None:
            ax.scatter(pts[:, 0], pts[:, 1], pts[:, 2], s=1.5, c=col.astype(np.float32) / 255.0)
        else:
            ax.scatter(pts[:, 0], pts[:, 1], pts[:, 2], s=1.5, c=pts[:, 2], cmap="viridis")
        for setlim, c in zip((ax.set_xlim, ax.set_ylim, ax.set_zlim), centre):
            setlim(c - half, c + half)
        ax.set_xlabel("x")
        ax.set_ylabel("y")
        ax.set_zlabel("z")
        ax.view_init(elev=elev, azim=azim)
        ax.set_title(title, fontsize=9)
    if suptitle:
        fig.suptitle(suptitle, fontsize=10)
    fig.tight_layout()
    fig.savefig(out_png, dpi=110)
    plt.close(fig)
