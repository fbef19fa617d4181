"""Run a fixed list of episodes over a vector env with any number of workers.

Episode j always starts from `seeds[j]` and draws its policy noise from that
seed, whichever environment runs it, so the results of one seed list do not
depend on `num_envs`. Free environments take the next episode; an episode ends
at its first success (or runs to its last step with `stop_on_success=False`)
or when the env truncates it. The vector env follows gymnasium's API with
autoreset disabled (reset with `options={"reset_mask": ...}`): AsyncVectorEnv
workers here, ManiSkill's GPU-batched env alike.
"""

from __future__ import annotations

import time
from collections import deque
from dataclasses import asdict, dataclass, field
from typing import Any, Sequence

import numpy as np
from tqdm import tqdm

from stamp_ms.rollout.agent import PolicyAgent


@dataclass
class EpisodeResult:
    index: int
    seed: int
    success: bool = False
    length: int = 0  # environment steps taken
    success_step: int | None = None  # first step whose info["success"] was true
    episode_return: float = 0.0
    actions: list[np.ndarray] = field(default_factory=list, repr=False)


@dataclass
class Recording:
    """What a rollout video shows: per frame the camera image, the policy's cloud and success so far."""

    rgb: list[np.ndarray] = field(default_factory=list)
    clouds: list[np.ndarray] = field(default_factory=list)
    success: list[bool] = field(default_factory=list)


@dataclass
class EvalResult:
    episodes: list[EpisodeResult]
    plan_ms: list[float]
    plan_batch: list[int]
    observe_ms: list[float]
    num_envs: int
    wall_s: float
    recordings: dict[int, Recording] = field(default_factory=dict)

    @property
    def success_rate(self) -> float:
        return float(np.mean([e.success for e in self.episodes]))

    def summary(self) -> dict[str, Any]:
        """The JSON report: success rate, episode lengths, per-call latency, per-episode rows."""
        plan = np.asarray(self.plan_ms) if self.plan_ms else np.zeros(1)
        obs = np.asarray(self.observe_ms) if self.observe_ms else np.zeros(1)
        steps = sum(e.length for e in self.episodes)
        return {
            "success_rate": self.success_rate,
            "episodes": len(self.episodes),
            "successes": int(sum(e.success for e in self.episodes)),
            "mean_episode_length": float(np.mean([e.length for e in self.episodes])),
            "latency_ms": {"median": float(np.median(plan)), "p90": float(np.percentile(plan, 90)), "mean": float(plan.mean()),
                           "calls": len(self.plan_ms), "mean_batch": float(np.mean(self.plan_batch)) if self.plan_batch else 0.0,
                           "observe_only_median": float(np.median(obs)),
                           "note": "wall time of one batched policy call that plans a chunk, all envs that need one together"},
            "num_envs": self.num_envs,
            "env_steps": steps,
            "wall_s": self.wall_s,
            "env_steps_per_s": steps / self.wall_s if self.wall_s else 0.0,
            "per_episode": [{k: v for k, v in asdict(e).items() if k != "actions"} for e in self.episodes],
        }


def run_episodes(vec_env: Any, agent: PolicyAgent, seeds: Sequence[int], stop_on_success: bool = True,
                 record: Sequence[int] = (), keep_actions: bool = False, progress: bool = True, desc: str = "eval") -> EvalResult:
    """Run episode j from seeds[j] for every j; `record` lists the episodes whose frames to keep for videos."""
    n = vec_env.num_envs
    if agent.num_envs != n:
        raise ValueError(f"agent serves {agent.num_envs} envs, the vector env has {n}")
    todo = deque(range(len(seeds)))
    results = [EpisodeResult(j, int(seeds[j])) for j in range(len(seeds))]
    recordings = {j: Recording() for j in record if 0 <= j < len(seeds)}
    slot = np.full(n, -1)  # episode each env runs (-1: none left)
    bar = tqdm(total=len(seeds), desc=desc, disable=not progress, dynamic_ncols=True)
    t0 = time.perf_counter()
    successes = finished = 0

    def keep(env: int, obs: dict[str, np.ndarray], info: dict[str, Any]) -> None:
        rec = recordings.get(int(slot[env]))
        if rec is not None:
            rec.rgb.append(info["rgb"][env])
            rec.clouds.append(obs["point_cloud"][env].copy())
            rec.success.append(results[slot[env]].success)

    def start(envs: list[int], obs: dict[str, np.ndarray] | None) -> dict[str, np.ndarray]:
        for e in envs:
            slot[e] = todo.popleft() if todo else -1
        envs = [e for e in envs if slot[e] >= 0]
        if not envs:
            return obs
        mask = np.zeros(n, dtype=bool)
        mask[envs] = True
        vec_env.set_attr("record_rgb", [bool(slot[e] in recordings) for e in range(n)])
        env_seeds = [int(seeds[slot[e]]) if mask[e] else None for e in range(n)]
        new_obs, info = vec_env.reset(seed=env_seeds, options={"reset_mask": mask})
        for e in envs:
            agent.start(e, int(seeds[slot[e]]))
            keep(e, new_obs, info)
        return new_obs

    obs = start(list(range(n)), None)
    while (slot >= 0).any():
        active = np.flatnonzero(slot >= 0)
        actions = np.zeros((n, *vec_env.single_action_space.shape), dtype=np.float32)
        actions[active] = agent.act(obs, active)
        obs, reward, terminated, truncated, info = vec_env.step(actions)
        done = []
        for e in active:
            r = results[slot[e]]
            r.length += 1
            r.episode_return += float(reward[e])
            if keep_actions:
                r.actions.append(actions[e].copy())
            if bool(info["success"][e]) and not r.success:
                r.success, r.success_step = True, r.length
            keep(e, obs, info)
            if (r.success and stop_on_success) or terminated[e] or truncated[e]:
                done.append(int(e))
                finished += 1
                successes += r.success
        if done:
            bar.update(len(done))
            bar.set_postfix(success=f"{successes / finished:.2f}")
            obs = start(done, obs)
    bar.close()
    return EvalResult(results, agent.plan_ms, agent.plan_batch, agent.observe_ms, n, time.perf_counter() - t0, recordings)
