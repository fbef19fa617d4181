"""Replay a stored demo's actions from its stored initial state and measure how far the states and clouds drift.

MuJoCo is deterministic on one machine, so a faithful file replays with zero
drift and succeeds again; drift or a lost success means the file does not
describe the episode that produced it (other package versions, other settings).
ManiSkill's CPU physics is not deterministic across contacts when an episode is
started from a stored state (solver history is not in the state; ManiSkill's own
docs replay such demos by env states), so `by_states` sets each stored state and
renders it instead: that checks that the clouds are the states' clouds.

Clouds are compared as point sets (the largest distance from a point of one to
the nearest point of the other, in metres): one pixel that renders otherwise
reorders the whole FPS sample, so comparing the arrays row by row would report
centimetres for clouds that agree to millimetres.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from datagen.collection import CollectConfig
from stamp_ms.data.hdf5_format import data_attrs, demo_at, demo_attrs, has_states, open_dataset, read_array
from stamp_ms.errors import DatasetError


@dataclass
class ReplayReport:
    demo: str
    steps: int
    success_stored: bool
    success_replayed: bool  # by_states: the stored flag (nothing was stepped)
    max_state_drift: float  # max |state_replayed - state_stored| over all steps and state entries (0 by_states)
    final_state_drift: float
    max_cloud_drift: float  # the largest set distance between a replayed cloud and the stored one (m)
    identical_clouds: int  # frames whose replayed cloud equals the stored one exactly
    by_states: bool = False  # the stored states were rendered again; nothing was stepped

    def ok(self) -> bool:
        """Within the tolerances: success and states as stored (action replay), clouds within CLOUD_TOLERANCE_M."""
        same_run = self.by_states or (self.success_replayed == self.success_stored and self.max_state_drift < 1e-6)
        return same_run and self.max_cloud_drift <= CLOUD_TOLERANCE_M


CLOUD_TOLERANCE_M = 0.01  # a pixel at an edge may flip when links are placed by kinematics (ManiSkill PullCube: 4.6 mm seen)


def _farthest_nearest(a: np.ndarray, b: np.ndarray, rows: int = 512) -> float:
    """max over the points of `a` of the distance to the nearest point of `b`, in blocks of `rows` (memory stays
    rows x M)."""
    b = b.astype(np.float64)
    return max(float(np.sqrt(((a[i:i + rows, None].astype(np.float64) - b[None]) ** 2).sum(-1)).min(axis=1).max())
               for i in range(0, len(a), rows))


def cloud_distance(a: np.ndarray, b: np.ndarray) -> float:
    """Symmetric Hausdorff distance of two clouds (N, 3) and (M, 3), in their units."""
    return max(_farthest_nearest(a, b), _farthest_nearest(b, a))


def replay_demo(path: str, demo: int, by_states: bool = False) -> ReplayReport:
    with open_dataset(path) as f:
        name, g = demo_at(f, demo)
        if not has_states(g):
            raise DatasetError(f"{name} has no stored simulator states (a converted dataset?); it cannot be replayed")
        cfg = CollectConfig.from_dict(data_attrs(f)["config"])
        attrs = demo_attrs(g)
        record = attrs["episode_record"]
        actions, states = read_array(g, "actions"), read_array(g, "states")
        clouds = read_array(g, "obs/point_cloud")
        success_stored = bool(attrs["success"])
    env = cfg.make()
    try:
        obs = env.reset_to(record, states[0])
        drift = np.zeros(len(actions))
        cloud_drift = np.zeros(len(actions))
        identical = 0
        success = False
        for t, action in enumerate(actions):
            if by_states:
                obs = env.observe_state(states[t])
            drift[t] = np.abs(env.get_sim_state() - states[t]).max()
            same = np.array_equal(obs["point_cloud"], clouds[t])
            identical += same
            cloud_drift[t] = 0.0 if same else cloud_distance(obs["point_cloud"], clouds[t])
            if not by_states:
                result = env.step(action)
                success |= result.success
                obs = result.obs
    finally:
        env.close()
    return ReplayReport(name, len(actions), success_stored, success_stored if by_states else success, float(drift.max()),
                        float(drift[-1]), float(cloud_drift.max()), identical, by_states)
