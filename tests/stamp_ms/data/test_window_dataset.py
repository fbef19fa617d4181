"""Windows and padding at episode edges, on a file whose values encode (episode, step)."""

import numpy as np
import pytest
import torch

from stamp_ms.data import WindowConfig, WindowDataset
from stamp_ms.data.hdf5_format import Episode, write_dataset


def encoded_episode(e: int, T: int) -> Episode:
    t = np.arange(T, dtype=np.float32)
    code = 100.0 * (e + 1) + t  # value = 100 (episode + 1) + step
    dones = np.zeros(T, np.uint8)
    dones[-1] = 1
    return Episode(
        actions=np.repeat(code[:, None], 2, axis=1),
        rewards=np.zeros(T, np.float32),
        dones=dones,
        obs={"point_cloud": np.broadcast_to(code[:, None, None], (T, 5, 3)).copy(), "agent_pos": code[:, None].copy()},
    )


@pytest.fixture()
def dataset_path(tmp_path):
    path = tmp_path / "w.h5"
    write_dataset(path, [encoded_episode(0, 12), encoded_episode(1, 6)], suite="metaworld", task="t",
                  env_args={}, config={}, extra={}, valid_fraction=0.0)
    return path


def test_every_step_is_a_window(dataset_path):
    ds = WindowDataset(dataset_path, WindowConfig(obs_horizon=8, past_actions=4, action_horizon=4))
    assert len(ds) == 18


def test_start_of_episode_padding(dataset_path):
    ds = WindowDataset(dataset_path, WindowConfig(obs_horizon=8, past_actions=4, action_horizon=4))
    w = ds[2]  # episode 0, step 2
    assert w["point_cloud"].shape == (8, 5, 3)
    # history before step 0 repeats frame 0, with time index 0
    assert w["agent_pos"][:, 0].tolist() == [100] * 6 + [101, 102]
    assert w["timesteps"].tolist() == [0, 0, 0, 0, 0, 0, 1, 2]
    # past actions a_{-2}, a_{-1} are zeros; a_0, a_1 real
    assert w["past_actions"][:, 0].tolist() == [0, 0, 100, 101]
    assert w["past_action_mask"].tolist() == [False, False, True, True]
    assert w["actions"][:, 0].tolist() == [102, 103, 104, 105]
    assert not w["action_pad"].any()


def test_end_of_episode_padding_and_episode_boundary(dataset_path):
    ds = WindowDataset(dataset_path, WindowConfig(obs_horizon=3, past_actions=2, action_horizon=4))
    last = ds[11]  # episode 0, step 11 (last)
    assert last["actions"][:, 0].tolist() == [111] * 4
    assert last["action_pad"].tolist() == [False, True, True, True]
    first_of_next = ds[12]  # episode 1, step 0: nothing leaks from episode 0
    assert first_of_next["agent_pos"][:, 0].tolist() == [200, 200, 200]
    assert first_of_next["past_actions"].abs().sum() == 0
    mid = ds[14]
    assert mid["timesteps"].tolist() == [0, 1, 2] and mid["past_actions"][:, 0].tolist() == [200, 201]


def test_dataloader_workers_open_their_own_handle(dataset_path):
    ds = WindowDataset(dataset_path, WindowConfig(obs_horizon=2, past_actions=1, action_horizon=2))
    ds[0]  # opens a handle in this process
    loader = torch.utils.data.DataLoader(ds, batch_size=6, num_workers=2)
    batches = list(loader)
    assert sum(len(b["actions"]) for b in batches) == len(ds)
    assert torch.cat([b["actions"][:, 0, 0] for b in batches]).tolist() == [ds[i]["actions"][0, 0].item() for i in range(len(ds))]


def test_missing_split_and_key_are_named(dataset_path):
    from stamp_ms.errors import DatasetError

    with pytest.raises(DatasetError, match="full_state"):
        WindowDataset(dataset_path, WindowConfig(obs_keys=("full_state",)))
    with pytest.raises(DatasetError, match="mask/nope"):
        WindowDataset(dataset_path, split="nope")


def test_baseline_windows_cover_the_previous_action(dataset_path):
    """DP3 / FlowPolicy: horizon 4 = a_{t-1} .. a_{t+2}; before the episode a_0 repeats, after it the last action
    (DP3's SequenceSampler pads every key by repeating the edge sample)."""
    ds = WindowDataset(dataset_path, WindowConfig(obs_horizon=2, past_actions=0, action_horizon=4, horizon_past=1))
    first, mid, last = ds[0], ds[5], ds[11]
    assert first["actions"][:, 0].tolist() == [100, 100, 101, 102]
    assert first["action_pad"].tolist() == [True, False, False, False]
    assert first["agent_pos"][:, 0].tolist() == [100, 100] and first["past_actions"].shape == (0, 2)
    assert mid["actions"][:, 0].tolist() == [104, 105, 106, 107] and not mid["action_pad"].any()
    assert last["actions"][:, 0].tolist() == [110, 111, 111, 111]
    assert last["action_pad"].tolist() == [False, False, True, True]


@pytest.mark.parametrize("horizon_past", [0, 1])
def test_stretches_hold_exactly_the_windows(dataset_path, horizon_past):
    from stamp_ms.data.stretch_batches import StretchDataset

    cfg = WindowConfig(obs_horizon=3, past_actions=2, action_horizon=4, horizon_past=horizon_past)
    windows, stretches = WindowDataset(dataset_path, cfg), StretchDataset(dataset_path, cfg, "train", stretch=5)
    covered = sorted((d, t0 + j) for d, t0, L in stretches.stretches for j in range(L))
    assert covered == sorted(windows.index), "an epoch of stretches must hold every window exactly once"
    assert stretches.num_windows == len(windows)
    for i, (d, t0, L) in enumerate(stretches.stretches):
        item = stretches[i]
        for j in range(L):
            w = windows[windows.index.index((d, t0 + j))]
            frames = item["frame_index"][j]
            assert torch.equal(item["frame_agent_pos"][frames], w["agent_pos"]), (d, t0 + j)
            assert torch.equal(item["frame_timesteps"][frames], w["timesteps"])
            for key in ("actions", "action_pad", "past_actions", "past_action_mask"):
                assert torch.equal(item[key][j], w[key]), (key, d, t0 + j)


def test_training_refuses_a_demo_in_both_masks(dataset_path):
    """The training read path (the trainer's WindowDataset of mask/train) refuses a hand-edited overlap by name."""
    from stamp_ms.errors import DatasetError
    from tests.stamp_ms.data.test_hdf5_format import set_masks

    set_masks(dataset_path, ["demo_0", "demo_1"], ["demo_1"])
    for split in ("train", "valid"):
        with pytest.raises(DatasetError, match="lists demo_1 in both mask/train and mask/valid"):
            WindowDataset(dataset_path, split=split)
    assert len(WindowDataset(dataset_path, split=None).demos) == 2  # every demo, no mask read: nothing to refuse
