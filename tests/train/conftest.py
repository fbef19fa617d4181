import pytest

from stamp_ms.models import make_config
from tests.conftest import run_cli
from train.trainer import TrainConfig, Trainer


@pytest.fixture(scope="session")
def small_dataset(tmp_path_factory):
    """Two real reach demos with 128-point clouds: one in mask/train, one in mask/valid."""
    out = tmp_path_factory.mktemp("train_data") / "reach128.h5"
    r = run_cli("collect", "--task", "reach", "--episodes", "2", "--max-steps", "100", "--num-points", "128",
                "--valid-fraction", "0.5", "--out", out)
    assert r.returncode == 0, r.stderr
    return out


def tiny_checkpoint(data, out, steps: int = 4, batch_size: int = 16):
    """latest.pt of a tiny STAMP trained for a few steps: a real checkpoint for evaluation tests (not a good policy)."""
    tcfg = TrainConfig(data=str(data), out=str(out), steps=steps, batch_size=batch_size, lr=1e-3, warmup_steps=2, eval_every=0)
    Trainer(tcfg, make_config("stamp", "tiny")).train(progress=False)
    return out / "latest.pt"
