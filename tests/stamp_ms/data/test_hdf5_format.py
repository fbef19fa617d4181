import json

import h5py
import numpy as np
import pytest

from stamp_ms.data.hdf5_format import (
    Episode,
    content_fingerprint,
    data_attrs,
    demo_at,
    demo_attrs,
    demo_group,
    demo_keys,
    obs_keys,
    open_dataset,
    open_demo_file,
    read_array,
    read_episode,
    read_info,
    read_masks,
    split_masks,
    write_dataset,
    write_demo_copy,
    write_demo_file,
)
from stamp_ms.data.parts_folder import PartsFolder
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


def test_part_files_assemble_into_a_file_with_a_given_split(tmp_path):
    """A collection's and a recloud's path: one-demo part files, a copy of one with new clouds (the stored rgb
    dropped), and a file assembled from the parts with the split it is given."""
    eps = [make_episode(12, seed=i) for i in range(3)]
    eps[1].obs["point_rgb"] = np.zeros((12, 16, 3), np.float32)
    parts = [tmp_path / f"part_{i}.h5" for i in range(3)]
    for ep, part in zip(eps, parts):
        write_demo_file(part, ep)
    new_cloud = np.ones((12, 8, 3), np.float32)
    copy = tmp_path / "copy.h5"
    with open_demo_file(parts[1]) as g:
        write_demo_copy(copy, g, {"point_cloud": new_cloud}, {"camera": {"fovy_deg": 30.0}}, drop=["point_rgb"])
    with open_demo_file(copy) as g:
        assert sorted(obs_keys(g)) == ["agent_pos", "point_cloud"]
        assert np.array_equal(read_array(g, "obs/point_cloud"), new_cloud)
        assert np.array_equal(read_array(g, "obs/agent_pos"), eps[1].obs["agent_pos"])  # copied as stored
        assert np.array_equal(read_array(g, "states"), eps[1].states)
        assert demo_attrs(g)["camera"] == {"fovy_deg": 30.0} and demo_attrs(g)["episode_record"] == {"rand_vec": [0.1, 0.2]}
    out = tmp_path / "d.h5"
    assert write(out, [parts[0], copy, parts[2]], masks={"train": ["demo_0", "demo_2"], "valid": ["demo_1"]}) == 3
    with open_dataset(out) as f:
        assert read_masks(f) == {"train": ["demo_0", "demo_2"], "valid": ["demo_1"]}
        assert data_attrs(f)["config"] == {"a": 1} and data_attrs(f)["total"] == 36
        name, g = demo_at(f, 1)
        assert name == "demo_1" and np.array_equal(read_array(g, "obs/point_cloud"), new_cloud)
        with pytest.raises(DatasetError, match="there is no demo 3"):
            demo_at(f, 3)
        with pytest.raises(DatasetError, match="has no demo demo_7; it has demo_0, demo_1, demo_2"):
            demo_group(f, "demo_7")
    with pytest.raises(DatasetError, match=r"the split names demos \['demo_5'\]"):
        write(tmp_path / "bad.h5", parts, masks={"train": ["demo_0"], "valid": ["demo_5"]})
    assert not (tmp_path / "bad.h5").exists()


def test_a_parts_folder_refuses_parts_of_other_settings(tmp_path):
    folder = PartsFolder(tmp_path / "out.h5.parts", "collection")
    folder.open({"seed": 0})
    folder.open({"seed": 1})  # nothing finished yet: the new settings replace the old
    write_demo_file(folder.path("attempt_000000.h5"), make_episode(5))
    (folder.root / ".tmp-half-written").write_text("")
    with pytest.raises(DatasetError, match="holds a resumable collection made with other settings"):
        folder.open({"seed": 2})
    folder.open({"seed": 1})
    assert [p.name for p in folder.parts()] == ["attempt_000000.h5"]  # the killed write's leftover is gone
    folder.remove()
    assert not folder.exists()


def set_masks(path, train: list[str], valid: list[str]) -> None:
    """Rewrite a file's split as a user does by hand, with h5py (the errors that name a damaged demo say to)."""
    with h5py.File(path, "r+") as f:
        for name, names in (("train", train), ("valid", valid)):
            del f[f"mask/{name}"]
            f[f"mask/{name}"] = np.array(names, dtype="S")


@pytest.mark.parametrize("train, valid, says", [
    (["demo_0", "demo_1", "demo_2"], ["demo_0"], "lists demo_0 in both mask/train and mask/valid: a held-out demo that also trains"),
    (["demo_1", "demo_7"], ["demo_0"], "mask/train names demo_7, which the file holds no demo for (its demos: demo_0, demo_1, demo_2)"),
    (["demo_0"], ["demo_1", "notes"], "mask/valid names notes, which the file holds no demo for"),
    (["demo_0", "demo_2", "demo_0"], ["demo_1"], "mask/train lists demo_0 more than once, so its count of 3 demos is not the 2"),
])
def test_hand_edited_masks_with_a_slip_are_refused_by_name(tmp_path, train, valid, says):
    """P12 (fifth probe): an overlap measured the held-out error on a trained demo, and an unknown name was skipped; a
    name listed twice made the mask's count wrong."""
    path = tmp_path / "d.h5"
    write(path, [make_episode(5, seed=i) for i in range(3)])
    set_masks(path, ["demo_2", "demo_0"], ["demo_1"])  # any order, any share: accepted
    with open_dataset(path) as f:
        assert read_masks(f) == {"train": ["demo_2", "demo_0"], "valid": ["demo_1"]}
    set_masks(path, train, valid)
    with pytest.raises(DatasetError) as e, open_dataset(path) as f:
        read_masks(f)
    assert says in str(e.value) and str(path) in str(e.value) and "in one mask only" in str(e.value)
