"""The Adroit adapter against the simulator's own geometry, its observation contract and exact restarts."""

import numpy as np
import pytest

from envs import make_env
from envs.adroit_env import AdroitEnv
from stamp_ms.errors import StampError
from tests.conftest import adroit_experts_or_skip


@pytest.fixture(scope="module")
def hammer():
    env = make_env("adroit", "hammer")
    env.reset(7)
    yield env
    env.close()


def _nearest(cloud: np.ndarray, p: np.ndarray) -> float:
    return float(np.linalg.norm(cloud - p, axis=1).min())


def test_hammer_head_and_nail_are_in_the_cloud(hammer):
    obs = hammer.reset(7)
    d = hammer.mj_data
    assert _nearest(obs["point_cloud"], d.site("tool").xpos) < 0.03  # the hammer head
    assert _nearest(obs["point_cloud"], d.site("S_target").xpos) < 0.03  # the nail


def test_back_projected_pixels_lie_on_their_geoms(hammer):
    pts, geom = hammer.world_points()
    m, d = hammer.mj_model, hammer.mj_data
    for body in ("Object", "palm"):
        gs = [g for g in range(m.ngeom) if m.geom_bodyid[g] == m.body(body).id]
        for g in gs:
            p = pts[geom == g]
            if len(p):
                assert np.linalg.norm(p - d.geom_xpos[g], axis=1).max() < m.geom_rbound[g] + 0.003, (body, g)
    table = [g for g in range(m.ngeom) if m.geom_bodyid[g] == m.body("table").id]
    top = pts[np.isin(geom, table) & (np.abs(pts[:, 0]) < 0.4) & (np.abs(pts[:, 1]) < 0.4)]
    assert len(top) > 1000 and np.abs(top[:, 2]).max() < 0.003  # the table top is z = 0 ...
    assert hammer.reset(7)["point_cloud"][:, 2].min() >= 0.01  # ... and the crop drops it


def test_observation_contract():
    for task, (act, full) in {"door": (28, 39), "pen": (24, 45), "relocate": (30, 39)}.items():
        with make_env("adroit", task) as env:
            obs = env.reset(3)
            assert env.action_dim == act and obs["full_state"].shape == (full,), task
            assert obs["agent_pos"].shape == (24,) and obs["agent_pos"].dtype == np.float32  # the hand's 24 joints
            assert obs["point_cloud"].shape == (1024, 3) and obs["point_cloud"].dtype == np.float32
            lo, hi = np.array(env.obs_config.crop_low), np.array(env.obs_config.crop_high)
            assert np.all(obs["point_cloud"] >= lo - 1e-6) and np.all(obs["point_cloud"] <= hi + 1e-6)
            assert int(obs["num_padded"]) == 0
    with make_env("adroit", "door") as env:
        env.reset(0)
        assert _nearest(env.reset(0)["point_cloud"], env.mj_data.site("S_handle").xpos) < 0.03  # the door handle


def test_a_recorded_episode_restarts_exactly(hammer):
    env = hammer
    env.reset(11)
    record, s0 = env.episode_record(), env.get_sim_state()
    rng = np.random.default_rng(0)
    actions = rng.uniform(-1, 1, (15, env.action_dim)).astype(np.float32)
    states, clouds = [], []
    for a in actions:
        states.append(env.get_sim_state())
        clouds.append(env.step(a).obs["point_cloud"])
    env.reset(12)
    env.reset_to(record, s0)
    for t, a in enumerate(actions):
        assert np.array_equal(env.get_sim_state(), states[t]), t
        assert np.array_equal(env.step(a).obs["point_cloud"], clouds[t]), t


@pytest.mark.parametrize("task", ["hammer", "relocate"])
def test_a_forced_restart_sets_the_variation_too(task):
    """When the seed does not reproduce the state, reset_to forces the recorded variation through set_env_state
    (which asserts on the extra keys of hammer's and relocate's get_env_state) and then the state."""
    with make_env("adroit", task) as env:
        env.reset(5)
        record, s0 = env.episode_record(), env.get_sim_state()
        variation = {k: np.array(v) for k, v in record["variation"].items()}
        obs = env.reset_to({**record, "episode_seed": 6}, s0)  # seed 6 draws another variation
        # mj_forward after the forced state perturbs the solver's warm start at the 1e-12 level (as for MetaWorld)
        assert np.abs(env.get_sim_state() - s0).max() < 1e-9
        assert np.array_equal(env.mj_data.qpos, s0[1:1 + env.mj_model.nq])
        state = env._sim.get_env_state()
        for k, v in variation.items():
            assert np.allclose(state[k], v), k
        assert obs["full_state"].shape == env.reset(5)["full_state"].shape


def test_env_options_are_checked_and_completed(monkeypatch, tmp_path):
    monkeypatch.setenv("STAMP_ADROIT_EXPERTS", str(tmp_path))
    assert AdroitEnv.check_env_options({}) == {"expert_weights": str(tmp_path.resolve()), "expert_noise": 0.0}
    with pytest.raises(StampError, match="unknown adroit env options"):
        AdroitEnv.check_env_options({"control_mode": "x"})
    with pytest.raises(StampError, match="expert-noise"):
        AdroitEnv.check_env_options({"expert_noise": -1})
    assert AdroitEnv.default_max_steps("hammer") == 300 and AdroitEnv.canonical_task("pen") == "pen"


def test_the_noisy_expert_is_seeded_by_the_episode():
    adroit_experts_or_skip()

    def first_actions(noise: float, seed: int) -> np.ndarray:
        with make_env("adroit", "door", env_options={"expert_noise": noise}) as env:
            obs = env.reset(seed)
            return np.stack([env.expert_action(obs) for _ in range(3)])

    noisy = first_actions(0.5, 1)
    assert np.array_equal(noisy, first_actions(0.5, 1)) and not np.array_equal(noisy, first_actions(0.5, 2))
    mean = first_actions(0.0, 1)
    assert not np.array_equal(noisy, mean) and np.array_equal(mean[0], mean[1])
