import json

import h5py
import numpy as np
import pytest

from stamp_ms.data.hdf5_format import (
    Episode,
    content_fingerprint,
    demo_keys,
    open_dataset,
    read_episode,
    read_info,
    split_masks,
    write_dataset,
)
from stamp_ms.errors import DatasetError


def make_episode(T: int, n_points: int = 16, seed: int = 0) -> Episode:
    rng = np.random.default_rng(seed)
    dones = np.zeros(T, np.uint8)
    dones[-1] = 1
    return Episode(
        actions=rng.uniform(-1, 1, (T, 4)).astype(np.float32),
        rewards=rng.uniform(0, 1, T).astype(np.float32),
        dones=dones,
        states=rng.normal(size=(T, 7)),
        obs={
            "point_cloud": rng.normal(size=(T, n_points, 3)).astype(np.float32),
            "agent_pos": rng.normal(size=(T, 9)).astype(np.float32),
        },
        attrs={"seed": seed, "success": True, "episode_record": {"rand_vec": [0.1, 0.2]}},
    )


def write(path, eps, **kw):
    return write_dataset(path, eps, suite="metaworld", task="reach-v3", env_args={"env_name": "reach-v3"},
                         config={"a": 1}, extra={"camera": {"fovy_deg": 45.0}, "num_points": 16}, **kw)


def test_round_trip(tmp_path):
    eps = [make_episode(30, seed=i) for i in range(3)]
    path = tmp_path / "d.h5"
    assert write(path, eps) == 3
    info = read_info(path)
    assert (info.suite, info.task, info.num_demos, info.total) == ("metaworld", "reach-v3", 3, 90)
    assert info.extra["camera"] == {"fovy_deg": 45.0}
    with open_dataset(path) as f:
        assert demo_keys(f) == ["demo_0", "demo_1", "demo_2"]
        for i, k in enumerate(demo_keys(f)):
            back = read_episode(f[f"data/{k}"])
            assert np.array_equal(back.actions, eps[i].actions)
            assert np.array_equal(back.states, eps[i].states)
            assert np.array_equal(back.obs["point_cloud"], eps[i].obs["point_cloud"])
            assert back.attrs["num_samples"] == 30 and back.attrs["episode_record"] == {"rand_vec": [0.1, 0.2]}
        # robomimic's keys, readable with plain h5py
        assert json.loads(f["data"].attrs["env_args"])["env_name"] == "reach-v3"
        assert f["data/demo_0/obs/point_cloud"].compression == "gzip"
        assert f["data/demo_0/obs/point_cloud"].chunks[1:] == (16, 3)


def test_copying_groups_keeps_bytes(tmp_path):
    a = tmp_path / "a.h5"
    write(a, [make_episode(10, seed=i) for i in range(2)])
    b = tmp_path / "b.h5"
    with h5py.File(a, "r") as f:
        write(b, [f["data/demo_1"], make_episode(5, seed=9)])
    with h5py.File(a, "r") as fa, h5py.File(b, "r") as fb:
        assert np.array_equal(fa["data/demo_1/obs/agent_pos"][()], fb["data/demo_0/obs/agent_pos"][()])
        assert fb["data"].attrs["total"] == 15


def test_write_is_atomic(tmp_path):
    path = tmp_path / "d.h5"

    def boom():
        yield make_episode(10)
        raise RuntimeError("killed")

    with pytest.raises(RuntimeError):
        write(path, boom())
    assert not path.exists()
    assert list(tmp_path.iterdir()) == []  # no temporary file left behind


def test_masks_split_deterministically():
    names = [f"demo_{i}" for i in range(10)]
    tr, va = split_masks(names, 0.2, seed=0)
    assert len(va) == 2 and sorted(tr + va, key=names.index) == names
    assert split_masks(names, 0.2, seed=0) == (tr, va)
    assert split_masks(["demo_0"], 0.5, 0) == (["demo_0"], [])


def test_mismatched_lengths_are_refused():
    ep = make_episode(10)
    with pytest.raises(DatasetError, match="disagree"):
        Episode(actions=ep.actions, rewards=ep.rewards[:5], dones=ep.dones, obs=ep.obs)


def test_corrupt_and_foreign_files_are_named(tmp_path):
    with pytest.raises(DatasetError, match="does not exist"):
        open_dataset(tmp_path / "missing.h5")
    bad = tmp_path / "bad.h5"
    write(bad, [make_episode(40)])
    data = bad.read_bytes()
    bad.write_bytes(data[: len(data) // 3])  # truncated, as by a full disk
    with pytest.raises(DatasetError, match="corrupt"):
        with open_dataset(bad) as f:
            f["data/demo_0/obs/point_cloud"][()]
    other = tmp_path / "other.h5"
    with h5py.File(other, "w") as f:
        f["x"] = 1
    with pytest.raises(DatasetError, match="not a stamp-ms dataset"):
        open_dataset(other)


def test_the_fingerprint_names_the_content_not_the_file(tmp_path):
    """A study keeps a collection's fingerprint instead of its file (#27): the same demos written again (another time,
    another command) have the same fingerprint; one changed number, attribute, setting or split does not."""
    eps = lambda: [make_episode(12, seed=i) for i in range(3)]
    write(tmp_path / "a.h5", eps())
    write_dataset(tmp_path / "b.h5", eps(), suite="metaworld", task="reach-v3", env_args={"env_name": "reach-v3"},
                  config={"a": 1}, extra={"camera": {"fovy_deg": 45.0}, "num_points": 16, "command": "another"})
    assert content_fingerprint(tmp_path / "a.h5") == content_fingerprint(tmp_path / "b.h5")
    changed = eps()
    changed[1].actions[3, 0] += 1e-6
    write(tmp_path / "c.h5", changed)
    other_attr = eps()
    other_attr[2].attrs["success"] = False
    write(tmp_path / "d.h5", other_attr)
    write(tmp_path / "e.h5", eps(), valid_fraction=0.34)
    write_dataset(tmp_path / "f.h5", eps(), suite="metaworld", task="reach-v3", env_args={"env_name": "reach-v3"},
                  config={"a": 2}, extra={"camera": {"fovy_deg": 45.0}, "num_points": 16})
    prints = {content_fingerprint(tmp_path / f"{n}.h5") for n in "acdef"}
    assert len(prints) == 5
