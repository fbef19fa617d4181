"""Rollout evaluation of a policy in its own task: used by train/eval.py and by training's evaluation hook.

The environment comes from the checkpoint's dataset metadata (suite, task,
camera, crop box, points, episode length), so a policy is evaluated on exactly
what it was trained on. Episode j of seed s starts from
`episode_seed(s, j, EVAL_STREAM)`: never a variation the demos were collected
from (those come from COLLECT_STREAM), and the same episodes however many
environments run them.
"""

from __future__ import annotations

import dataclasses

import os
from pathlib import Path
from typing import Any, Sequence

from envs.seeding import EVAL_STREAM, episode_seed
from envs.vector_env import RolloutSpec, make_vector_env
from stamp_ms.models.policy import Policy
from stamp_ms.rollout import EvalResult, PolicyAgent, run_episodes
from stamp_ms.rollout.video import compose_frame, write_video


def rollout_spec(checkpoint: dict[str, Any], source: str = "the checkpoint", max_steps: int | None = None) -> RolloutSpec:
    """The environment a checkpoint's policy was trained for."""
    spec = RolloutSpec.from_collect_config((checkpoint.get("dataset") or {}).get("config") or {}, source)
    if max_steps is not None:
        spec = dataclasses.replace(spec, max_steps=max_steps)
    return spec


def eval_seeds(seed: int, episodes: int) -> list[int]:
    return [episode_seed(seed, j, EVAL_STREAM) for j in range(episodes)]


class RolloutEvaluator:
    """Evaluation episodes of one task in `num_envs` worker processes, kept alive between calls."""

    def __init__(self, spec: RolloutSpec, num_envs: int, device: str = "cpu") -> None:
        self.spec, self.num_envs, self.device = spec, num_envs, device
        self.vec_env = make_vector_env(spec, num_envs)

    def run(self, policy: Policy, episodes: int, seed: int = 0, record: Sequence[int] = (), stop_on_success: bool = True,
            streaming: bool = True, keep_actions: bool = False, progress: bool = True, desc: str = "eval") -> EvalResult:
        space = self.vec_env.single_action_space
        agent = PolicyAgent(policy, self.num_envs, self.device, streaming=streaming, action_low=space.low, action_high=space.high)
        return run_episodes(self.vec_env, agent, eval_seeds(seed, episodes), stop_on_success=stop_on_success,
                            record=record, keep_actions=keep_actions, progress=progress, desc=desc)

    def write_videos(self, result: EvalResult, out_dir: str | os.PathLike, fps: int = 20) -> list[Path]:
        """One MP4 per recorded episode: camera image | the policy's point cloud."""
        paths = []
        for j, rec in sorted(result.recordings.items()):
            ep = result.episodes[j]
            frames = [compose_frame(rgb, pts, self.spec.obs.crop_low, self.spec.obs.crop_high, ok)
                      for rgb, pts, ok in zip(rec.rgb, rec.clouds, rec.success)]
            name = f"{self.spec.task}_episode{j:03d}_{'success' if ep.success else 'failure'}.mp4"
            paths.append(write_video(Path(out_dir) / name, frames, fps))
        return paths

    def close(self) -> None:
        self.vec_env.close()

    def __enter__(self) -> "RolloutEvaluator":
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


def format_table(summary: dict[str, Any], title: str) -> str:
    lat = summary["latency_ms"]
    rows = [("success rate", f"{summary['success_rate']:.3f} ({summary['successes']}/{summary['episodes']} episodes)"),
            ("mean episode length", f"{summary['mean_episode_length']:.1f} steps"),
            ("policy call (plans a chunk)", f"median {lat['median']:.2f} ms, p90 {lat['p90']:.2f} ms, "
                                            f"{lat['calls']} calls, {lat['mean_batch']:.2f} envs per call"),
            ("frame-only call (no new chunk)", f"median {lat['observe_only_median']:.2f} ms"),
            ("throughput", f"{summary['env_steps_per_s']:.1f} env steps/s with {summary['num_envs']} envs, {summary['wall_s']:.1f} s")]
    width = max(len(k) for k, _ in rows)
    return "\n".join([title] + [f"  {k:<{width}}  {v}" for k, v in rows])
