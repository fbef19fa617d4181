"""Golden numerics of tiny stamp / flowpolicy / dp3 (issue #9), as LeRobot's backward-compatibility artifacts.

Fixed seeds, a synthetic file of three 40-step demos with 1024-point clouds (the baselines' 512 are chosen at load):
the losses of the first training steps, through the Trainer (windows, normalisers, noise, teacher), and the
trained weights' actions for two fixed held-out windows and fixed noise. Each policy at its defaults, and
"stamp-spec": STAMP at the spec's teacher, Δt and inpainting (its defaults before issue #23), the one entry that
reaches the evaluation-EMA teacher and inpainting. tests/stamp_ms/models/test_golden.py
compares them with tests/artifacts/golden_numerics.json; after an intended change regenerate that file with

    .venv/bin/python scripts/regen_golden.py
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import numpy as np
import torch

from stamp_ms.data import WindowDataset
from stamp_ms.data.hdf5_format import Episode, write_dataset
from stamp_ms.models import make_config
from train.trainer import TrainConfig, Trainer

ARTIFACT = Path(__file__).resolve().parents[2] / "artifacts" / "golden_numerics.json"
STEPS = 3
# name -> (policy, config overrides)
GOLDEN_CONFIGS: dict[str, tuple[str, dict[str, Any]]] = {
    "stamp": ("stamp", {}), "flowpolicy": ("flowpolicy", {}), "dp3": ("dp3", {}),
    "stamp-spec": ("stamp", {"teacher": "eval-ema", "cfm_delta_t": 1e-2, "inpaint_prob": 0.25}),
}


def write_synthetic(path: Path) -> Path:
    rng = np.random.default_rng(0)
    demos = []
    for _ in range(3):
        T = 40
        t = np.linspace(0, 1, T, dtype=np.float32)[:, None]
        actions = np.sin(2 * np.pi * t * [1, 2, 3, 4] + rng.uniform(0, np.pi, 4)).astype(np.float32)
        state = np.concatenate([np.cumsum(actions, 0) * 0.01, rng.normal(size=(T, 5)) * 0.01], 1).astype(np.float32)
        clouds = (rng.uniform(-0.3, 0.3, (T, 1024, 3)) + state[:, None, :3]).astype(np.float32)
        demos.append(Episode(actions=actions, rewards=np.zeros(T, np.float32), dones=np.zeros(T, np.uint8),
                             obs={"point_cloud": clouds, "agent_pos": state}))
    write_dataset(path, demos, suite="metaworld", task="golden", env_args={}, config={}, extra={}, valid_fraction=1 / 3)
    return path


def golden_numbers(name: str, workdir: Path) -> dict[str, Any]:
    """The first STEPS losses and the trained weights' actions (data units) for two held-out windows."""
    policy, overrides = GOLDEN_CONFIGS[name]
    data = workdir / "golden.h5"
    if not data.exists():
        write_synthetic(data)
    tcfg = TrainConfig(data=str(data), out=str(workdir / name), steps=STEPS, batch_size=32, stretch=16, lr=1e-3,
                       warmup_steps=2, seed=0, save_every=10**9, eval_every=0, log_every=1)
    tr = Trainer(tcfg, make_config(policy, "tiny", **overrides), eval_hook=lambda p, epoch: {})
    tr.train(progress=False)
    lines = (workdir / name / "metrics.jsonl").read_text().splitlines()
    losses = [m["train/loss"] for m in map(json.loads, lines) if "train/loss" in m]
    ds = WindowDataset(data, tr.pcfg.window_config(), split="valid")
    batch = {k: torch.stack([ds[i][k] for i in (0, 25)]) for k in ds[0]}
    noise = torch.randn(2, tr.pcfg.action_horizon, tr.pcfg.action_dim, generator=torch.Generator().manual_seed(0))
    actions = tr.policy.eval().predict_action(batch, noise=noise)
    return {"losses": losses, "actions": actions.tolist()}


def all_golden_numbers(workdir: Path) -> dict[str, dict[str, Any]]:
    return {name: golden_numbers(name, workdir) for name in GOLDEN_CONFIGS}
