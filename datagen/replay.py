"""Replay a stored demo's actions from its stored initial state and measure how far the states drift.

MuJoCo is deterministic on one machine, so a faithful file replays with zero
drift and succeeds again; drift or a lost success means the file does not
describe the episode that produced it (other package versions, other settings).
"""

from __future__ import annotations

import json
from dataclasses import dataclass

import numpy as np

from datagen.collection import CollectConfig
from envs import make_env
from stamp_ms.data.hdf5_format import demo_keys, open_dataset, read_array
from stamp_ms.errors import DatasetError


@dataclass
class ReplayReport:
    demo: str
    steps: int
    success_stored: bool
    success_replayed: bool
    max_state_drift: float  # max |state_replayed - state_stored| over all steps and state entries
    final_state_drift: float
    max_cloud_drift: float  # max |point_cloud_replayed - stored| (m)


def replay_demo(path: str, demo: int) -> ReplayReport:
    with open_dataset(path) as f:
        keys = demo_keys(f)
        if not 0 <= demo < len(keys):
            raise DatasetError(f"{path} has demos 0..{len(keys) - 1}; there is no demo {demo}")
        g = f[f"data/{keys[demo]}"]
        if "states" not in g or "episode_record" not in g.attrs:
            raise DatasetError(f"{keys[demo]} has no stored simulator states (a converted dataset?); it cannot be replayed")
        cfg = CollectConfig.from_dict(json.loads(f["data"].attrs["config"]))
        record = json.loads(g.attrs["episode_record"])
        actions, states = read_array(g, "actions"), read_array(g, "states")
        clouds = read_array(g, "obs/point_cloud")
        success_stored = bool(g.attrs["success"])
    env = make_env(cfg.suite, cfg.task, cfg.obs, cfg.env_options)
    try:
        obs = env.reset_to(record, states[0])
        drift = np.zeros(len(actions))
        cloud_drift = np.zeros(len(actions))
        success = False
        for t, action in enumerate(actions):
            drift[t] = np.abs(env.get_sim_state() - states[t]).max()
            cloud_drift[t] = np.abs(obs["point_cloud"] - clouds[t]).max()
            result = env.step(action)
            success |= result.success
            obs = result.obs
    finally:
        env.close()
    return ReplayReport(keys[demo], len(actions), success_stored, success, float(drift.max()), float(drift[-1]), float(cloud_drift.max()))
