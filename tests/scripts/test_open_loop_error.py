"""scripts/open_loop_error.py on real tiny checkpoints: the agent's open-loop actions on a held-out demo are the
policy's actions on the training windows, and the held-out MSE that training logged is recomputed exactly."""

import json

import h5py
import numpy as np
import pytest

from scripts.open_loop_error import check, main
from stamp_ms.errors import StampError
from stamp_ms.models import make_config
from tests.train.conftest import small_dataset  # noqa: F401  (the fixture)
from train.trainer import TrainConfig, Trainer

pytestmark = pytest.mark.slow  # trains tiny policies


def trained(data, out, policy: str):
    tcfg = TrainConfig(data=str(data), out=str(out), steps=4, batch_size=16, lr=1e-3, warmup_steps=1, eval_every=1)
    Trainer(tcfg, make_config(policy, "tiny", num_points=128)).train(progress=False)
    return out / "latest.pt"


@pytest.mark.parametrize("policy", ["stamp", "flowpolicy"])
def test_the_agent_acts_on_the_training_windows_and_the_logged_error_is_recomputed(small_dataset, tmp_path, policy):  # noqa: F811
    ckpt = trained(small_dataset, tmp_path, policy)
    row = check(ckpt, small_dataset, draws=3)
    with h5py.File(small_dataset) as f:
        steps = sum(len(f[f"data/{n.decode()}/actions"]) for n in f["mask/valid"][()])
    assert (row["held_out_demos"], row["steps"], row["step"]) == (1, steps, 4)
    assert row["logged_mse"] is not None and row["logged_equal"] and row["recomputed_mse"] == pytest.approx(row["logged_mse"], rel=1e-6)
    assert row["actions_equal"] and row["largest_action_gap"] < 1e-4
    assert set(row["agent"]) == ({"full window", "streaming"} if policy == "stamp" else {"full window"})  # memory: STAMP only
    for a in row["agent"].values():
        assert np.isfinite(a["error"]).all() and a["error"][1] > 0 and a["two_se"] > 0  # 3 noise keys: 3 different errors


def test_weights_other_than_the_logged_ones_are_named(small_dataset, tmp_path, capsys):  # noqa: F811
    ckpt = trained(small_dataset, tmp_path, "stamp")
    lines = (tmp_path / "metrics.jsonl").read_text().splitlines()
    entry = json.loads(lines[-1]) if "eval/val_action_mse" in lines[-1] else next(json.loads(x) for x in lines if "eval/" in x)
    (tmp_path / "metrics.jsonl").write_text("\n".join(lines + [json.dumps({**entry, "eval/val_action_mse": 9.0}), '{"step": 4, "eva']))
    assert main(["--data", str(small_dataset), "--ckpt", str(ckpt), "--draws", "2", "--json", str(tmp_path / "o.json")]) == 0
    assert "not the logged weights" in capsys.readouterr().out  # the last line of the step counts; a cut line is skipped
    assert json.loads((tmp_path / "o.json").read_text())[0]["logged_mse"] == 9.0


def test_no_held_out_demo_and_an_input_as_json_are_refused(small_dataset, tmp_path):  # noqa: F811
    ckpt = trained(small_dataset, tmp_path, "stamp")
    with pytest.raises(StampError, match="is one of the inputs; nothing was written"):
        main(["--data", str(small_dataset), "--ckpt", str(ckpt), "--json", str(ckpt)])
    data = tmp_path / "no-valid.h5"
    data.write_bytes(small_dataset.read_bytes())
    with h5py.File(data, "r+") as f:
        names = list(f["mask/train"][()]) + list(f["mask/valid"][()])
        del f["mask/train"], f["mask/valid"]
        f["mask/train"], f["mask/valid"] = np.array(names, dtype="S"), np.array([], dtype="S")
    with pytest.raises(StampError, match="holds no held-out demos"):
        check(ckpt, data, draws=2)
