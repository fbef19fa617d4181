"""A learning-curve PNG from a run's metrics.jsonl: training loss, held-out action error, rollout success."""

from __future__ import annotations

import json
import os
from pathlib import Path

PANELS = (("train/loss", "training loss", True), ("eval/val_action_mse", "held-out action MSE (EMA)", True),
          ("eval/success_rate", "rollout success rate (EMA)", False))


def read_metrics(path: str | os.PathLike) -> list[dict]:
    with open(path) as fh:
        return [json.loads(line) for line in fh if line.strip()]


def plot_learning_curve(metrics_path: str | os.PathLike, out_png: str | os.PathLike, title: str = "") -> Path:
    """One panel per logged series that exists, against the optimiser step. Matplotlib is imported here: every
    program that trains imports this module, and pyplot costs ~0.6 s of each one's start."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    rows = read_metrics(metrics_path)
    panels = [(k, label, log) for k, label, log in PANELS if any(k in r for r in rows)]
    if not panels:
        raise ValueError(f"{metrics_path} has none of {[k for k, _, _ in PANELS]}")
    fig, axes = plt.subplots(1, len(panels), figsize=(4.2 * len(panels), 3.2), squeeze=False)
    for ax, (key, label, log) in zip(axes[0], panels):
        pts = [(r["step"], r[key]) for r in rows if key in r]
        ax.plot(*zip(*pts), marker="o" if len(pts) < 30 else None, ms=3)
        ax.set_title(label, fontsize=10)
        ax.set_xlabel("step")
        if log and all(v > 0 for _, v in pts):
            ax.set_yscale("log")
        if key == "eval/success_rate":
            ax.set_ylim(-0.05, 1.05)
        ax.grid(alpha=0.3)
    if title:
        fig.suptitle(title, fontsize=10)
    fig.tight_layout()
    out = Path(out_png)
    out.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(out, dpi=110)
    plt.close(fig)
    return out
