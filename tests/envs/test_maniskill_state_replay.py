"""The batched ManiSkill replay of stored states with one scene on physx_cpu: the adapter's observations, all of them."""

import dataclasses

import numpy as np
import pytest

from envs.env_spec import EnvSpec
from envs.maniskill_state_replay import ManiSkillStateReplay
from envs.state_replay import AdapterStateReplay, StoredDemo
from stamp_ms.data.hdf5_format import demo_attrs, demo_group, demo_keys, open_dataset, read_array

pytestmark = pytest.mark.slow  # collects a ManiSkill dataset: `make test-fast` leaves it out


def test_one_scene_on_the_cpu_observes_stored_states_as_the_adapter_does(maniskill_dataset):
    data, _ = maniskill_dataset
    with open_dataset(data) as f:
        demos = [StoredDemo(demo_attrs(g)["episode_record"], read_array(g, "states")[::10])  # every 10th state: shorter
                 for g in (demo_group(f, k) for k in demo_keys(f))]
        stored_agent_pos = read_array(demo_group(f, demo_keys(f)[0]), "obs/agent_pos")[::10]
    spec = EnvSpec.from_file(data)
    # colours, the cloud camera's image and outlier removal too: every observation option the replay must honour
    spec = dataclasses.replace(spec, obs=dataclasses.replace(spec.obs, num_points=256, rgb=True, images=("workspace",),
                                                             remove_outliers=True))
    with AdapterStateReplay(spec) as adapter:
        expected = list(adapter.observe(demos))
        pose = adapter.camera_pose()
    with ManiSkillStateReplay(spec, 1, "cpu") as replay:
        assert replay.description == "ManiSkill physx_cpu, 1 scene at a time"
        got = list(replay.observe(demos))
        assert replay.camera_pose() == pose
    assert len(got) == len(demos)
    for g, e, demo in zip(got, expected, demos):
        assert sorted(g) == sorted(e) == ["agent_pos", "full_state", "images/workspace", "num_padded", "point_cloud", "point_rgb"]
        for k in e:
            assert g[k].dtype == e[k].dtype and g[k].shape == e[k].shape == (len(demo.states), *e[k].shape[1:]), k
            np.testing.assert_array_equal(g[k], e[k], err_msg=k)
    np.testing.assert_allclose(got[0]["agent_pos"], stored_agent_pos, atol=1e-5)  # and the file's own
