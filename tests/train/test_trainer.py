"""Training: frame sharing, learning, checkpoints, exact resume, DDP, errors."""

import json
import math
import os
import subprocess
import sys

import numpy as np
import pytest
import torch

from stamp_ms.checkpoint import policy_from_checkpoint
from stamp_ms.data import WindowConfig, WindowDataset
from stamp_ms.data.stretch_batches import StretchDataset, collate_stretches
from stamp_ms.errors import StampError
from stamp_ms.models import make_config, make_policy
from tests.conftest import REPO
from train.trainer import TrainConfig, Trainer, held_out_action_error

pytestmark = pytest.mark.slow  # trains or runs rollouts: `make test-fast` leaves it out


def trainer(data, out, policy="stamp", steps=20, batch=32, lr=1e-3, **kw):
    pcfg = make_config(policy, "tiny", **kw.pop("model", {}))
    tcfg = TrainConfig(data=str(data), out=str(out), steps=steps, batch_size=batch, stretch=16, lr=lr, warmup_steps=5,
                       save_every=10**9, eval_every=0, log_every=1, **kw)
    return Trainer(tcfg, pcfg)


def window_batch(ds: WindowDataset, indices):
    items = [ds[i] for i in indices]
    return {k: torch.stack([it[k] for it in items]) for k in items[0]}


def test_frame_sharing_gives_the_per_window_gradient(small_dataset):
    cfg = make_config("stamp", "tiny", teacher="stopgrad", num_points=128)
    wcfg = WindowConfig(cfg.obs_horizon, cfg.past_actions, cfg.action_horizon)
    stretches = StretchDataset(small_dataset, wcfg, split="train", stretch=16)
    windows = WindowDataset(small_dataset, wcfg, split="train")
    shared = collate_stretches([stretches[0], stretches[5]])
    starts = [stretches.stretches[i][1] for i in (0, 5)]
    per_window = window_batch(windows, [t0 + j for t0 in starts for j in range(16)])
    # each frame once: 16 + up to 7 history frames per stretch, instead of 8 per window (256)
    assert shared["frame_point_cloud"].shape[0] == sum(16 + min(7, t0) for t0 in starts) < 256
    torch.manual_seed(0)
    policy = make_policy(cfg)
    noise = policy.draw_noise(32, torch.Generator().manual_seed(1))
    grads = []
    for batch in (shared, per_window):
        policy.zero_grad()
        loss, _ = policy.compute_loss(batch, noise)
        loss.backward()
        grads.append({n: p.grad.clone() for n, p in policy.named_parameters() if p.grad is not None})
    assert grads[0].keys() == grads[1].keys()
    for name in grads[0]:
        torch.testing.assert_close(grads[0][name], grads[1][name], rtol=1e-4, atol=1e-7, msg=name)


@pytest.mark.parametrize("policy", ["stamp", "flowpolicy", "dp3"])
def test_loss_decreases(small_dataset, tmp_path, policy):
    model = {"cfm_delta_t": 0.1} if policy != "dp3" else {}
    tr = trainer(small_dataset, tmp_path / policy, policy=policy, steps=100, lr=2e-3, model=model)
    tr.train(progress=False)
    losses = [json.loads(line)["train/loss"] for line in open(tmp_path / policy / "metrics.jsonl") if "train/loss" in line]
    # measured on one reach demo: last/first = 0.51 (stamp), 0.57 (flowpolicy), 0.13 (dp3); at 150 steps 0.42, 0.45, 0.02
    assert np.mean(losses[-20:]) < 0.7 * np.mean(losses[:20])


def test_tiny_stamp_overfits_one_demo_and_one_step_sampling_reproduces_it(small_dataset, tmp_path):
    """One demo, 1000 steps of batch 16 (3 min on one core beside another test). Delta t = 0.1 instead of the spec's
    0.01 so that the data reaches the flow within a CPU test's budget: the data enters the consistency loss only
    through samples whose r reaches a segment end, 20% of a batch instead of 2%. Measured: MSE 0.36 of the action
    variance (0.32 with batch 32, at 1.5 x the time; batch 16 at lr 3e-3 or 4e-3 does not fit: 1.3, 1.8)."""
    tr = trainer(small_dataset, tmp_path / "fit", steps=1000, batch=16, lr=2e-3, model={"cfm_delta_t": 0.1}, seed=0)
    tr.train(progress=False)
    ds = WindowDataset(small_dataset, WindowConfig(8, 4, 4), split="train")
    b = window_batch(ds, range(len(ds)))
    policy = tr.ema.model
    assert policy.nfe == 1
    pred = policy.predict_action(b, generator=torch.Generator().manual_seed(0))
    moving = (b["actions"].amax((0, 1)) - b["actions"].amin((0, 1))) > 1e-6
    err = ((pred - b["actions"]) ** 2)[..., moving].mean().item()
    spread = b["actions"][..., moving].var().item()
    # the one-step samples explain at least half of the demo's action variance
    assert err < 0.5 * spread, f"action MSE {err:.4g} vs action variance {spread:.4g}"


def test_checkpoint_round_trip_and_exact_resume(small_dataset, tmp_path):
    full = trainer(small_dataset, tmp_path / "full", steps=12)
    full.train(progress=False)
    written = (tmp_path / "full" / "latest.pt").stat().st_ino  # an atomic write is a new file
    full.save("latest.pt")  # the state it already holds: not written again
    assert (tmp_path / "full" / "latest.pt").stat().st_ino == written
    again = trainer(small_dataset, tmp_path / "full", steps=12)
    again.load(tmp_path / "full" / "latest.pt")  # a resume of a finished run: the file it loaded holds this state
    again.train(progress=False)
    assert (tmp_path / "full" / "latest.pt").stat().st_ino == written
    half = trainer(small_dataset, tmp_path / "half", steps=12)
    half.train(progress=False, stop_at=5)  # as if stopped after step 5: mid-epoch (3 steps each)
    resumed = trainer(small_dataset, tmp_path / "half", steps=12)
    resumed.load(tmp_path / "half" / "latest.pt")
    assert resumed.state.step == 5 and resumed.state.batch_in_epoch == 2
    resumed.train(progress=False)
    for (n, a), b in zip(full.policy.state_dict().items(), resumed.policy.state_dict().values(), strict=True):
        assert torch.equal(a, b), n
    losses = lambda p: [json.loads(x)["train/loss"] for x in open(p / "metrics.jsonl") if "train/loss" in x]
    assert losses(tmp_path / "full")[5:] == losses(tmp_path / "half")[5:12]
    # resuming with another model config is refused, naming the field
    with pytest.raises(StampError, match="use_gating: existing True vs requested False"):
        trainer(small_dataset, tmp_path / "other", steps=12, model={"use_gating": False}).load(tmp_path / "full" / "latest.pt")
    # the checkpoint alone rebuilds the EMA policy, normalisers (the point cloud's too) and configs included
    policy, ck = policy_from_checkpoint(tmp_path / "full" / "latest.pt")
    assert ck["dataset"]["task"] == "reach-v3" and ck["train_config"]["steps"] == 12
    assert torch.equal(policy.point_norm.high, full.policy.point_norm.high) and ck["format"] == 3
    ds = WindowDataset(small_dataset, WindowConfig(8, 4, 4), split="valid")
    b = window_batch(ds, range(8))
    g = lambda: torch.Generator().manual_seed(3)
    assert torch.equal(policy.predict_action(b, generator=g()), full.ema.model.predict_action(b, generator=g()))


def test_a_file_without_held_out_demos_is_said(reach_dataset, tmp_path, capsys):
    """Issue #26: no demo in mask/valid means no held-out error and no best.pt; training says so before it starts."""
    Trainer(TrainConfig(data=str(reach_dataset[0]), out=str(tmp_path), steps=1, batch_size=16), make_config("stamp", "tiny"))
    err = capsys.readouterr().err
    assert "holds no demos in mask/valid" in err and "writes no best.pt" in err


def test_ddp_with_two_gloo_processes_matches_one_process(small_dataset, tmp_path):
    args = ["--data", str(small_dataset), "--preset", "tiny", "--steps", "4", "--batch-size", "32", "--eval-every", "0", "--lr", "1e-3",
            "--final-episodes", "0", "--rollout-episodes", "0"]  # only the weights are compared: no rollouts at all
    env = {**os.environ, "OMP_NUM_THREADS": "1"}
    single = subprocess.run([sys.executable, "train/run.py", *args, "--out", str(tmp_path / "one")], cwd=REPO,
                            capture_output=True, text=True, env=env, timeout=600)
    assert single.returncode == 0, single.stderr[-2000:]
    ddp = subprocess.run([sys.executable, "-m", "torch.distributed.run", "--nproc-per-node", "2", "--master-port", "29517",
                          "train/run.py", *args, "--out", str(tmp_path / "two")], cwd=REPO, capture_output=True, text=True,
                         env=env, timeout=600)
    assert ddp.returncode == 0, ddp.stderr[-8000:]
    a = torch.load(tmp_path / "one" / "latest.pt", weights_only=False)
    b = torch.load(tmp_path / "two" / "latest.pt", weights_only=False)
    assert a["state"]["step"] == b["state"]["step"] == 4
    for name in a["model"]:
        torch.testing.assert_close(a["model"][name], b["model"][name], rtol=1e-4, atol=1e-6, msg=name)


def test_cli_errors_are_clear(small_dataset, tmp_path):
    run = lambda *a: subprocess.run([sys.executable, "train/run.py", *map(str, a)], cwd=REPO, capture_output=True, text=True)
    r = run("--data", small_dataset, "--policy", "nope")
    assert r.returncode == 2 and "invalid choice" in r.stderr
    r = run("--data", small_dataset, "--history", "4", "--preset", "tiny", "--out", tmp_path / "x")
    assert r.returncode == 2 and "odd history" in r.stderr and "Traceback" not in r.stderr
    bad = tmp_path / "bad.h5"
    bad.write_text("nope")
    r = run("--data", bad, "--preset", "tiny", "--out", tmp_path / "y")
    assert r.returncode == 2 and "corrupt" in r.stderr
    r = run("--data", small_dataset, "--policy", "dp3", "--no-pyramid", "--out", tmp_path / "z")
    assert r.returncode == 2 and "ablations" in r.stderr
    with pytest.raises(StampError, match="multiple of --stretch"):
        trainer(small_dataset, tmp_path / "w", batch=20)


@pytest.mark.parametrize("policy", ["stamp", "flowpolicy", "dp3"])
def test_every_policy_normalises_the_point_cloud_fitted_on_the_training_clouds(small_dataset, tmp_path, policy):
    tr = trainer(small_dataset, tmp_path / policy, policy=policy)
    clouds = WindowDataset(small_dataset, tr.pcfg.window_config(), split="train").all_obs("point_cloud").reshape(-1, 3)
    assert torch.equal(tr.policy.point_norm.low, torch.as_tensor(clouds.min(0)))
    assert torch.equal(tr.policy.point_norm.high, torch.as_tensor(clouds.max(0)))
    assert tr.pcfg.num_points == 128  # the file's 128 points: fewer than either preset asks for
    assert "point_norm.low" in tr.checkpoint()["ema"]["model"]


@pytest.mark.parametrize("bf16", [False, True])
def test_fp32_and_no_gradient_clipping_unless_asked(small_dataset, tmp_path, monkeypatch, bf16):
    """DP3 / FlowPolicy neither clip nor autocast; bf16 is an opt-in, under which the loss is still fp32."""
    seen = {"max_norm": [], "autocast": [], "dtype": []}
    clip = torch.nn.utils.clip_grad_norm_
    monkeypatch.setattr(torch.nn.utils, "clip_grad_norm_", lambda params, max_norm: seen["max_norm"].append(max_norm) or clip(params, max_norm))
    model_loss = Trainer.model_loss

    def spy(self, batch, noise):
        seen["autocast"].append(torch.is_autocast_enabled("cpu"))
        loss, logs = model_loss(self, batch, noise)
        seen["dtype"].append(loss.dtype)
        return loss, logs

    monkeypatch.setattr(Trainer, "model_loss", spy)
    assert TrainConfig(data="x", out="y").grad_clip is None and not TrainConfig(data="x", out="y").bf16
    trainer(small_dataset, tmp_path / "run", steps=2, bf16=bf16).train(progress=False)
    assert all(math.isinf(m) for m in seen["max_norm"]) and len(seen["max_norm"]) == 2
    assert seen["autocast"] == [bf16, bf16] and seen["dtype"] == [torch.float32] * 2


def test_held_out_error_compares_the_executed_actions(small_dataset):
    """dp3's targets start at a_{t-1}, its predictions at a_t: the error is over a_t .. a_{t+n_act-1} for every policy."""
    cfg = make_config("dp3", "tiny", num_points=128)

    class Oracle(torch.nn.Module):
        def __init__(self):
            super().__init__()
            self.w = torch.nn.Parameter(torch.zeros(1))

        def predict_action(self, batch, generator=None):
            return batch["actions"][:, cfg.horizon_past:]

    assert held_out_action_error(Oracle(), str(small_dataset), cfg) == {"val_action_mse": 0.0}


FLOWPOLICY_ON_STAMP = dict(obs_horizon=2, past_actions=0, horizon_past=1, num_points=512, fuse_frame=False, condition="concat",
                           time_embedding=False, use_pyramid=False, use_gating=False, use_action_prior=False, inpaint_prob=0.0,
                           teacher="online")


def test_stamp_with_every_part_off_trains_flowpolicy_exactly(small_dataset, tmp_path):
    """Issue #23, rung 0 of the diagnosis ladder: the network follows the config's switches, not the policy's name, so
    FlowPolicy's preset written out on the stamp policy gives FlowPolicy's losses and weights, bit for bit."""
    fp = trainer(small_dataset, tmp_path / "fp", policy="flowpolicy", steps=4, model={"cfm_delta_t": 0.1})
    sp = trainer(small_dataset, tmp_path / "sp", policy="stamp", steps=4, model={**FLOWPOLICY_ON_STAMP, "cfm_delta_t": 0.1})
    assert {**fp.pcfg.to_dict(), "policy": "stamp"} == sp.pcfg.to_dict()
    for tr in (fp, sp):
        tr.train(progress=False)
    for (name, a), b in zip(fp.policy.state_dict().items(), sp.policy.state_dict().values(), strict=True):
        assert torch.equal(a, b), name
    losses = lambda p: [json.loads(x)["train/loss"] for x in open(p / "metrics.jsonl") if "train/loss" in x]
    assert losses(tmp_path / "fp") == losses(tmp_path / "sp")


def test_the_teacher_ema_is_its_own_and_resumes_exactly(small_dataset, tmp_path):
    """Teacher "ema": a constant-decay EMA beside the evaluation EMA, the teacher of the loss, in the checkpoint, resumed."""
    model = {"teacher": "ema", "teacher_decay": 0.5, "cfm_delta_t": 0.1}
    full = trainer(small_dataset, tmp_path / "full", steps=6, model=model)
    before = {k: v.clone() for k, v in full.policy.state_dict().items()}
    full.train(progress=False)
    assert full.teacher_ema.decay() == 0.5 and full.ema.decay() != 0.5
    # after one update from the same start, teacher = 0.5 * start + 0.5 * weights: it differs from both EMAs' schedules
    differs = [k for k, v in full.teacher_ema.model.state_dict().items() if not torch.equal(v, full.ema.model.state_dict()[k])]
    assert differs and any(not torch.equal(full.teacher_ema.model.state_dict()[k], before[k]) for k in differs)
    assert "teacher_ema" in full.checkpoint() and "teacher_ema" not in trainer(small_dataset, tmp_path / "x", steps=1).checkpoint()
    half = trainer(small_dataset, tmp_path / "half", steps=6, model=model)
    half.train(progress=False, stop_at=3)
    half.save("latest.pt")
    resumed = trainer(small_dataset, tmp_path / "half", steps=6, model=model)
    resumed.load(tmp_path / "half" / "latest.pt")
    resumed.train(progress=False)
    for (n, a), b in zip(full.teacher_ema.model.state_dict().items(), resumed.teacher_ema.model.state_dict().values(), strict=True):
        assert torch.equal(a, b), n
    for (n, a), b in zip(full.policy.state_dict().items(), resumed.policy.state_dict().values(), strict=True):
        assert torch.equal(a, b), n
