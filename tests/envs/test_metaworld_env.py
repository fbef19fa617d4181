"""The MetaWorld adapter against the simulator's own geometry."""

import numpy as np
import pytest

from envs import make_env
from envs.metaworld_env import MetaWorldEnv
from stamp_ms.errors import StampError


@pytest.fixture(scope="module")
def pick_place():
    env = make_env("metaworld", "pick-place")
    env.reset(123)
    yield env
    env.close()


def _geoms_of_body(model, body_name):
    bid = model.body(body_name).id
    return {g for g in range(model.ngeom) if model.geom_bodyid[g] == bid}


def test_table_top_points_land_at_z0(pick_place):
    env = pick_place
    pts, geom = env.world_points()
    m = env.mj_model
    table_geoms = _geoms_of_body(m, "tablelink")
    # the table top is the box whose top face is z = 0
    top = [g for g in table_geoms if abs(env.mj_data.geom_xpos[g][2] + m.geom_size[g][2]) < 1e-6]
    assert top, "no table-top geom found"
    g = top[0]
    p = pts[geom == g]
    assert len(p) > 500
    centre, half = env.mj_data.geom_xpos[g], m.geom_size[g]
    inside_xy = np.all(np.abs(p[:, :2] - centre[:2]) < half[:2] - 0.01, axis=1)
    assert inside_xy.sum() > 500
    assert np.abs(p[inside_xy, 2]).max() < 0.003, "table-top points are not at z = 0"
    # The rest are the box's visible side faces: every point lies on the box surface.
    rel = np.abs(p - centre) - half  # <= 0 inside; one coordinate ~0 on a face
    assert np.all(rel.max(axis=1) < 0.003) and np.all(rel.max(axis=1) > -0.003)


def test_object_points_lie_on_the_object(pick_place):
    env = pick_place
    pts, geom = env.world_points()
    m, d = env.mj_model, env.mj_data
    obj_geoms = sorted(_geoms_of_body(m, "obj"))
    on_obj = np.isin(geom, obj_geoms)
    assert on_obj.sum() >= 5  # the puck is about 8 pixels of a 128x128 image
    size = max(m.geom_rbound[g] for g in obj_geoms)  # radius of the object's bounding sphere
    dist = np.linalg.norm(pts[on_obj] - d.body("obj").xpos, axis=1)
    assert dist.max() < size + 0.002


def test_observation_contract(pick_place):
    env = pick_place
    obs = env.reset(5)
    cfg = env.obs_config
    assert obs["point_cloud"].shape == (cfg.num_points, 3) and obs["point_cloud"].dtype == np.float32
    lo, hi = np.array(cfg.crop_low), np.array(cfg.crop_high)
    assert np.all(obs["point_cloud"] >= lo - 1e-6) and np.all(obs["point_cloud"] <= hi + 1e-6)
    assert obs["agent_pos"].shape == (9,) and obs["full_state"].shape == (39,)
    # agent_pos is proprioception: the hand position, not the object's
    assert np.allclose(obs["agent_pos"][:3], obs["full_state"][:3], atol=1e-6)
    assert int(obs["num_padded"]) == 0


def test_seed_determines_variation(pick_place):
    env = pick_place
    a = env.reset(7)["full_state"]
    b = env.reset(8)["full_state"]
    c = env.reset(7)["full_state"]
    assert np.array_equal(a, c) and not np.array_equal(a, b)


@pytest.mark.slow
def test_all_50_tasks_give_clouds():
    names = MetaWorldEnv.task_names()
    assert len(names) == 50
    for name in names:
        with make_env("metaworld", name) as env:
            obs = env.reset(0)
            assert obs["point_cloud"].shape == (1024, 3), name
            assert np.isfinite(obs["point_cloud"]).all(), name
            a = env.expert_action(obs)
            assert a.shape == (4,) and np.all(np.abs(a) <= 1.0), name
            env.step(a)


def test_unknown_task_lists_valid_names():
    with pytest.raises(StampError, match="assembly-v3"):
        make_env("metaworld", "no-such-task")
    assert MetaWorldEnv.canonical_task("assembly") == "assembly-v3"


def test_unknown_camera_is_a_clear_error():
    from dataclasses import replace

    cfg = replace(MetaWorldEnv.default_obs_config(), camera="nope")
    with pytest.raises(StampError, match="corner2"):
        make_env("metaworld", "reach", cfg)


@pytest.mark.parametrize("task, objects", [("button-press", "buttonbox"), ("hand-insert", "obj")])
def test_default_crop_drops_the_table_and_keeps_the_objects(task, objects):
    """The default box keeps no point of the table top or its rim walls (z = 0, or 0.05 on the raised table
    of hand-insert) but keeps the objects standing on it; `with-table` is the previous box, table included."""
    presets = MetaWorldEnv.obs_presets(task)
    for name, table_share in (("default", 0.0), ("with-table", 0.5)):
        with make_env("metaworld", task, presets[name]) as env:
            obs = env.reset(3)
            bodies = env.cloud_bodies(obs["point_cloud"])
            assert np.all(bodies >= -1), "every sampled point is a pixel of this state"
            on = np.array([env.mj_model.body(b).name if b >= 0 else "no geom" for b in bodies])
            table = np.isin(on, ["tablelink", "RetainingWall"]).mean()
            assert (table == 0.0) if name == "default" else (table > table_share), (name, table)
            assert np.any(on == objects), name
            assert int(obs["num_padded"]) == 0, name
    assert presets["with-table"].crop_low == (-0.65, 0.25, -0.02) and presets["with-table"].width == 128
