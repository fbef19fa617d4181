"""Streaming STAMP inference (spec §9): one encoder pass and one new element per pyramid level per step.

Per environment the cache holds the bottom bank M^(0) (the last L_0 frame
tokens), every higher level's elements and the current frame's token. A new
frame is encoded once; M^(0) shifts by one and takes the previous token; each
level above computes only its newest element from the last three of the level
below. Tokens embed the absolute episode step, so this equals recomputing the
whole window (tested to < 1e-5 in float32). A frame with timestep 0 starts an
episode for its environment: its caches restart as the spec pads, with the
first frame repeated.

With the window-relative time index (an ablation) a frame's token changes as the
window slides, so the cache holds the last T_o frames' features (the point and
state encoders, still run once per frame) and `act` rebuilds the tokens and the
pyramid from them: also equal to recomputing the whole window.

`observe` takes every new frame (the policy sees each environment step, also
while a chunk executes); `act` samples a chunk for the environments that need
one. Both work on any subset of the environments.
"""

from __future__ import annotations

import torch

from stamp_ms.models.policy import Policy, window_position


class StreamingPolicy:
    def __init__(self, policy: Policy, num_envs: int) -> None:
        if not policy.uses_memory:
            raise ValueError(f"streaming applies to the memory condition (stamp); {policy.cfg.policy} ({policy.cfg.condition}) sees {policy.cfg.obs_horizon} frames and needs no cache")
        self.policy = policy.eval()
        self.num_envs = num_envs
        self.relative = policy.cfg.time_index == "window"
        # absolute index: level l of the pyramid (num_envs, L_l, D) and each env's newest frame token (num_envs, D);
        # window-relative index: banks = [the last T_o frames' features (num_envs, T_o, F)], steps (num_envs, T_o)
        self.banks: list[torch.Tensor] | None = None
        self.token: torch.Tensor | None = None
        self.steps: torch.Tensor | None = None
        self.started: torch.Tensor | None = None  # (num_envs,) bool: has this env seen its timestep-0 frame

    def _levels(self) -> list[torch.nn.Module]:
        return list(self.policy.pyramid.levels) if self.policy.pyramid is not None else []

    def _full_banks(self, history: torch.Tensor) -> list[torch.Tensor]:
        banks = [history]
        for level in self._levels():
            banks.append(level(banks[-1]))
        return banks

    def _advance(self, banks: list[torch.Tensor], token: torch.Tensor) -> list[torch.Tensor]:
        """Shift M^(0) by one token; each level above gains the element of its newest window."""
        new = [torch.cat([banks[0][:, 1:], token[:, None]], dim=1)]
        for level, bank in zip(self._levels(), banks[1:]):
            newest = level(new[-1][:, -3:])  # (B, 1, D)
            new.append(torch.cat([bank[:, 1:], newest], dim=1))
        return new

    def _allocate(self, dim: int, device: torch.device) -> None:
        cfg = self.policy.cfg
        if self.relative:
            self.banks = [torch.zeros(self.num_envs, cfg.obs_horizon, dim, device=device)]
            self.steps = torch.zeros(self.num_envs, cfg.obs_horizon, dtype=torch.long, device=device)
        else:
            L0 = cfg.history_len
            self.banks = [torch.zeros(self.num_envs, L0 - 2 * i, cfg.frame_dim, device=device) for i in range(len(self._levels()) + 1)]
            self.token = torch.zeros(self.num_envs, cfg.frame_dim, device=device)
        self.started = torch.zeros(self.num_envs, dtype=torch.bool, device=device)

    @torch.no_grad()
    def observe(self, frame: dict[str, torch.Tensor], env_ids: torch.Tensor | None = None) -> None:
        """frame: point_cloud (B, N, 3), agent_pos (B, D_s), timesteps (B,) of environments `env_ids` (default: all)."""
        p = self.policy
        features = p.frame_features(frame["point_cloud"], frame["agent_pos"])
        steps = frame["timesteps"]
        if self.banks is None:
            self._allocate(features.shape[-1], features.device)
        start = steps == 0
        if self.relative:
            self._observe_features(features, steps, start, env_ids)
            return
        token = p.encoder.tokens(features, steps)
        if env_ids is None and not bool(start.any()) and bool(self.started.all()):  # every env mid-episode: no gather/scatter
            self.banks, self.token = self._advance(self.banks, self.token), token
            return
        ids = self._ids(env_ids, start, token.device)
        cont, fresh = ids[~start], ids[start]
        if len(cont):  # the common case: mid-episode, M^(0) takes the previous frame's token
            for bank, new in zip(self.banks, self._advance([b[cont] for b in self.banks], self.token[cont])):
                bank[cont] = new
        if len(fresh):  # an episode starts: the history is its first frame repeated
            L0 = p.cfg.history_len
            for bank, new in zip(self.banks, self._full_banks(token[start, None].expand(-1, L0, -1))):
                bank[fresh] = new
        self.token[ids] = token
        self.started[ids] = True

    def _ids(self, env_ids: torch.Tensor | None, start: torch.Tensor, device: torch.device) -> torch.Tensor:
        ids = env_ids if env_ids is not None else torch.arange(self.num_envs, device=device)
        if not bool((start | self.started[ids]).all()):
            raise ValueError("the first streamed frame of every environment must have timestep 0")
        return ids

    def _observe_features(self, features: torch.Tensor, steps: torch.Tensor, start: torch.Tensor, env_ids: torch.Tensor | None) -> None:
        """Window-relative index: shift each env's last T_o features (an episode's start: its first frame repeated)."""
        ids = self._ids(env_ids, start, features.device)
        T = self.policy.cfg.obs_horizon
        frames = torch.cat([self.banks[0][ids, 1:], features[:, None]], dim=1)
        frames[start] = features[start, None].expand(-1, T, -1)
        times = torch.cat([self.steps[ids, 1:], steps[:, None]], dim=1)
        times[start] = 0
        self.banks[0][ids], self.steps[ids] = frames, times
        self.started[ids] = True

    @torch.no_grad()
    def act(self, past: dict[str, torch.Tensor], env_ids: torch.Tensor | None = None,
            generator: torch.Generator | None = None, noise: torch.Tensor | None = None) -> torch.Tensor:
        """past: past_actions (B, k_a, D_a), past_action_mask (B, k_a) of `env_ids` -> actions (B, H, D_a)."""
        if self.banks is None:
            raise ValueError("act() before observe(): stream the episode's first frame first")
        p = self.policy
        sel = (lambda x: x) if env_ids is None else (lambda x: x[env_ids])
        if self.relative:
            tokens = p.encoder.tokens(sel(self.banks[0]), window_position(sel(self.steps)))
            cond = p.condition_from_tokens(tokens, past)
        else:
            cond = p.condition_from_memory(sel(self.token), [sel(b) for b in self.banks], past)
        return p.sample_actions(cond, generator, noise)

    def step(self, frame: dict[str, torch.Tensor], generator: torch.Generator | None = None,
             noise: torch.Tensor | None = None) -> torch.Tensor:
        """observe + act for all environments: frame also carries past_actions and past_action_mask."""
        self.observe(frame)
        return self.act(frame, None, generator, noise)
