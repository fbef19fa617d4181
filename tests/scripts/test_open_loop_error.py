"""scripts/open_loop_error.py on real tiny checkpoints: the agent's open-loop actions on a held-out demo are the
policy's actions on the training windows, its error is theirs, and the held-out MSE that training logged is
recomputed exactly."""

import json

import h5py
import numpy as np
import pytest

from scripts.open_loop_error import check, main
from stamp_ms.errors import StampError
from stamp_ms.models import make_config
from tests.conftest import run_cli
from tests.train.conftest import small_dataset  # noqa: F401  (the fixture)
from train.trainer import TrainConfig, Trainer

pytestmark = pytest.mark.slow  # trains tiny policies


def trained(data, out, policy: str):
    tcfg = TrainConfig(data=str(data), out=str(out), steps=4, batch_size=16, lr=1e-3, warmup_steps=1, eval_every=1)
    Trainer(tcfg, make_config(policy, "tiny", num_points=128)).train(progress=False)
    return out / "latest.pt"


@pytest.fixture(scope="module")
def stamp_ckpt(small_dataset, tmp_path_factory):  # noqa: F811
    return trained(small_dataset, tmp_path_factory.mktemp("stamp"), "stamp")


@pytest.mark.parametrize("policy", ["stamp", "flowpolicy", "dp3"])
def test_the_agent_acts_on_the_training_windows_and_the_logged_error_is_recomputed(small_dataset, tmp_path, stamp_ckpt, policy):  # noqa: F811
    ckpt = stamp_ckpt if policy == "stamp" else trained(small_dataset, tmp_path, policy)
    row = check(ckpt, small_dataset, draws=4)
    with h5py.File(small_dataset) as f:
        steps = sum(len(f[f"data/{n.decode()}/actions"]) for n in f["mask/valid"][()])
    assert (row["held_out_demos"], row["steps"], row["step"], row["n_act"]) == (1, steps, 4, 3)
    assert row["logged_equal"] and row["recomputed_mse"] == pytest.approx(row["logged_mse"], rel=1e-6)
    assert set(row["agent"]) == ({"full window", "streaming"} if policy == "stamp" else {"full window"})  # memory: STAMP only
    for a in row["agent"].values():
        assert a["same_windows"] and a["largest_action_gap"] < 1e-4
        assert np.isfinite(a["error"]).all() and a["error"][1] > 0 and a["two_se"] > 0  # 4 noise keys: 4 different errors
        assert a["gap"] == pytest.approx(a["error"][0] - row["windows_at_agent_steps"][0])
    assert row["holds"] == all(a["same_error"] for a in row["agent"].values())


def test_weights_other_than_the_logged_ones_are_named(small_dataset, stamp_ckpt, tmp_path, capsys):  # noqa: F811
    run = tmp_path / "run"
    run.mkdir()
    (run / "latest.pt").write_bytes(stamp_ckpt.read_bytes())
    lines = (stamp_ckpt.parent / "metrics.jsonl").read_text().splitlines()
    entry = next(json.loads(x) for x in reversed(lines) if '"eval/val_action_mse"' in x)
    assert entry["step"] == 4
    (run / "metrics.jsonl").write_text("\n".join(lines + [json.dumps({**entry, "eval/val_action_mse": 9.0}), '{"step": 4, "eva']))
    assert main(["--data", str(small_dataset), "--ckpt", str(run / "latest.pt"), "--draws", "4", "--json", str(tmp_path / "o.json")]) == 0
    assert "not the logged weights" in capsys.readouterr().out  # the last line of the step counts; a cut line is skipped
    assert json.loads((tmp_path / "o.json").read_text())[0]["logged_mse"] == 9.0


def test_another_dataset_no_held_out_demo_and_an_input_as_json_are_refused(small_dataset, stamp_ckpt, tmp_path):  # noqa: F811
    with pytest.raises(StampError, match="is one of the inputs; nothing was written"):
        main(["--data", str(small_dataset), "--ckpt", str(stamp_ckpt), "--json", str(stamp_ckpt)])
    data = tmp_path / "no-valid.h5"
    data.write_bytes(small_dataset.read_bytes())
    with h5py.File(data, "r+") as f:
        names = list(f["mask/train"][()]) + list(f["mask/valid"][()])
        del f["mask/train"], f["mask/valid"]
        f["mask/train"], f["mask/valid"] = np.array(names, dtype="S"), np.array([], dtype="S")
    with pytest.raises(StampError, match="holds no held-out demos"):
        check(stamp_ckpt, data, draws=4)
    other = tmp_path / "other.h5"
    r = run_cli("collect", "--task", "reach", "--episodes", "3", "--max-steps", "100", "--num-points", "128",
                "--valid-fraction", "0.34", "--out", other)  # the same task, other demos
    assert r.returncode == 0, r.stderr
    with pytest.raises(StampError, match=r"(?s)was trained on another dataset .*\n  num_demos: existing 2 vs requested 3\nGive the --data it was trained on"):
        check(stamp_ckpt, other, draws=4)
