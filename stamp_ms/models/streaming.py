"""Streaming STAMP inference (spec §9): one encoder pass and one new element per pyramid level per step.

Per environment the cache holds the bottom bank M^(0) (the last L_0 frame
tokens), every higher level's elements and the previous frame's token. A new
frame is encoded once; M^(0) shifts by one and takes the previous token; each
level above computes only its newest element from the last three of the level
below. Tokens embed the absolute episode step, so this equals recomputing the
whole window (tested to < 1e-5 in float32). A frame with timestep 0 starts an
episode for its environment: its caches restart as the spec pads, with the
first frame repeated.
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
        self.prev_token: torch.Tensor | None = None  # (num_envs, D)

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

    @torch.no_grad()
    def step(self, frame: dict[str, torch.Tensor], generator: torch.Generator | None = None,
             noise: torch.Tensor | None = None) -> torch.Tensor:
        """frame: point_cloud (B, N, 3), agent_pos (B, D_s), timesteps (B,), past_actions (B, k_a, D_a),
        past_action_mask (B, k_a) for all `num_envs` environments -> actions (B, H, D_a)."""
        p = self.policy
        token = p.encoder(frame["point_cloud"], p.state_norm.normalize(frame["agent_pos"]), frame["timesteps"])
        L0 = p.cfg.history_len
        start = frame["timesteps"] == 0
        if self.banks is None:
            if not bool(start.all()):
                raise ValueError("the first streamed frame of every environment must have timestep 0")
            self.banks = [torch.zeros(self.num_envs, L0 - 2 * i, token.shape[-1], device=token.device) for i in range(len(self._levels()) + 1)]
            self.prev_token = token
        n_start = int(start.sum())
        if n_start == 0:  # the common case: every environment mid-episode
            banks = self._advance(self.banks, self.prev_token)
        elif n_start == self.num_envs:
            banks = self._full_banks(token[:, None].expand(-1, L0, -1))  # history = the first frame repeated
        else:
            banks = [b.clone() for b in self.banks]
            idx = (~start).nonzero(as_tuple=True)[0]
            for b, m in zip(banks, self._advance([b[idx] for b in self.banks], self.prev_token[idx])):
                b[idx] = m
            idx = start.nonzero(as_tuple=True)[0]
            for b, f in zip(banks, self._full_banks(token[idx, None].expand(-1, L0, -1))):
                b[idx] = f
        self.banks, self.prev_token = banks, token
        cond = p.condition_from_memory(token, banks, frame)
        return p.sample_actions(cond, generator, noise)
