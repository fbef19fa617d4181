"""scripts/plate_slide_hand_paths.py: a real tiny checkpoint's rollout gives one hand position per frame, and the
figure draws it beside the demos."""

import pytest

from scripts.plate_slide_hand_paths import demo_hand_paths, draw, rollout_hand_paths
from stamp_ms.models import make_config
from tests.train.conftest import small_dataset  # noqa: F401  (the fixture)
from train.trainer import TrainConfig, Trainer

pytestmark = pytest.mark.slow  # trains a tiny policy and rolls it out


def test_rollout_hand_paths_and_the_figure(small_dataset, tmp_path):  # noqa: F811
    tcfg = TrainConfig(data=str(small_dataset), out=str(tmp_path), steps=2, batch_size=16, lr=1e-3, warmup_steps=1, eval_every=0)
    Trainer(tcfg, make_config("stamp", "tiny")).train(progress=False)
    paths, ok = rollout_hand_paths(tmp_path / "latest.pt", episodes=1)
    demos = demo_hand_paths(small_dataset)
    assert len(paths) == len(ok) == 1 and paths[0].shape[1] == 3 and len(demos) == 2
    assert abs(paths[0][0] - demos[0][0]).max() < 0.05  # reach's hand starts where the demos' does
    draw(demos, {"tiny": (paths, ok)}, tmp_path / "f.png", "reach")
    assert (tmp_path / "f.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
