"""Rollout evaluation of a policy in its own task: used by train/eval.py and by training's evaluation hook.

The environment comes from the checkpoint's dataset metadata (suite, task,
camera, crop box, points), so a policy is evaluated on exactly what it was
trained on. Episode j of seed s starts from `episode_seed(s, j, EVAL_STREAM)`:
never a variation the demos were collected from (those come from
COLLECT_STREAM), and the same episodes however many environments run them.

Episode length and end are the suite's rules (`PointCloudEnv.runs_to_limit` and `evaluation_max_steps`):
MetaWorld and Adroit episodes run the collection's step budget and end at their first success; ManiSkill
episodes run to their step limit whatever happens, which its demos' lengths set.
"""

from __future__ import annotations

import dataclasses
import os
from pathlib import Path
from typing import Any, Sequence

import torch

from envs.batched import BatchedEnv
from envs.env_spec import EnvSpec
from envs.registry import GPU_BATCHED, gpu_batched_class, suite_class
from envs.seeding import EVAL_STREAM, episode_seed
from envs.worker_pool import WorkerPoolEnv
from stamp_ms.atomic_files import write_failure
from stamp_ms.errors import StampError
from stamp_ms.models.policy import Policy
from stamp_ms.rollout import PolicyAgent
from stamp_ms.rollout.video import cloud_bounds, compose_frame, write_video
from train.rollout.runner import EvalResult, run_episodes
from train.rollout.thread_placement import threads_beside


def default_max_steps(dataset: dict[str, Any], spec: EnvSpec) -> int:
    """The evaluation episode length a dataset implies: its suite's rule (`evaluation_max_steps`)."""
    return suite_class(spec.suite).evaluation_max_steps(spec.task, dataset, spec.max_steps)


def rollout_spec(checkpoint: dict[str, Any], source: str = "the checkpoint", max_steps: int | None = None) -> EnvSpec:
    """The environment a checkpoint's policy was trained for; `max_steps` overrides the suite's default length."""
    dataset = checkpoint.get("dataset") or {}
    spec = EnvSpec.from_config(dataset.get("config") or {}, source)
    return dataclasses.replace(spec, max_steps=max_steps or default_max_steps(dataset, spec),
                               obs=dataclasses.replace(spec.obs, images=()))  # the policies read clouds: no images rendered


def runs_to_limit(spec: EnvSpec) -> bool:
    """Whether the suite's episodes ignore success and run to their step limit (its `runs_to_limit`)."""
    return suite_class(spec.suite).runs_to_limit


def eval_seeds(seed: int, episodes: int) -> list[int]:
    return [episode_seed(seed, j, EVAL_STREAM) for j in range(episodes)]


def make_batched_env(spec: EnvSpec, num_envs: int, sim: str = "auto", device: str | torch.device = "cpu") -> BatchedEnv:
    """`sim`: `workers` (one process per env), `gpu` (ManiSkill's GPU simulation) or `auto` (GPU for ManiSkill on CUDA)."""
    cuda = torch.device(device).type == "cuda"
    if sim not in ("auto", "workers", "gpu"):
        raise StampError(f"--sim must be auto, workers or gpu, got {sim!r}")
    has_gpu = spec.suite in GPU_BATCHED
    if sim == "auto":
        sim = "gpu" if has_gpu and cuda else "workers"
    if sim == "workers":
        return WorkerPoolEnv(spec, num_envs)
    if not has_gpu:
        raise StampError(f"--sim gpu runs a suite's GPU simulation, which only {', '.join(GPU_BATCHED)} has; suite "
                         f"{spec.suite!r} runs in worker processes (--sim workers)")
    return gpu_batched_class(spec.suite)(spec, num_envs, device=device)  # imports the simulator: only when asked for


class VideoWriteError(StampError):
    """A rollout video could not be written: the evaluation's numbers are still good, so callers report them first."""


class RolloutEvaluator:
    """Evaluation episodes of one task in `num_envs` environments (worker processes, or ManiSkill's GPU
    simulation with `sim="gpu"`/`"auto"` on CUDA), kept alive between calls."""

    def __init__(self, spec: EnvSpec, num_envs: int, device: str = "cpu", sim: str = "auto") -> None:
        self.spec, self.num_envs, self.device = spec, num_envs, device
        self.env = make_batched_env(spec, num_envs, sim=sim, device=device)

    def run(self, policy: Policy, episodes: int, seed: int = 0, record: Sequence[int] = (), stop_on_success: bool | None = None,
            streaming: bool = True, keep_actions: bool = False, progress: bool = True, desc: str = "eval") -> EvalResult:
        """`stop_on_success`: end an episode at its first success (default: the suite's rule, see the module docstring)."""
        if stop_on_success is None:
            stop_on_success = not runs_to_limit(self.spec)
        agent = PolicyAgent(policy, self.num_envs, self.device, streaming=streaming, action_low=self.env.action_low,
                            action_high=self.env.action_high, max_steps=self.spec.max_steps)
        with threads_beside(self.env.worker_processes if agent.device.type == "cpu" else 0):
            return run_episodes(self.env, agent, eval_seeds(seed, episodes), stop_on_success=stop_on_success,
                                record=record, keep_actions=keep_actions, progress=progress, desc=desc)

    def write_videos(self, result: EvalResult, out_dir: str | os.PathLike, fps: int = 20) -> list[Path]:
        """One MP4 per recorded episode: camera image | the policy's point cloud, framed to the episode's points. A video
        that cannot be written is a StampError (VideoWriteError) naming it; the caller keeps the numbers first."""
        paths = []
        for j, rec in sorted(result.recordings.items()):
            ep = result.episodes[j]
            low, high = cloud_bounds(rec.clouds)
            frames = [compose_frame(rgb, pts, low, high, ok, step=t, steps=self.spec.max_steps)
                      for t, (rgb, pts, ok) in enumerate(zip(rec.rgb, rec.clouds, rec.success))]
            path = Path(out_dir) / f"{self.spec.task}_episode{j:03d}_{'success' if ep.success else 'failure'}.mp4"
            try:
                paths.append(write_video(path, frames, fps))
            except OSError as e:
                raise VideoWriteError(write_failure(path, e, f"{len(paths)} of {len(result.recordings)} videos were written",
                                                    "give another video folder")) from e
        return paths

    def close(self) -> None:
        self.env.close()

    def __enter__(self) -> "RolloutEvaluator":
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


def format_table(summary: dict[str, Any], title: str) -> str:
    lat = summary["latency_ms"]
    rows = [("success rate", f"{summary['success_rate']:.3f} ({summary['successes']}/{summary['episodes']} episodes)"),
            ("success at the last step", f"{summary['success_at_end']:.3f}"),
            ("mean episode length", f"{summary['mean_episode_length']:.1f} steps, mean return {summary['mean_return']:.2f}"),
            ("policy call (plans a chunk)", f"median {lat['median']:.2f} ms, p90 {lat['p90']:.2f} ms, "
                                            f"{lat['calls']} calls, {lat['mean_batch']:.2f} envs per call"),
            ("frame-only call (no new chunk)", f"median {lat['observe_only_median']:.2f} ms"),
            ("throughput", f"{summary['env_steps_per_s']:.1f} env steps/s with {summary['num_envs']} envs, {summary['wall_s']:.1f} s")]
    if summary.get("cloud_lost_episodes"):
        rows.append(("ended by an empty cloud", f"{summary['cloud_lost_episodes']} episode(s): the crop held no point (the scene "
                                                "left the camera's view), counted as failures at that step"))
    if summary.get("worker_restarts"):
        rows.append(("lost workers", f"{summary['worker_restarts']} restarted; their episodes ran again from their seeds"))
    width = max(len(k) for k, _ in rows)
    return "\n".join([title] + [f"  {k:<{width}}  {v}" for k, v in rows])
