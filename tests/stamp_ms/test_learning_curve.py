"""The learning-curve PNG from metrics.jsonl."""

import json

import imageio.v2 as imageio
import pytest

from stamp_ms.learning_curve import plot_learning_curve


def test_plot_has_one_panel_per_series(tmp_path):
    rows = [{"step": s, "train/loss": 1.0 / s} for s in range(1, 30)] + [{"step": 10, "eval/success_rate": 0.2},
                                                                       {"step": 20, "eval/success_rate": 0.5}]
    (tmp_path / "metrics.jsonl").write_text("\n".join(json.dumps(r) for r in rows))
    two = imageio.imread(plot_learning_curve(tmp_path / "metrics.jsonl", tmp_path / "a.png"))
    (tmp_path / "only_loss.jsonl").write_text("\n".join(json.dumps(r) for r in rows[:29]))
    one = imageio.imread(plot_learning_curve(tmp_path / "only_loss.jsonl", tmp_path / "b.png"))
    assert two.shape[1] > 1.8 * one.shape[1]
    (tmp_path / "none.jsonl").write_text(json.dumps({"step": 1, "other": 2}))
    with pytest.raises(ValueError, match="has none of"):
        plot_learning_curve(tmp_path / "none.jsonl", tmp_path / "c.png")
