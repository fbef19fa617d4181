"""Collection throughput beside its floor, measured in one run.

  python bench/collect_speed.py [--task reach] [--episodes 4] [--workers 2] [--json out.json]
  python bench/collect_speed.py --suite maniskill --task PickCube-v1 --episodes 3
  python bench/collect_speed.py --suite adroit --task door --episodes 2

floor      : simulator step + depth render + Open3D FPS alone, per step (no expert,
             no back-projection/crop, no storage) - what any point-cloud collector pays;
             ManiSkill: its env.step in pointcloud mode (sim + render + its cloud) + our
             filtering and FPS (the planner, states and storage excluded)
per worker : `run_expert_episode` in this process (expert, clouds, states), env steps/s
all workers: a real `collect()` into a temporary file with --workers processes,
             wall clock including process start-up and writing the file
Target: per-worker throughput >= 70% of the floor.
"""

from __future__ import annotations

import argparse
import dataclasses
import os
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

from datagen.collection import CollectConfig, collect, run_expert_episode
from stamp_ms.atomic_files import write_json_atomic
from stamp_ms.cli import DefaultsHelpFormatter, output_file, positive_int, run_main
from stamp_ms.pointcloud import depth_to_world_points, farthest_point_sample


def measure_floor(cfg: CollectConfig, steps: int) -> dict[str, float]:
    env = cfg.make()
    obs = env.reset(0)
    rng = np.random.default_rng(0)
    t_sim = t_render = t_fps = 0.0
    for _ in range(steps):
        if cfg.suite == "maniskill":  # joint targets near the start pose (random ones swing the arm out of view)
            a = np.append(obs["agent_pos"][: env.action_dim - 1] + rng.normal(0, 0.02, env.action_dim - 1), 1.0)
        else:
            a = rng.uniform(env.action_low, env.action_high)
        t_sim_i, t_render_i, t_fps_i = _floor_step(env, cfg, a)
        t_sim, t_render, t_fps = t_sim + t_sim_i, t_render + t_render_i, t_fps + t_fps_i
    env.close()
    per_step = (t_sim + t_render + t_fps) / steps
    return {"sim_ms": 1e3 * t_sim / steps, "render_ms": 1e3 * t_render / steps, "fps_ms": 1e3 * t_fps / steps,
            "steps_per_s": 1.0 / per_step}


def _floor_step(env, cfg: CollectConfig, action: np.ndarray) -> tuple[float, float, float]:
    """(simulate, render, filter + FPS) seconds of one step, through the suite's simulator directly."""
    if cfg.suite == "maniskill":  # ManiSkill's env.step simulates and renders in one call: all of it counts as render
        t0 = time.perf_counter()
        raw = env._env.step(action)[0]
        t1 = time.perf_counter()
        env._observe(raw)  # our filtering + FPS
        t2 = time.perf_counter()
        return 0.0, t1 - t0, t2 - t1
    cam, sim, box = env._camera, env._sim, env._camera.box  # the MuJoCo suites (MetaWorld, Adroit)
    t0 = time.perf_counter()
    sim.step(action)
    t1 = time.perf_counter()
    depth = cam.render_depth(sim.data)
    t2 = time.perf_counter()
    pts = depth_to_world_points(depth, cam.pose(sim.data))
    pts = pts[box.contains(pts)]
    t3 = time.perf_counter()
    farthest_point_sample(pts, cfg.obs.num_points)
    t4 = time.perf_counter()
    return t1 - t0, t2 - t1, t4 - t3


def measure_worker(cfg: CollectConfig, episodes: int) -> float:
    env = cfg.make()
    run_expert_episode(env, cfg, 0)  # warm-up
    t0 = time.perf_counter()
    steps = sum(run_expert_episode(env, cfg, j).num_samples for j in range(1, episodes + 1))
    dt = time.perf_counter() - t0
    env.close()
    return steps / dt


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(formatter_class=DefaultsHelpFormatter, description=__doc__.split("\n\n")[0])
    p.add_argument("--suite", default="metaworld", help="suite to collect from")
    p.add_argument("--task", default="reach", help="task to collect")
    p.add_argument("--episodes", type=positive_int, default=4, help="episodes per measurement")
    p.add_argument("--max-steps", type=positive_int, default=None, help="default: the suite's (metaworld 200, maniskill 400, adroit 300 / relocate 200)")
    p.add_argument("--workers", type=positive_int, default=os.cpu_count() or 1, help="worker processes of the parallel measurement")
    p.add_argument("--json", type=output_file, help="also write the table as JSON here")
    return p


def main() -> int:
    args = build_parser().parse_args()
    cfg = CollectConfig.suite_default(args.suite, args.task)
    if args.max_steps:
        cfg = dataclasses.replace(cfg, max_steps=args.max_steps)

    floor = measure_floor(cfg, 400 if cfg.suite == "metaworld" else 100)
    worker = measure_worker(cfg, args.episodes)
    with tempfile.TemporaryDirectory() as tmp:
        n = args.episodes * args.workers
        t0 = time.perf_counter()
        s = collect(cfg, Path(tmp) / "bench.h5", n, workers=args.workers)
        wall = time.perf_counter() - t0
    total = s.steps / wall

    rows = [
        ("floor (sim + depth render + FPS)", floor["steps_per_s"], "1 process"),
        ("collection, per worker", worker, "1 process"),
        (f"collection, all workers (x{args.workers})", total, f"{args.workers} processes, wall clock"),
    ]
    print(f"{cfg.suite}/{cfg.task}, {cfg.obs.width}x{cfg.obs.height} depth, N={cfg.obs.num_points}, "
          f"{os.cpu_count()} CPUs, python {sys.version.split()[0]}")
    if cfg.suite == "maniskill":
        print(f"floor per step: env.step in pointcloud mode (sim + render) {floor['render_ms']:.2f} ms, filter + FPS {floor['fps_ms']:.2f} ms")
    else:
        print(f"floor per step: sim {floor['sim_ms']:.2f} ms, depth render {floor['render_ms']:.2f} ms, FPS {floor['fps_ms']:.2f} ms")
    print(f"\n{'measure':<40}{'env steps/s':>12}  notes")
    for name, v, note in rows:
        print(f"{name:<40}{v:>12.1f}  {note}")
    ratio = worker / floor["steps_per_s"]
    print(f"\nper-worker / floor = {ratio:.2f} (target >= 0.70: {'met' if ratio >= 0.7 else 'NOT met'})")
    result = {"suite": cfg.suite, "task": cfg.task, "cpus": os.cpu_count(), "floor": floor,
              "per_worker_steps_per_s": worker, "all_workers_steps_per_s": total, "workers": args.workers,
              "per_worker_over_floor": ratio}
    if args.json:
        write_json_atomic(args.json, result)
    return 0


if __name__ == "__main__":
    run_main(main)
