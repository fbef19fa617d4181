"""Per Adroit task: DAPG expert success, points on the hand and on the object, collection speed, and a picture.

  python scripts/adroit_report.py [--tasks door hammer pen relocate] [--episodes 3]
      [--json runs/adroit_report.json] [--picture docs/images/adroit_clouds.png]

For each task it runs the expert (mean action) on episodes 0..K-1 of seed 0 (the seeds `datagen/collect.py`
uses) for the task's default length, counts the successes, and averages over every 50th frame how many of the N
sampled points land on the hand (forearm to fingertips), on the task's objects and elsewhere (goal markers), by MuJoCo's
segmentation of the same camera. Speed: env steps/s of the whole expert loop (simulation, depth render,
crop and farthest-point sampling), and the floor of simulation alone for the same steps. The table it
prints is the one in docs/adroit.md.
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import numpy as np

from envs import make_env, suite_class
from envs.seeding import episode_seed
from stamp_ms.atomic_files import write_json_atomic
from stamp_ms.pointcloud.figures import plot_clouds

HAND_BODIES = ("forearm", "wrist", "palm")  # and every finger link (ff/mf/rf/lf/th prefixes)
OBJECT_BODIES = {"door": ("frame", "door", "latch"), "hammer": ("Object", "nail_board", "nail"),
                 "pen": ("Object", "target"), "relocate": ("Object",)}


def point_groups(env, cloud: np.ndarray, task: str) -> dict[str, int]:
    """How many of `cloud`'s points lie on the hand, on the objects, or elsewhere."""
    names = [env.mj_model.body(b).name for b in range(env.mj_model.nbody)]
    hand_ids = {b for b, n in enumerate(names) if n in HAND_BODIES or n.startswith(("ff", "mf", "rf", "lf", "th"))}
    obj_ids = {names.index(n) for n in OBJECT_BODIES[task]}
    seen = env.cloud_bodies(cloud).tolist()
    hand = sum(b in hand_ids for b in seen)
    obj = sum(b in obj_ids for b in seen)
    return {"hand": hand, "object": obj, "other": len(seen) - hand - obj}


def task_report(task: str, episodes: int) -> tuple[dict, np.ndarray]:
    T = suite_class("adroit").default_max_steps(task)
    env = make_env("adroit", task)
    groups: list[dict[str, int]] = []
    successes, seconds, sim_seconds = 0, 0.0, 0.0
    picture = np.zeros((0, 3))
    try:
        for j in range(episodes):
            ok, actions = [], []
            t0 = time.perf_counter()
            env.run_expert(episode_seed(0, j), T, lambda obs, state, a, r: (ok.append(r.success), actions.append(a)))
            seconds += time.perf_counter() - t0
            successes += any(ok)
            # the floor: the same actions through the simulator alone
            sim = env._sim
            sim.reset(seed=episode_seed(0, j))
            t0 = time.perf_counter()
            for a in actions:
                sim.step(np.asarray(a, dtype=np.float64))
            sim_seconds += time.perf_counter() - t0
            # point groups on a few frames of a replay (segmentation is a second render: kept out of the timing)
            obs = env.reset(episode_seed(0, j))
            for t, a in enumerate(actions):
                if t % 50 == 0:
                    groups.append(point_groups(env, obs["point_cloud"], task))
                    if j == 0 and t == 50:
                        picture = obs["point_cloud"]
                obs = env.step(a).obs
    finally:
        env.close()
    n = env.obs_config.num_points
    row = {
        "task": task, "success": successes, "tried": episodes, "max_steps": T,
        "points_hand": round(float(np.mean([g["hand"] for g in groups])), 1),
        "points_object": round(float(np.mean([g["object"] for g in groups])), 1),
        "points_other": round(float(np.mean([g["other"] for g in groups])), 1), "num_points": n,
        "steps_per_s": round(episodes * T / seconds, 1), "sim_only_steps_per_s": round(episodes * T / sim_seconds, 1),
    }
    return row, picture


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--tasks", nargs="+", default=suite_class("adroit").task_names())
    p.add_argument("--episodes", type=int, default=3)
    p.add_argument("--json", type=Path)
    p.add_argument("--picture", type=Path)
    args = p.parse_args()
    rows, clouds = [], []
    print("| task | expert success | points on hand | points on object | other points | steps/s (collect) | steps/s (sim only) |")
    print("| --- | --- | --- | --- | --- | --- | --- |")
    for task in args.tasks:
        row, cloud = task_report(task, args.episodes)
        rows.append(row)
        clouds.append(cloud)
        print(f"| {task} | {row['success']}/{row['tried']} | {row['points_hand']:.0f} / {row['num_points']} | "
              f"{row['points_object']:.0f} / {row['num_points']} | {row['points_other']:.0f} | {row['steps_per_s']:.0f} | {row['sim_only_steps_per_s']:.0f} |",
              flush=True)
    if args.json:
        write_json_atomic(args.json, rows)
    if args.picture:
        plot_clouds(clouds, [f"adroit/{t} (t = 50)" for t in args.tasks], args.picture, elev=35.0, azim=-100.0)
        print(f"wrote {args.picture}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
