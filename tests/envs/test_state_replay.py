"""envs/state_replay.py: stored demos observed in waves of E scenes, and which replay a suite gets."""

import numpy as np
import pytest

from envs.env_spec import EnvSpec
from envs.state_replay import StoredDemo, make_state_replay, states_at, waves
from stamp_ms.errors import StampError


def _demo(length: int, start: float) -> StoredDemo:
    return StoredDemo({"episode_seed": int(start)}, start + np.arange(length, dtype=np.float64)[:, None] * np.ones((1, 2)))


def test_waves_keep_the_order_and_ended_or_missing_scenes_hold_a_valid_state():
    demos = [_demo(3, 0), _demo(1, 100), _demo(2, 200), _demo(4, 300), _demo(2, 400)]
    got = list(waves(demos, 3))
    assert [[d.record["episode_seed"] for d in w] for w in got] == [[0, 100, 200], [300, 400]]
    # step 2 of the first wave: demo 100 has ended (holds its last state), the others are at their step 2 or last
    np.testing.assert_array_equal(states_at(got[0], 2, 3)[:, 0], [2, 100, 201])
    # the second wave has 2 demos for 3 scenes: the third scene repeats the wave's last demo
    np.testing.assert_array_equal(states_at(got[1], 3, 3)[:, 0], [303, 401, 401])
    assert [len(w) for w in waves(demos, 1)] == [1] * 5


def test_a_suite_without_a_batched_replay_refuses_more_than_one_scene_or_a_gpu():
    spec = EnvSpec.suite_default("metaworld", "reach")
    for num_envs, device in ((2, "cpu"), (1, "cuda")):
        with pytest.raises(StampError, match="this suite replays stored states one demo at a time on the CPU"):
            make_state_replay(spec, num_envs, device)


@pytest.mark.slow  # builds ManiSkill's classes
def test_maniskill_on_the_cpu_refuses_more_than_one_scene_before_building_anything():
    spec = EnvSpec.suite_default("maniskill", "PickCube-v1")
    with pytest.raises(StampError, match="--replay-envs 2 needs ManiSkill's GPU simulation"):
        make_state_replay(spec, 2, "cpu")
