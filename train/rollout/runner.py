"""Run a fixed list of episodes over a batched env (`envs.batched`) with any number of environments.

Episode j always starts from `seeds[j]` and draws its policy noise from that
seed, whichever environment runs it, so the results of one seed list do not
depend on `num_envs`. Free environments take the next episode (all together
in waves where the env cannot reset a subset); an episode ends at its first
success with `stop_on_success` (MetaWorld's rule), else at its step limit
(ManiSkill's: `success_at_end` then means something), or when its crop
holds no point any more (`cloud_lost`: an object knocked out of the camera's
view; the episode fails, the evaluation goes on). A lost worker is
restarted and the episodes it was running are rerun from their seeds; after
`max_restarts` losses of one episode the evaluation stops with
`EvaluationAborted`, which carries every finished episode.
"""

from __future__ import annotations

import time
from collections import deque
from dataclasses import asdict, dataclass, field
from typing import Any, Sequence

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
    cloud_lost: bool = False  # ended early because its crop held no point: a failure at its last step
    actions: list[np.ndarray] = field(default_factory=list, repr=False)


@dataclass
class Recording:
    """What a rollout video shows: per frame the camera image, the policy's cloud and state, and success so far."""

    rgb: list[np.ndarray] = field(default_factory=list)
    clouds: list[np.ndarray] = field(default_factory=list)
    agent_pos: list[np.ndarray] = field(default_factory=list)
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
            "cloud_lost_episodes": int(sum(e.cloud_lost for e in eps)),
            "env_steps": steps,
            "wall_s": self.wall_s,
            "env_steps_per_s": steps / self.wall_s if self.wall_s else 0.0,
            "per_episode": [{k: v for k, v in asdict(e).items() if k != "actions"} for e in eps],
        }


class EvaluationAborted(StampError):
    """Evaluation stopped before every episode ran; `partial` holds the finished ones."""

    def __init__(self, message: str, partial: EvalResult) -> None:
        super().__init__(message)
        self.partial = partial

    def __reduce__(self) -> tuple:  # pickled with both arguments (an exception pickles its args only)
        return type(self), (str(self), self.partial)


class EnvSlots:
    """Per env: the episode it runs (-1: none) and that episode's running totals, written into the episode's result
    when it ends."""

    def __init__(self, n: int) -> None:
        self.episode = np.full(n, -1)
        self.length, self.ret = np.zeros(n, np.int64), np.zeros(n, np.float64)
        self.once, self.first_step = np.zeros(n, bool), np.zeros(n, np.int64)
        self.actions: list[list[np.ndarray]] = [[] for _ in range(n)]

    def active(self) -> np.ndarray:
        return np.flatnonzero(self.episode >= 0)

    def begin(self, envs: list[int]) -> None:
        self.length[envs], self.ret[envs], self.once[envs], self.first_step[envs] = 0, 0.0, False, 0
        for e in envs:
            self.actions[e] = []

    def add_step(self, active: np.ndarray, reward: np.ndarray, success: np.ndarray, acts: torch.Tensor | None) -> None:
        """One step of the `active` envs; `acts` (their actions) is kept when given."""
        self.length[active] += 1
        self.ret[active] += reward[active]
        newly = active[success[active] & ~self.once[active]]
        self.once[newly], self.first_step[newly] = True, self.length[newly]
        if acts is not None:
            for k, e in enumerate(active):
                self.actions[e].append(acts[k].cpu().numpy().copy())

    def write(self, e: int, result: EpisodeResult, success_at_end: bool, cloud_lost: bool) -> None:
        result.success, result.success_at_end, result.cloud_lost = bool(self.once[e]), success_at_end and not cloud_lost, cloud_lost
        result.length, result.episode_return = int(self.length[e]), float(self.ret[e])
        result.success_step = int(self.first_step[e]) if self.once[e] else None
        result.actions = self.actions[e]


class EpisodeQueue:
    """The episodes of one evaluation: those still to run, their results and recordings, and which env runs which."""

    def __init__(self, env: BatchedEnv, agent: PolicyAgent, seeds: Sequence[int], record: Sequence[int], max_restarts: int,
                 bar: tqdm) -> None:
        self.env, self.agent, self.seeds, self.max_restarts, self.bar = env, agent, seeds, max_restarts, bar
        self.todo = deque(range(len(seeds)))
        self.results = [EpisodeResult(j, int(seeds[j])) for j in range(len(seeds))]
        self.recordings = {j: Recording() for j in record if 0 <= j < len(seeds)}
        self.finished: list[int] = []
        self.slots = EnvSlots(env.num_envs)
        self.t0 = time.perf_counter()

    def partial(self) -> EvalResult:
        """The finished episodes, in their order."""
        done = [self.results[j] for j in sorted(self.finished)]
        return EvalResult(done, self.agent.plan_ms, self.agent.plan_batch, self.agent.observe_ms, self.env.num_envs,
                          time.perf_counter() - self.t0, {j: r for j, r in self.recordings.items() if j in self.finished},
                          self.env.restarts, self.env.description)

    def keep(self, envs: np.ndarray, obs: dict[str, torch.Tensor]) -> None:
        """The frames of the recorded episodes among `envs`."""
        rec_envs = [int(e) for e in envs if int(self.slots.episode[e]) in self.recordings]
        if not rec_envs:
            return
        for e, rgb in zip(rec_envs, self.env.render_rgb(rec_envs)):
            rec = self.recordings[int(self.slots.episode[e])]
            rec.rgb.append(rgb)
            rec.clouds.append(obs["point_cloud"][e].cpu().numpy().copy())
            rec.agent_pos.append(obs["agent_pos"][e].cpu().numpy().copy())
            rec.success.append(bool(self.slots.once[e]))

    def start(self, envs: list[int], obs: dict[str, torch.Tensor] | None) -> dict[str, torch.Tensor] | None:
        """The next episodes in `envs` (an env with none left stays free); returns every env's observation."""
        slot = self.slots.episode
        for e in envs:
            slot[e] = self.todo.popleft() if self.todo else -1
        envs = [e for e in envs if slot[e] >= 0]
        if not envs:
            return obs
        starts = [EpisodeStart(int(slot[e]), int(self.seeds[slot[e]])) for e in envs]
        new_obs = self.env.reset(envs, starts, record=[int(slot[e]) in self.recordings for e in envs])
        self.slots.begin(envs)
        self.agent.start(envs, [int(self.seeds[slot[e]]) for e in envs])
        self.keep(np.asarray(envs), new_obs)
        return new_obs

    def finish(self, ended: np.ndarray, success: np.ndarray, lost: np.ndarray) -> None:
        for e in ended:
            self.slots.write(int(e), self.results[self.slots.episode[e]], bool(success[e]), bool(lost[e]))
            self.finished.append(int(self.slots.episode[e]))
        self.bar.update(len(ended))
        self.bar.set_postfix(success=f"{np.mean([self.results[j].success for j in self.finished]):.2f}")

    def requeue_in_flight(self, error: WorkerLost) -> None:
        """Queue the interrupted episodes first, to run again from their seeds, and restart the workers."""
        lost = [int(j) for j in self.slots.episode if j >= 0]
        for j in lost:
            self.results[j].attempts += 1
            if self.results[j].attempts > self.max_restarts + 1:
                self.bar.close()
                raise EvaluationAborted(f"{error}; episode {j} (seed {self.results[j].seed}) was interrupted "
                                        f"{self.results[j].attempts - 1} times, so the evaluation stops after "
                                        f"{len(self.finished)} of {len(self.seeds)} episodes (the finished ones are kept). "
                                        "A worker that keeps dying usually ran out of memory: try fewer --num-envs.",
                                        self.partial()) from error
            if j in self.recordings:
                self.recordings[j] = Recording()
        self.todo.extendleft(reversed(lost))
        self.slots.episode[:] = -1
        self.env.restart()


def run_episodes(env: BatchedEnv, agent: PolicyAgent, seeds: Sequence[int], stop_on_success: bool = True,
                 record: Sequence[int] = (), keep_actions: bool = False, progress: bool = True, desc: str = "eval",
                 max_restarts: int = 2) -> EvalResult:
    """Run episode j from seeds[j] for every j; `record` lists the episodes whose frames to keep for videos."""
    n = env.num_envs
    if agent.num_envs != n:
        raise ValueError(f"agent serves {agent.num_envs} envs, the batched env has {n}")
    bar = tqdm(total=len(seeds), desc=desc, disable=not progress, dynamic_ncols=True)
    queue = EpisodeQueue(env, agent, seeds, record, max_restarts, bar)
    slots = queue.slots
    obs: dict[str, torch.Tensor] | None = None
    to_start: list[int] = list(range(n))
    while True:
        try:
            if to_start:
                obs, to_start = queue.start(to_start, obs), []
            active = slots.active()
            if not len(active):
                if not queue.todo:
                    break
                to_start = list(range(n))  # a wave ended (an env that cannot reset a subset restarts all together)
                continue
            acts = agent.act(obs, active).to(env.device)
            actions = torch.zeros((n, acts.shape[-1]), dtype=acts.dtype, device=env.device)
            actions[torch.as_tensor(active, device=env.device)] = acts
            out = env.step(actions)
        except WorkerLost as e:
            queue.requeue_in_flight(e)
            obs, to_start = None, list(range(n))
            continue
        obs = out.obs
        reward, success, limit, lost = (x.cpu().numpy() for x in (out.reward, out.success, out.done, out.cloud_lost))
        success, reward = success & ~lost, np.where(lost, 0.0, reward)  # a step without a cloud fails on every backend
        slots.add_step(active, reward, success, acts if keep_actions else None)
        queue.keep(active[~lost[active]], obs)
        ended = active[(slots.once[active] & stop_on_success) | limit[active] | lost[active]]
        if len(ended):
            queue.finish(ended, success, lost)
            if env.partial_reset:
                to_start = [int(e) for e in ended]
            else:
                slots.episode[ended] = -1
    bar.close()
    return queue.partial()
