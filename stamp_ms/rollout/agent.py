"""A policy acting in many environments at once, each with its own history.

Per environment the agent keeps what the policy conditions on, padded as
stamp-spec.md says at an episode's start (missing frames repeat the first one
with time index 0, missing past actions are zeros), the executed past actions
and the rest of the current action chunk. Every step every environment's new
frame enters the policy's memory (streaming caches for STAMP, a T_o-frame
window otherwise); environments whose chunk ran out are planned together in
one batched forward pass. The initial noise of each chunk comes from (the
episode's noise key, the chunk's index), so an episode's actions do not depend
on which or how many other environments run beside it.
"""

from __future__ import annotations

import time

import numpy as np
import torch

from stamp_ms.models.policy import Policy
from stamp_ms.models.streaming import StreamingPolicy


def chunk_noise(noise_key: int, chunk: int, horizon: int, action_dim: int) -> torch.Tensor:
    """The initial noise a_0 (H, D_a) of chunk `chunk` of the episode with `noise_key`."""
    seed = int(np.random.SeedSequence([int(noise_key), int(chunk)]).generate_state(1)[0])
    return torch.randn(horizon, action_dim, generator=torch.Generator().manual_seed(seed))


class PolicyAgent:
    def __init__(self, policy: Policy, num_envs: int, device: str | torch.device = "cpu", streaming: bool = True,
                 action_low: np.ndarray | float = -1.0, action_high: np.ndarray | float = 1.0) -> None:
        """`action_low`/`action_high`: the environment's bounds, which planned actions are clipped to
        (MetaWorld's [-1, 1]; ManiSkill's joint limits in pd_joint_pos)."""
        self.policy = policy.to(device).eval()
        self.action_low = np.asarray(action_low, dtype=np.float32)
        self.action_high = np.asarray(action_high, dtype=np.float32)
        self.cfg = policy.cfg
        self.device = torch.device(device)
        self.num_envs = num_envs
        self.stream = StreamingPolicy(self.policy, num_envs) if policy.is_stamp and streaming else None
        c = self.cfg
        self.t = np.zeros(num_envs, dtype=np.int64)  # episode step of the next frame
        self.chunks = np.zeros(num_envs, dtype=np.int64)  # chunks planned this episode
        self.noise_key = np.zeros(num_envs, dtype=np.int64)
        self.past = np.zeros((num_envs, c.past_actions, c.action_dim), dtype=np.float32)  # a_{t-k_a} .. a_{t-1}
        self.pending: list[list[np.ndarray]] = [[] for _ in range(num_envs)]
        self.window: dict[str, np.ndarray] | None = None  # point_cloud (E, T_o, N, 3), agent_pos (E, T_o, D_s), timesteps (E, T_o)
        self.plan_ms: list[float] = []  # wall time of each call that planned a chunk (batched over envs)
        self.plan_batch: list[int] = []
        self.observe_ms: list[float] = []  # calls that only took the new frames in

    def start(self, env_id: int, noise_key: int) -> None:
        """Environment `env_id` begins an episode; its next frame is step 0."""
        self.t[env_id], self.chunks[env_id], self.noise_key[env_id] = 0, 0, noise_key
        self.past[env_id] = 0.0
        self.pending[env_id] = []

    def _noise(self, env_ids: np.ndarray) -> torch.Tensor:
        c = self.cfg
        draws = [chunk_noise(self.noise_key[e], self.chunks[e], c.action_horizon, c.action_dim) for e in env_ids]
        return torch.stack(draws).to(self.device)

    def _observe(self, obs: dict[str, np.ndarray], ids: np.ndarray) -> None:
        pc, pos = obs["point_cloud"][ids], obs["agent_pos"][ids]
        if self.stream is not None:
            self.stream.observe({"point_cloud": torch.as_tensor(pc, device=self.device), "agent_pos": torch.as_tensor(pos, device=self.device),
                                 "timesteps": torch.as_tensor(self.t[ids], device=self.device)}, torch.as_tensor(ids, device=self.device))
            return
        T = self.cfg.obs_horizon
        if self.window is None:
            self.window = {"point_cloud": np.zeros((self.num_envs, T, *pc.shape[1:]), np.float32),
                           "agent_pos": np.zeros((self.num_envs, T, pos.shape[1]), np.float32),
                           "timesteps": np.zeros((self.num_envs, T), np.int64)}
        w = self.window
        start = self.t[ids] == 0
        for key, new in (("point_cloud", pc), ("agent_pos", pos), ("timesteps", self.t[ids])):
            rolled = np.concatenate([w[key][ids, 1:], new[:, None]], axis=1)
            rolled[start] = np.repeat(new[start][:, None], T, axis=1)  # history = the first frame repeated (time index 0)
            w[key][ids] = rolled

    def _plan(self, ids: np.ndarray) -> np.ndarray:
        dev, k = self.device, self.cfg.past_actions
        mask = np.arange(-k, 0)[None] + self.t[ids][:, None] >= 0  # (B, k_a): a_{t-k_a+j} exists
        past = {"past_actions": torch.as_tensor(self.past[ids], device=dev), "past_action_mask": torch.as_tensor(mask, device=dev)}
        noise = self._noise(ids)
        if self.stream is not None:
            chunk = self.stream.act(past, torch.as_tensor(ids, device=dev), noise=noise)
        else:
            window = {key: torch.as_tensor(v[ids], device=dev) for key, v in self.window.items()}
            chunk = self.policy.predict_action({**window, **past}, noise=noise)
        return chunk.float().cpu().numpy()

    @torch.no_grad()
    def act(self, obs: dict[str, np.ndarray], env_ids: np.ndarray) -> np.ndarray:
        """obs: point_cloud (E, N, 3), agent_pos (E, D_s) of all E envs; returns actions (len(env_ids), D_a) for `env_ids`."""
        ids = np.asarray(env_ids, dtype=np.int64)
        sync = torch.cuda.synchronize if self.device.type == "cuda" else (lambda: None)
        t0 = time.perf_counter()
        self._observe(obs, ids)
        plan = np.array([e for e in ids if not self.pending[e]], dtype=np.int64)
        if len(plan):
            chunks = np.clip(self._plan(plan), self.action_low, self.action_high)
            for e, chunk in zip(plan, chunks):
                self.pending[e] = list(chunk[: self.cfg.n_action_steps])
                self.chunks[e] += 1
        actions = np.stack([self.pending[e].pop(0) for e in ids]).astype(np.float32)
        if self.cfg.past_actions:
            self.past[ids] = np.concatenate([self.past[ids, 1:], actions[:, None]], axis=1)
        self.t[ids] += 1
        sync()
        ms = 1e3 * (time.perf_counter() - t0)
        if len(plan):
            self.plan_ms.append(ms)
            self.plan_batch.append(len(plan))
        else:
            self.observe_ms.append(ms)
        return actions
