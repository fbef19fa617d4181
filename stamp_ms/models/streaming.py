"""Streaming STAMP inference (spec §9): one encoder pass and one new element per pyramid level per step.

Per environment the cache holds the bottom bank M^(0) (the last L_0 frame
tokens), every higher level's elements and the current frame's token. A new
frame is encoded once; M^(0) shifts by one and takes the previous token; each
level above computes only its newest element from the last three of the level
below. Tokens embed the absolute episode step, so this equals recomputing the
whole window (tested to < 1e-5 in float32). A frame with timestep 0 starts an
episode for its environment: its caches restart as the spec pads, with the
first frame repeated.

`observe` takes every new frame (the policy sees each environment step, also
while a chunk executes); `act` samples a chunk for the environments that need
one. Both work on any subset of the environments.
"""

from __future__ import annotations

import torch

from stamp_ms.models.policy import Policy


class StreamingPolicy:
    def __init__(self, policy: Policy, num_envs: int) -> None:
        if not policy.is_stamp:
            raise ValueError(f"streaming applies to stamp; {policy.cfg.policy} sees {policy.cfg.obs_horizon} frames and needs no cache")
        self.policy = policy.eval()
        self.num_envs = num_envs
        self.banks: list[torch.Tensor] | None = None  # level l: (num_envs, L_l, D)
        self.token: torch.Tensor | None = None  # (num_envs, D): each env's newest frame token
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
        L0 = self.policy.cfg.history_len
        self.banks = [torch.zeros(self.num_envs, L0 - 2 * i, dim, device=device) for i in range(len(self._levels()) + 1)]
        self.token = torch.zeros(self.num_envs, dim, device=device)
        self.started = torch.zeros(self.num_envs, dtype=torch.bool, device=device)

    @torch.no_grad()
    def observe(self, frame: dict[str, torch.Tensor], env_ids: torch.Tensor | None = None) -> None:
        """frame: point_cloud (B, N, 3), agent_pos (B, D_s), timesteps (B,) of environments `env_ids` (default: all)."""
        p = self.policy
        token = p.encoder(frame["point_cloud"], p.state_norm.normalize(frame["agent_pos"]), frame["timesteps"])
        if self.banks is None:
            self._allocate(token.shape[-1], token.device)
        start = frame["timesteps"] == 0
        if env_ids is None and not bool(start.any()) and bool(self.started.all()):  # every env mid-episode: no gather/scatter
            self.banks, self.token = self._advance(self.banks, self.token), token
            return
        ids = env_ids if env_ids is not None else torch.arange(self.num_envs, device=token.device)
        if not bool((start | self.started[ids]).all()):
            raise ValueError("the first streamed frame of every environment must have timestep 0")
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

    @torch.no_grad()
    def act(self, past: dict[str, torch.Tensor], env_ids: torch.Tensor | None = None,
            generator: torch.Generator | None = None, noise: torch.Tensor | None = None) -> torch.Tensor:
        """past: past_actions (B, k_a, D_a), past_action_mask (B, k_a) of `env_ids` -> actions (B, H, D_a)."""
        if self.banks is None:
            raise ValueError("act() before observe(): stream the episode's first frame first")
        if env_ids is None:
            token, banks = self.token, self.banks
        else:
            token, banks = self.token[env_ids], [b[env_ids] for b in self.banks]
        cond = self.policy.condition_from_memory(token, banks, past)
        return self.policy.sample_actions(cond, generator, noise)

    def step(self, frame: dict[str, torch.Tensor], generator: torch.Generator | None = None,
             noise: torch.Tensor | None = None) -> torch.Tensor:
        """observe + act for all environments: frame also carries past_actions and past_action_mask."""
        self.observe(frame)
        return self.act(frame, None, generator, noise)
