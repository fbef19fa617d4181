"""Run a fixed list of episodes over a batched env (`envs.batched`) with any number of environments.

Episode j always starts from `seeds[j]` and draws its policy noise from that
seed, whichever environment runs it, so the results of one seed list do not
depend on `num_envs`. Free environments take the next episode (all together
in waves where the env cannot reset a subset); an episode ends at its first
success with `stop_on_success` (MetaWorld's rule), else at its step limit
(ManiSkill's: `success_at_end` then means something). A lost worker is
restarted and the episodes it was running are rerun from their seeds; after
`max_restarts` losses of one episode the evaluation stops with
`EvaluationAborted`, which carries every finished episode.
"""

from __future__ import annotations

import contextlib
import os
import time
from collections import deque
from dataclasses import asdict, dataclass, field
from typing import Any, Iterator, Sequence

import numpy as np
import torch
from tqdm import tqdm

from envs.batched import BatchedEnv, EpisodeStart, WorkerLost
from stamp_ms.errors import StampError
from stamp_ms.rollout.agent import PolicyAgent


@dataclass
class EpisodeResult:
    index: int
    seed: int
    success: bool = False  # success at any step ("success_once")
    success_at_end: bool = False  # the success flag after the last step
    length: int = 0  # environment steps taken
    success_step: int | None = None  # first step whose success flag was true
    episode_return: float = 0.0
    attempts: int = 1  # 2+ when a lost worker made it run again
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
    restarts: int = 0  # worker losses survived
    backend: str = ""

    @property
    def success_rate(self) -> float:
        return float(np.mean([e.success for e in self.episodes])) if self.episodes else 0.0

    def summary(self) -> dict[str, Any]:
        """The JSON report: success rates, episode lengths and returns, per-call latency, per-episode rows."""
        plan = np.asarray(self.plan_ms) if self.plan_ms else np.zeros(1)
        obs = np.asarray(self.observe_ms) if self.observe_ms else np.zeros(1)
        eps = self.episodes
        steps = sum(e.length for e in eps)
        mean = (lambda xs: float(np.mean(xs)) if eps else 0.0)
        return {
            "success_rate": self.success_rate,
            "success_once": self.success_rate,
            "success_at_end": mean([e.success_at_end for e in eps]),
            "episodes": len(eps),
            "successes": int(sum(e.success for e in eps)),
            "mean_episode_length": mean([e.length for e in eps]),
            "mean_return": mean([e.episode_return for e in eps]),
            "latency_ms": {"median": float(np.median(plan)), "p90": float(np.percentile(plan, 90)), "mean": float(plan.mean()),
                           "calls": len(self.plan_ms), "mean_batch": float(np.mean(self.plan_batch)) if self.plan_batch else 0.0,
                           "observe_only_median": float(np.median(obs)),
                           "note": "wall time of one batched policy call that plans a chunk, all envs that need one together"},
            "num_envs": self.num_envs,
            "backend": self.backend,
            "worker_restarts": self.restarts,
            "env_steps": steps,
            "wall_s": self.wall_s,
            "env_steps_per_s": steps / self.wall_s if self.wall_s else 0.0,
            "per_episode": [{k: v for k, v in asdict(e).items() if k != "actions"} for e in eps],
        }


@contextlib.contextmanager
def threads_beside(workers: int) -> Iterator[None]:
    """The policy's torch threads while `workers` simulator processes share the cores: the cores they leave, at
    least one (restored after). Threads that outnumber the cores spin against the workers' (see
    `envs.vector_env.single_threaded_children`); the actions change by float rounding only."""
    before = torch.get_num_threads()
    if workers:
        torch.set_num_threads(max(1, min(before, len(os.sched_getaffinity(0)) - workers)))
    try:
        yield
    finally:
        torch.set_num_threads(before)


class EvaluationAborted(StampError):
    """Evaluation stopped before every episode ran; `partial` holds the finished ones."""

    def __init__(self, message: str, partial: EvalResult) -> None:
        super().__init__(message)
        self.partial = partial


def run_episodes(env: BatchedEnv, agent: PolicyAgent, seeds: Sequence[int], stop_on_success: bool = True,
                 record: Sequence[int] = (), keep_actions: bool = False, progress: bool = True, desc: str = "eval",
                 max_restarts: int = 2) -> EvalResult:
    """Run episode j from seeds[j] for every j; `record` lists the episodes whose frames to keep for videos."""
    n = env.num_envs
    if agent.num_envs != n:
        raise ValueError(f"agent serves {agent.num_envs} envs, the batched env has {n}")
    todo = deque(range(len(seeds)))
    results = [EpisodeResult(j, int(seeds[j])) for j in range(len(seeds))]
    recordings = {j: Recording() for j in record if 0 <= j < len(seeds)}
    finished: list[int] = []
    slot = np.full(n, -1)  # episode each env runs (-1: none)
    # per-env running totals of the episode in that slot, written into its result when it ends
    length, ret = np.zeros(n, np.int64), np.zeros(n, np.float64)
    once, first_step = np.zeros(n, bool), np.zeros(n, np.int64)
    actions_kept: list[list[np.ndarray]] = [[] for _ in range(n)]
    bar = tqdm(total=len(seeds), desc=desc, disable=not progress, dynamic_ncols=True)
    t0 = time.perf_counter()

    def partial() -> EvalResult:
        done = [results[j] for j in sorted(finished)]
        return EvalResult(done, agent.plan_ms, agent.plan_batch, agent.observe_ms, n, time.perf_counter() - t0,
                          {j: r for j, r in recordings.items() if j in finished}, env.restarts, env.description)

    def keep(envs: np.ndarray, obs: dict[str, torch.Tensor]) -> None:
        rec_envs = [int(e) for e in envs if int(slot[e]) in recordings]
        if not rec_envs:
            return
        for e, rgb in zip(rec_envs, env.render_rgb(rec_envs)):
            rec = recordings[int(slot[e])]
            rec.rgb.append(rgb)
            rec.clouds.append(obs["point_cloud"][e].cpu().numpy().copy())
            rec.success.append(bool(once[e]))

    def start(envs: list[int], obs: dict[str, torch.Tensor] | None) -> dict[str, torch.Tensor] | None:
        for e in envs:
            slot[e] = todo.popleft() if todo else -1
        envs = [e for e in envs if slot[e] >= 0]
        if not envs:
            return obs
        starts = [EpisodeStart(int(slot[e]), int(seeds[slot[e]])) for e in envs]
        new_obs = env.reset(envs, starts, record=[int(slot[e]) in recordings for e in envs])
        length[envs], ret[envs], once[envs], first_step[envs] = 0, 0.0, False, 0
        for e in envs:
            actions_kept[e] = []
        agent.start(envs, [int(seeds[slot[e]]) for e in envs])
        keep(np.asarray(envs), new_obs)
        return new_obs

    def requeue_in_flight(error: WorkerLost) -> None:
        """Queue the interrupted episodes first, to run again from their seeds, and restart the workers."""
        lost = [int(j) for j in slot if j >= 0]
        for j in lost:
            results[j].attempts += 1
            if results[j].attempts > max_restarts + 1:
                bar.close()
                raise EvaluationAborted(f"{error}; episode {j} (seed {results[j].seed}) was interrupted {results[j].attempts - 1} "
                                        f"times, so the evaluation stops after {len(finished)} of {len(seeds)} episodes "
                                        "(the finished ones are kept). A worker that keeps dying usually ran out of memory: "
                                        "try fewer --num-envs.", partial()) from error
            if j in recordings:
                recordings[j] = Recording()
        todo.extendleft(reversed(lost))
        slot[:] = -1
        env.restart()

    obs: dict[str, torch.Tensor] | None = None
    to_start: list[int] = list(range(n))
    while True:
        try:
            if to_start:
                obs, to_start = start(to_start, obs), []
            if not (slot >= 0).any():
                if not todo:
                    break
                to_start = list(range(n))  # a wave ended (an env that cannot reset a subset restarts all together)
                continue
            active = np.flatnonzero(slot >= 0)
            acts = agent.act(obs, active).to(env.device)
            actions = torch.zeros((n, acts.shape[-1]), dtype=acts.dtype, device=env.device)
            actions[torch.as_tensor(active, device=env.device)] = acts
            out = env.step(actions)
        except WorkerLost as e:
            requeue_in_flight(e)
            obs, to_start = None, list(range(n))
            continue
        obs = out.obs
        reward, success, limit = (x.cpu().numpy() for x in (out.reward, out.success, out.done))
        length[active] += 1
        ret[active] += reward[active]
        newly = active[success[active] & ~once[active]]
        once[newly], first_step[newly] = True, length[newly]
        if keep_actions:
            for k, e in enumerate(active):
                actions_kept[e].append(acts[k].cpu().numpy().copy())
        keep(active, obs)
        ended = active[(once[active] & stop_on_success) | limit[active]]
        for e in ended:
            r = results[slot[e]]
            r.success, r.success_at_end, r.length, r.episode_return = bool(once[e]), bool(success[e]), int(length[e]), float(ret[e])
            r.success_step = int(first_step[e]) if once[e] else None
            r.actions = actions_kept[e]
            finished.append(int(slot[e]))
        if len(ended):
            bar.update(len(ended))
            bar.set_postfix(success=f"{np.mean([results[j].success for j in finished]):.2f}")
            if env.partial_reset:
                to_start = [int(e) for e in ended]
            else:
                slot[ended] = -1
    bar.close()
    return partial()
