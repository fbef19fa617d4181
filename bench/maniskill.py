"""ManiSkill rollout throughput: env-steps/s vs the number of envs, for simulation alone, with clouds, with the policy.

  python bench/maniskill.py [--task PickCube-v1] [--envs 1 2] [--steps 60] [--device cpu|cuda] [--gpu-envs 256] [--json out.json]

One run measures, for each E in --envs, E worker processes on physx_cpu (what a CPU machine
evaluates with):
  sim      ManiSkill's own env in obs_mode="state": physics and control only, no rendering;
  clouds   our batched env: render, filter, crop and farthest-point sampling per step;
  policy   the same with a tiny untrained STAMP acting for all envs (one batched call per step).
With --device cuda it adds one ManiSkill env of --gpu-envs scenes on physx_cuda
(envs/maniskill_batched.py, torch sampling on the GPU) for the same three rows, in a fresh process;
--in-process-backend physx_cpu runs that path with one scene on a CPU (the device rehearsal). Steps are
counted per env (E envs stepped once = E env-steps). A benchmark, not a test.
"""

from __future__ import annotations

import argparse
import importlib
import sys
import time
from concurrent.futures import ProcessPoolExecutor
from multiprocessing import get_context

import gymnasium as gym
import numpy as np
import torch
from gymnasium.vector import AsyncVectorEnv, AutoresetMode

from envs.batched import BatchedEnv, EpisodeStart
from envs.env_spec import EnvSpec
from envs.worker_pool import WorkerPoolEnv
from stamp_ms.atomic_files import write_json_atomic
from stamp_ms.cli import DefaultsHelpFormatter, output_file, positive_int, run_main
from stamp_ms.models import make_config, make_policy
from stamp_ms.rollout import PolicyAgent


def _state_env(task: str, sim_backend: str, num_envs: int = 1) -> gym.Env:
    importlib.import_module("mani_skill.envs")  # registers the tasks

    return gym.make(task, obs_mode="state", num_envs=num_envs, sim_backend=sim_backend, control_mode="pd_joint_pos")


def sim_alone_workers(task: str, num_envs: int, steps: int) -> float:
    vec = AsyncVectorEnv([lambda: _state_env(task, "physx_cpu") for _ in range(num_envs)], context="spawn",
                         autoreset_mode=AutoresetMode.DISABLED)
    try:
        vec.reset(seed=list(range(num_envs)))
        act = np.zeros((num_envs, *vec.single_action_space.shape[-1:]), np.float32)
        t0 = time.perf_counter()
        for _ in range(steps):
            vec.step(act)
        return num_envs * steps / (time.perf_counter() - t0)
    finally:
        vec.close()


def sim_alone_in_process(task: str, backend: str, num_envs: int, steps: int) -> float:
    env = _state_env(task, backend, num_envs)
    sync = torch.cuda.synchronize if backend == "physx_cuda" else (lambda: None)
    try:
        env.reset(seed=0)
        act = torch.zeros(num_envs, env.unwrapped.single_action_space.shape[-1], device=env.unwrapped.device)
        env.step(act)
        sync()
        t0 = time.perf_counter()
        for _ in range(steps):
            env.step(act)
        sync()
        return num_envs * steps / (time.perf_counter() - t0)
    finally:
        env.close()


def in_process_rates(task: str, backend: str, num_envs: int, steps: int, device: str) -> tuple[float, float]:
    """(clouds, clouds + policy) of ManiSkill's own batched env: one process, E scenes."""
    spec = EnvSpec.suite_default("maniskill", task, max_steps=10 * steps)
    from envs.maniskill_batched import ManiSkillBatchedEnv

    env = ManiSkillBatchedEnv(spec, num_envs, device=device, sim_backend=backend)
    try:
        return batched_rates(env, steps, device)
    finally:
        env.close()


def in_fresh_process(fn, *args):
    """fn(*args) in a new process: SAPIEN switches PhysX to GPU mode process-wide, and ManiSkill holds one GPU
    simulation per process, so each in-process measurement gets its own."""
    with ProcessPoolExecutor(1, mp_context=get_context("spawn")) as pool:
        return pool.submit(fn, *args).result()


def batched_rates(env: BatchedEnv, steps: int, device: str) -> tuple[float, float]:
    """(clouds only, clouds + policy) env-steps/s on an already built batched env."""
    E = env.num_envs
    sync = torch.cuda.synchronize if torch.device(device).type == "cuda" else (lambda: None)
    rates = []
    for with_policy in (False, True):
        obs = env.reset(list(range(E)), [EpisodeStart(j, j) for j in range(E)])
        agent = None
        if with_policy:
            cfg = make_config("stamp", "tiny", num_points=obs["point_cloud"].shape[1], state_dim=obs["agent_pos"].shape[1],
                              action_dim=env.action_low.shape[0])
            agent = PolicyAgent(make_policy(cfg), E, device, action_low=env.action_low, action_high=env.action_high, max_steps=steps)
            agent.start(list(range(E)), list(range(E)))
        ids = np.arange(E)
        zero = torch.zeros(E, env.action_low.shape[0], device=env.device)
        sync()
        t0 = time.perf_counter()
        for _ in range(steps):
            act = agent.act(obs, ids).to(env.device) if agent is not None else zero
            obs = env.step(act).obs
        sync()
        rates.append(E * steps / (time.perf_counter() - t0))
    return rates[0], rates[1]


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(formatter_class=DefaultsHelpFormatter, description=__doc__.split("\n\n")[0])
    p.add_argument("--task", default="PickCube-v1", help="ManiSkill task")
    p.add_argument("--envs", type=positive_int, nargs="+", default=[1, 2], help="worker counts to measure")
    p.add_argument("--steps", type=positive_int, default=60, help="steps per measurement (per env)")
    p.add_argument("--device", default="cpu", help="cuda adds the GPU-simulation rows")
    p.add_argument("--gpu-envs", type=positive_int, default=256, help="scenes of the in-process (GPU) simulation")
    p.add_argument("--in-process-backend", choices=["physx_cuda", "physx_cpu"],
                   help="add the rows of ManiSkill's own batched env on this backend (default: physx_cuda with --device cuda, "
                        "else none; physx_cpu holds one scene, for a rehearsal of the GPU path on a CPU)")
    p.add_argument("--json", type=output_file, help="also write the table as JSON here")
    return p


def main() -> int:
    args = build_parser().parse_args()
    spec = EnvSpec.suite_default("maniskill", args.task, max_steps=10 * args.steps)
    rows = []
    for E in args.envs:
        sim = sim_alone_workers(args.task, E, args.steps)
        env = WorkerPoolEnv(spec, E)
        try:
            clouds, policy = batched_rates(env, args.steps, "cpu")
        finally:
            env.close()
        rows.append({"backend": "physx_cpu workers", "envs": E, "sim": sim, "clouds": clouds, "policy": policy})
        print(f"  {rows[-1]}", file=sys.stderr)
    backend = args.in_process_backend or ("physx_cuda" if torch.device(args.device).type == "cuda" else None)
    if backend:
        sim = in_fresh_process(sim_alone_in_process, args.task, backend, args.gpu_envs, args.steps)
        clouds, policy = in_fresh_process(in_process_rates, args.task, backend, args.gpu_envs, args.steps, args.device)
        rows.append({"backend": f"{backend}, one process", "envs": args.gpu_envs, "sim": sim, "clouds": clouds, "policy": policy})
        print(f"  {rows[-1]}", file=sys.stderr)
    print(f"ManiSkill {args.task}, {spec.obs.num_points} points, {args.steps} steps per measurement: env-steps/s")
    print("| backend | envs | sim alone | with clouds | with clouds + STAMP (tiny) |\n| --- | --- | --- | --- | --- |")
    for r in rows:
        print(f"| {r['backend']} | {r['envs']} | {r['sim']:.1f} | {r['clouds']:.1f} | {r['policy']:.1f} |")
    if args.json:
        write_json_atomic(args.json, {"task": args.task, "steps": args.steps, "num_points": spec.obs.num_points, "rows": rows})
    return 0


if __name__ == "__main__":
    run_main(main)
