"""A policy acting in many environments at once, each with its own history, as tensors on the policy's device.

Per environment the agent keeps what the policy conditions on, padded as
stamp-spec.md says at an episode's start (missing frames repeat the first one
with time index 0, missing past actions are zeros), the executed past actions
and the rest of the current action chunk. Every step every environment's new
frame enters the policy's memory (streaming caches for STAMP, a T_o-frame
window otherwise); environments whose chunk ran out are planned together in
one batched forward pass. The initial noise of every chunk of an episode is
drawn when the episode starts from (the episode's noise key, the chunk's
index), so an episode's actions do not depend on which or how many other
environments run beside it. Data stays on the device (observations from a GPU
simulator never visit the host); only the small per-env counters live on the host.
"""

from __future__ import annotations

import math
import time
from typing import Sequence

import numpy as np
import torch

from stamp_ms.models.policy import Policy
from stamp_ms.models.streaming import StreamingPolicy

ArrayLike = np.ndarray | torch.Tensor


def chunk_noise(noise_key: int, chunk: int, horizon: int, action_dim: int) -> torch.Tensor:
    """The initial noise a_0 (H, D_a) of chunk `chunk` of the episode with `noise_key`."""
    seed = int(np.random.SeedSequence([int(noise_key), int(chunk)]).generate_state(1)[0])
    return torch.randn(horizon, action_dim, generator=torch.Generator().manual_seed(seed))


class PolicyAgent:
    def __init__(self, policy: Policy, num_envs: int, device: str | torch.device = "cpu", streaming: bool = True,
                 action_low: ArrayLike | float = -1.0, action_high: ArrayLike | float = 1.0, max_steps: int = 500) -> None:
        """`action_low`/`action_high`: the environment's bounds, which planned actions are clipped to
        (MetaWorld's [-1, 1]; ManiSkill's joint limits in pd_joint_pos). `max_steps`: the episode
        length, which sizes the noise drawn at an episode's start (longer episodes draw the rest as they go)."""
        self.policy = policy.to(device).eval()
        self.cfg = c = policy.cfg
        self.device = torch.device(device)
        self.action_low = torch.as_tensor(action_low, dtype=torch.float32, device=self.device)
        self.action_high = torch.as_tensor(action_high, dtype=torch.float32, device=self.device)
        self.num_envs = num_envs
        self.stream = StreamingPolicy(self.policy, num_envs) if policy.uses_memory and streaming else None
        E, n_act = num_envs, c.n_action_steps
        # host-side counters: which env needs a chunk never depends on tensor values
        self.t = np.zeros(E, dtype=np.int64)  # episode step of the next frame
        self.chunks = np.zeros(E, dtype=np.int64)  # chunks planned this episode
        self.cursor = np.full(E, n_act, dtype=np.int64)  # next action of the pending chunk (n_act: none left)
        self.noise_key = np.zeros(E, dtype=np.int64)
        self.chunks_drawn = math.ceil(max_steps / n_act)
        self.noise = torch.zeros(E, self.chunks_drawn, c.action_horizon, c.action_dim, device=self.device)  # (E, C, H, D_a)
        self.pending = torch.zeros(E, n_act, c.action_dim, device=self.device)  # the current chunk's executed part
        self.past = torch.zeros(E, c.past_actions, c.action_dim, device=self.device)  # a_{t-k_a} .. a_{t-1}
        self.window: dict[str, torch.Tensor] | None = None  # point_cloud (E, T_o, N, 3), agent_pos (E, T_o, D_s), timesteps (E, T_o)
        self.plan_ms: list[float] = []  # wall time of each call that planned a chunk (batched over envs)
        self.plan_batch: list[int] = []
        self.observe_ms: list[float] = []  # calls that only took the new frames in

    def start(self, env_id: int | Sequence[int], noise_key: int | Sequence[int]) -> None:
        """Environment(s) `env_id` begin an episode each; the next frame is step 0. Draws the episode's chunk noise."""
        ids = np.atleast_1d(np.asarray(env_id, dtype=np.int64))
        keys = np.atleast_1d(np.asarray(noise_key, dtype=np.int64))
        c = self.cfg
        bank = torch.stack([torch.stack([chunk_noise(k, j, c.action_horizon, c.action_dim) for j in range(self.chunks_drawn)])
                            for k in keys])
        idx = torch.as_tensor(ids, device=self.device)
        self.noise[idx] = bank.to(self.device)
        self.past[idx] = 0.0
        self.t[ids], self.chunks[ids], self.cursor[ids], self.noise_key[ids] = 0, 0, c.n_action_steps, keys

    def _noise(self, ids: np.ndarray) -> torch.Tensor:
        c, chunk = self.cfg, self.chunks[ids]
        drawn = chunk < self.chunks_drawn
        noise = self.noise[torch.as_tensor(ids, device=self.device), torch.as_tensor(np.minimum(chunk, self.chunks_drawn - 1), device=self.device)]
        for k in np.flatnonzero(~drawn):  # an episode longer than max_steps: draw the same noise on demand
            noise[k] = chunk_noise(self.noise_key[ids[k]], chunk[k], c.action_horizon, c.action_dim).to(self.device)
        return noise

    def _observe(self, pc: torch.Tensor, pos: torch.Tensor, ids: np.ndarray, idx: torch.Tensor) -> None:
        steps = torch.as_tensor(self.t[ids], device=self.device)
        if self.stream is not None:
            self.stream.observe({"point_cloud": pc, "agent_pos": pos, "timesteps": steps}, idx)
            return
        T = self.cfg.obs_horizon
        if self.window is None:
            self.window = {"point_cloud": torch.zeros(self.num_envs, T, *pc.shape[1:], device=self.device),
                           "agent_pos": torch.zeros(self.num_envs, T, pos.shape[1], device=self.device),
                           "timesteps": torch.zeros(self.num_envs, T, dtype=torch.long, device=self.device)}
        start = torch.as_tensor(self.t[ids] == 0, device=self.device)
        for key, new in (("point_cloud", pc), ("agent_pos", pos), ("timesteps", steps)):
            rolled = torch.cat([self.window[key][idx, 1:], new[:, None]], dim=1)
            first = new[:, None].expand_as(rolled)  # history = the first frame repeated (time index 0)
            self.window[key][idx] = torch.where(start.view(-1, *[1] * (rolled.ndim - 1)), first, rolled)

    def _plan(self, ids: np.ndarray) -> torch.Tensor:
        dev, k = self.device, self.cfg.past_actions
        idx = torch.as_tensor(ids, device=dev)
        mask = np.arange(-k, 0)[None] + self.t[ids][:, None] >= 0  # (B, k_a): a_{t-k_a+j} exists
        past = {"past_actions": self.past[idx], "past_action_mask": torch.as_tensor(mask, device=dev)}
        noise = self._noise(ids)
        if self.stream is not None:
            chunk = self.stream.act(past, idx, noise=noise)
        else:
            window = {key: v[idx] for key, v in self.window.items()}
            chunk = self.policy.predict_action({**window, **past}, noise=noise)
        return chunk.float()

    def force_past_actions(self, env_ids: Sequence[int], actions: ArrayLike) -> None:
        """Replace the actions that `env_ids` just executed by `actions` (len(env_ids), D_a) in what the next plans
        condition on: teacher forcing, where a stored demo's actions were executed instead of the agent's."""
        if self.cfg.past_actions:
            idx = torch.as_tensor(np.asarray(env_ids, dtype=np.int64), device=self.device)
            self.past[idx, -1] = torch.as_tensor(actions, dtype=torch.float32, device=self.device)

    @torch.no_grad()
    def act(self, obs: dict[str, ArrayLike], env_ids: Sequence[int]) -> torch.Tensor:
        """obs: point_cloud (E, N, 3), agent_pos (E, D_s) of all E envs (numpy or torch, any device);
        returns the actions (len(env_ids), D_a) of `env_ids`, on the policy's device."""
        ids = np.asarray(env_ids, dtype=np.int64)
        idx = torch.as_tensor(ids, device=self.device)
        sync = torch.cuda.synchronize if self.device.type == "cuda" else (lambda: None)
        t0 = time.perf_counter()
        pc = torch.as_tensor(obs["point_cloud"], device=self.device)[idx].float()
        pos = torch.as_tensor(obs["agent_pos"], device=self.device)[idx].float()
        self._observe(pc, pos, ids, idx)
        n_act = self.cfg.n_action_steps
        plan = ids[self.cursor[ids] >= n_act]
        if len(plan):
            chunk = torch.clamp(self._plan(plan), self.action_low, self.action_high)
            self.pending[torch.as_tensor(plan, device=self.device)] = chunk[:, :n_act]
            self.cursor[plan], self.chunks[plan] = 0, self.chunks[plan] + 1
        actions = self.pending[idx, torch.as_tensor(self.cursor[ids], device=self.device)]
        self.cursor[ids] += 1
        if self.cfg.past_actions:
            self.past[idx] = torch.cat([self.past[idx, 1:], actions[:, None]], dim=1)
        self.t[ids] += 1
        sync()
        ms = 1e3 * (time.perf_counter() - t0)
        if len(plan):
            self.plan_ms.append(ms)
            self.plan_batch.append(len(plan))
        else:
            self.observe_ms.append(ms)
        return actions
