"""scripts/plate_slide_time_shift.py on real tiny checkpoints: a policy without a time embedding cannot move with the
clock, one with the absolute index can; every change is measured with the same noise."""

import pytest

from scripts.plate_slide_time_shift import shift_check
from stamp_ms.models import make_config
from tests.train.conftest import small_dataset  # noqa: F401  (the fixture)
from train.trainer import TrainConfig, Trainer

pytestmark = pytest.mark.slow  # trains two tiny policies


@pytest.mark.parametrize("time_embedding", [True, False])
def test_only_a_policy_with_the_clock_moves_with_it(small_dataset, tmp_path, time_embedding):  # noqa: F811
    tcfg = TrainConfig(data=str(small_dataset), out=str(tmp_path), steps=3, batch_size=16, lr=1e-3, warmup_steps=1, eval_every=0)
    Trainer(tcfg, make_config("stamp", "tiny", time_embedding=time_embedding)).train(progress=False)
    row = shift_check(tmp_path / "latest.pt", small_dataset, range(20, 41), shift=15)
    assert row["windows"] == 21 and row["time_index"] == ("absolute" if time_embedding else "none")
    assert (row["shift_change"] > 0) == time_embedding
    assert row["noise_change"] > 0 and row["scene_change"] > 0 and row["demo_change"] > 0
