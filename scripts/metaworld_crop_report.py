"""Where a MetaWorld cloud's points land, for each observation preset: objects, gripper, arm, table, other.

  python scripts/metaworld_crop_report.py [--tasks button-press drawer-open pick-place door-open hammer]
      [--presets with-table default] [--json runs/metaworld_crop.json] [--pictures docs/images]

For each task and preset it runs the scripted expert on episode 0 of seed 0 (the first demo
`datagen/collect.py` makes) and, every 25th frame, labels each of the N sampled points by MuJoCo's
segmentation of the same camera (`cloud_bodies`): the task's objects, the gripper (hand, claws, pads),
the rest of the arm, the static background (table top, rim walls, pedestal, floor) and other (goal markers,
padding repeats). It prints the mean share per group (the table of docs/metaworld-crop.md) and draws the
frame t = 50 of each preset side by side per task.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np

from envs import make_env, suite_class
from envs.seeding import episode_seed
from stamp_ms.atomic_files import write_json_atomic
from stamp_ms.cli import DefaultsHelpFormatter
from stamp_ms.pointcloud.figures import plot_clouds

STATIC_BODIES = {"world", "tablelink", "RetainingWall", "controller_box", "pedestal_feet", "pedestal"}
GRIPPER_BODIES = {"right_hand", "hand", "rightclaw", "leftclaw", "rightpad", "leftpad"}
GROUPS = ("objects", "gripper", "arm", "table", "other")


def body_group(name: str) -> str:
    if name in STATIC_BODIES:
        return "table"
    if name in GRIPPER_BODIES:
        return "gripper"
    if name.startswith(("right_", "head")):
        return "arm"
    return "objects"


def shares(env, cloud: np.ndarray) -> dict[str, float]:
    names = [env.mj_model.body(b).name for b in range(env.mj_model.nbody)]
    groups = [body_group(names[b]) if b >= 0 else "other" for b in env.cloud_bodies(cloud)]
    return {g: groups.count(g) / len(groups) for g in GROUPS}


def task_report(task: str, preset: str, every: int = 25) -> tuple[dict, np.ndarray]:
    cfg = suite_class("metaworld").obs_presets(task)[preset]
    env = make_env("metaworld", task, cfg)
    frames: list[dict[str, float]] = []
    padded: list[int] = []
    picture = np.zeros((0, 3))
    try:
        obs = env.reset(episode_seed(0, 0))
        for t in range(suite_class("metaworld").default_max_steps(task)):
            if t % every == 0:
                frames.append(shares(env, obs["point_cloud"]))
                padded.append(int(obs["num_padded"]))
            if t == 50:
                picture = obs["point_cloud"]
            r = env.step(env.expert_action(obs))
            obs = r.obs
            if r.success and t >= 50:
                break
    finally:
        env.close()
    row = {"task": env.task, "preset": preset, "image": f"{cfg.width}x{cfg.height}", "num_points": cfg.num_points,
           "crop_low": list(cfg.crop_low), "crop_high": list(cfg.crop_high), "frames": len(frames),
           "mean_padded": float(np.mean(padded)),
           **{g: round(float(np.mean([f[g] for f in frames])), 3) for g in GROUPS}}
    return row, picture


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0], formatter_class=DefaultsHelpFormatter)
    p.add_argument("--tasks", nargs="+", default=["button-press", "drawer-open", "pick-place", "door-open", "hammer"])
    p.add_argument("--presets", nargs="+", default=["with-table", "default"])
    p.add_argument("--json", type=Path)
    p.add_argument("--pictures", type=Path, help="folder for one metaworld_crop_<task>.png per task")
    args = p.parse_args()
    rows = []
    print("| task | preset | image | objects | gripper | objects + gripper | arm | table, walls | other | padded points |")
    print("| --- | --- | --- | --- | --- | --- | --- | --- | --- | --- |")
    for task in args.tasks:
        clouds = []
        for preset in args.presets:
            row, cloud = task_report(task, preset)
            rows.append(row)
            clouds.append(cloud)
            pct = {g: f"{100 * row[g]:.0f}%" for g in GROUPS}
            print(f"| {row['task']} | {preset} | {row['image']} | {pct['objects']} | {pct['gripper']} | "
                  f"{100 * (row['objects'] + row['gripper']):.0f}% | {pct['arm']} | {pct['table']} | {pct['other']} | "
                  f"{row['mean_padded']:.0f} |", flush=True)
        if args.pictures:
            args.pictures.mkdir(parents=True, exist_ok=True)
            out = args.pictures / f"metaworld_crop_{task}.png"
            plot_clouds(clouds, [f"{task}: {preset} (t = 50)" for preset in args.presets], out)
            print(f"wrote {out}")
    if args.json:
        write_json_atomic(args.json, rows)
    return 0


if __name__ == "__main__":
    sys.exit(main())
