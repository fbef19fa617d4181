"""Per ManiSkill task with an expert: expert success, points on the objects and the robot, and a picture.

  python scripts/maniskill_report.py [--tasks PickCube-v1 StackCube-v1] [--episodes 5] [--control-mode pd_joint_pos]
      [--json runs/maniskill_report.json] [--picture docs/images/maniskill_clouds.png]

For each task it runs the motion planner on episodes 0..K-1 of seed 0 (the seeds `datagen/collect.py`
uses), counts how many succeed, and averages over all their frames how many of the N sampled points
land on the task's objects and on the robot (by ManiSkill's segmentation). It also counts, at reset,
the raw camera pixels on the objects with ManiSkill's default `base_camera` and with ours. The
table it prints is the one in docs/maniskill.md.
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import numpy as np

from envs import ObsConfig, make_env, suite_class
from envs.base import ExpertFailed
from envs.seeding import episode_seed
from stamp_ms.atomic_files import write_json_atomic


def raw_object_pixels(task: str, camera: str) -> int:
    """Valid camera pixels on the task's objects at the reset of episode 0, before any sampling."""
    cls = suite_class("maniskill")
    env = make_env("maniskill", task, ObsConfig(**{**cls.default_obs_config(task).__dict__, "camera": camera}))
    try:
        env.reset(episode_seed(0, 0))
        pc = env.last_raw_obs["pointcloud"]
        seg = pc["segmentation"][0, :, 0].numpy()
        valid = pc["xyzw"][0, :, 3].numpy() > 0
        return int((np.isin(seg, env.segments["objects"]) & valid).sum())
    finally:
        env.close()


def task_report(task: str, episodes: int, control_mode: str) -> tuple[dict, np.ndarray, np.ndarray]:
    env = make_env("maniskill", task, env_options={"control_mode": control_mode})
    groups: list[dict[str, int]] = []
    successes, steps, seconds = 0, 0, 0.0
    picture = (np.zeros((0, 3)), np.zeros((0, 3)))
    try:
        for j in range(episodes):
            ok = []

            def on_step(obs, state, action, result) -> None:
                groups.append(env.point_groups())
                ok.append(result.success)

            t0 = time.perf_counter()
            try:
                env.run_expert(episode_seed(0, j), suite_class("maniskill").default_max_steps(task), on_step)
                successes += any(ok)
            except ExpertFailed:
                pass
            seconds += time.perf_counter() - t0
            steps += len(ok)
            if j == 0 and ok:  # the picture: episode 0's first frame, robot grey and objects red
                env.reset(episode_seed(0, 0))
                pts, seg = env.observe_current()["point_cloud"], env.last_point_segments
                col = np.where(np.isin(seg, env.segments["objects"])[:, None], [220, 40, 40], [150, 150, 150])
                picture = (pts, col.astype(np.uint8))
    finally:
        env.close()
    mean = {k: float(np.mean([g[k] for g in groups])) if groups else 0.0 for k in ("objects", "robot")}
    return ({"task": task, "control_mode": control_mode, "success": successes, "tried": episodes,
             "points_on_objects": mean["objects"], "points_on_robot": mean["robot"],
             "env_steps_per_s": steps / seconds if seconds else 0.0}, *picture)


def main() -> int:
    cls = suite_class("maniskill")
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--tasks", nargs="+", default=cls.expert_tasks())
    p.add_argument("--episodes", type=int, default=5)
    p.add_argument("--control-mode", default="pd_joint_pos")
    p.add_argument("--json", type=Path)
    p.add_argument("--picture", type=Path)
    args = p.parse_args()
    rows, clouds, colours = [], [], []
    print(f"{'task':<22}{'success':>9}{'obj pts':>9}{'robot pts':>10}{'obj px default':>16}{'obj px ours':>13}{'steps/s':>9}")
    for task in args.tasks:
        row, pts, col = task_report(task, args.episodes, args.control_mode)
        row["object_pixels_base_camera"] = raw_object_pixels(task, "base_camera")
        row["object_pixels_workspace"] = raw_object_pixels(task, "workspace")
        rows.append(row)
        if len(pts):
            clouds.append((pts, task))
            colours.append(col)
        print(f"{task:<22}{row['success']:>5}/{row['tried']:<3}{row['points_on_objects']:>9.0f}{row['points_on_robot']:>10.0f}"
              f"{row['object_pixels_base_camera']:>16}{row['object_pixels_workspace']:>13}{row['env_steps_per_s']:>9.1f}", flush=True)
    if args.json:
        write_json_atomic(args.json, rows)
    if args.picture and clouds:  # the first four tasks with a cloud, one panel each
        from stamp_ms.pointcloud.figures import plot_clouds

        plot_clouds([c for c, _ in clouds[:4]], [t for _, t in clouds[:4]], args.picture, colors=colours[:4],
                    suptitle="ManiSkill clouds at reset (objects red, robot grey), 1024 points")
    return 0


if __name__ == "__main__":
    sys.exit(main())
