"""The policy: STAMP, FlowPolicy or DP3 from one config, with one interface.

    frames -> FrameEncoder -> tokens (B, T_o, frame_dim)
      condition "memory" (stamp): o_now = last token; MemoryPyramid(history) -> read-outs -> GatedFusion -> c_mem
                  [ + ActionPrior(past actions) ] -> conditioning MLP -> cond (B, D_c)
      condition "concat" (dp3 / flowpolicy): cond = the T_o = 2 tokens (64-d point + 64-d state feature each) concatenated: 256-d
    The policy's name picks only its preset: the network follows the config's switches, so a stamp config with every
    part switched off builds and trains FlowPolicy exactly (the diagnosis study's check of the shared code).
    cond -> ConditionalUnet1D -> consistency flow matching (stamp, flowpolicy) or DDIM (dp3)
         -> H actions a_{t-P} .. a_{t-P+H-1} (P = horizon_past; baselines 1, as DP3's action_pred)

`compute_loss(batch)` and `predict_action(obs)` speak the data's units; the
normalisers (actions, agent state and point xyz, min/max as DP3's) live inside.
`predict_action` returns the actions from a_t on (DP3's `action_pred[:, T_o-1:]`):
the caller executes the first n_action_steps. A cloud with more points than
cfg.num_points is first farthest-point subsampled, exactly as the training
windows are (stamp_ms/data/points.py). A batch may carry frames once with a
`frame_index` (B, T_o) into them (frame sharing): each frame is then encoded
once, however many windows contain it, with the same gradient as encoding every window.
"""

from __future__ import annotations

from typing import Any

import torch
from torch import nn

from stamp_ms.data.normalizer import MinMaxNormalizer
from stamp_ms.data.points import subsample
from stamp_ms.errors import StampError
from stamp_ms.models.action_prior import ActionPrior
from stamp_ms.models.config import PolicyConfig
from stamp_ms.models.consistency_fm import TIME_SCALE, FlowNoise, cfm_loss, cfm_sample
from stamp_ms.models.ddim import ddim_loss, ddim_sample, make_scheduler
from stamp_ms.models.gated_fusion import GatedFusion
from stamp_ms.models.memory_pyramid import MemoryPyramid
from stamp_ms.models.obs_encoder import FrameEncoder
from stamp_ms.models.unet1d import ConditionalUnet1D


def window_position(steps: torch.Tensor) -> torch.Tensor:
    """(B, T_o) episode steps -> the window-relative index T_o - 1 - (t_now - t): the current frame is T_o - 1, and
    the padded copies of frame 0 at an episode's start share frame 0's index, as they share its absolute step."""
    return steps - steps[:, -1:] + steps.shape[1] - 1


class Policy(nn.Module):
    def __init__(self, cfg: PolicyConfig, action_norm: MinMaxNormalizer | None = None, state_norm: MinMaxNormalizer | None = None,
                 point_norm: MinMaxNormalizer | None = None) -> None:
        super().__init__()
        self.cfg = cfg.validate()
        self.action_norm = action_norm or MinMaxNormalizer(cfg.action_dim)
        self.state_norm = state_norm or MinMaxNormalizer(cfg.state_dim)
        self.point_norm = point_norm or MinMaxNormalizer(3)
        self.encoder = FrameEncoder(cfg)
        self.uses_memory = cfg.condition == "memory"
        if self.uses_memory:
            self.pyramid = MemoryPyramid(cfg) if cfg.use_pyramid else None
            n_readouts = self.pyramid.num_levels + 1 if self.pyramid else 1
            self.fusion = GatedFusion(cfg.frame_dim, n_readouts, cfg.cond_dim, cfg.use_gating)
            self.prior = ActionPrior(cfg.action_dim, cfg.prior_dim) if cfg.use_action_prior else None
            prior_dim = cfg.prior_dim if self.prior else 0
            self.cond_net = nn.Sequential(nn.Linear(cfg.cond_dim + prior_dim, cfg.cond_dim), nn.Mish(), nn.Linear(cfg.cond_dim, cfg.cond_dim))
            global_cond = cfg.cond_dim
        else:
            global_cond = cfg.obs_horizon * cfg.frame_dim
        self.unet = ConditionalUnet1D(cfg.action_dim, global_cond, cfg.down_dims, cfg.kernel_size, cfg.n_groups, cfg.flow_time_embed_dim)
        self.scheduler = make_scheduler(cfg) if cfg.generator == "ddim" else None

    # ---- conditioning ---------------------------------------------------
    def frame_features(self, points: torch.Tensor, state: torch.Tensor) -> torch.Tensor:
        """(F, N, 3) clouds, (F, D_s) states in the data's units -> (F, 128) features before the time embedding."""
        n, k = points.shape[1], self.cfg.num_points
        if n < k:
            raise StampError(f"clouds of {n} points; this policy was built for {k} (PolicyConfig.num_points)")
        if n > k:
            points = subsample(points, k)
        return self.encoder.features(self.point_norm.normalize(points), self.state_norm.normalize(state))

    def encode_tokens(self, batch: dict[str, torch.Tensor]) -> torch.Tensor:
        """Per-window frame tokens (B, T_o, frame_dim), encoding each distinct frame once."""
        if "frame_index" in batch:
            points, state, steps, index = batch["frame_point_cloud"], batch["frame_agent_pos"], batch["frame_timesteps"], batch["frame_index"]
        else:
            B, T = batch["point_cloud"].shape[:2]
            points, state, steps = batch["point_cloud"].flatten(0, 1), batch["agent_pos"].flatten(0, 1), batch["timesteps"].flatten(0, 1)
            index = torch.arange(B * T, device=points.device).view(B, T)
        features = self.frame_features(points, state)  # (F, 128)
        if self.cfg.time_index == "window":  # a frame's token depends on its window: only the features are shared
            return self.encoder.tokens(features[index], window_position(steps[index]))
        return self.encoder.tokens(features, steps)[index]

    def condition(self, batch: dict[str, torch.Tensor]) -> torch.Tensor:
        return self.condition_from_tokens(self.encode_tokens(batch), batch)

    def condition_from_tokens(self, tokens: torch.Tensor, batch: dict[str, torch.Tensor]) -> torch.Tensor:
        """(B, T_o, frame_dim) window tokens -> the generator's condition."""
        if not self.uses_memory:
            return tokens.flatten(1)
        o_now, history = tokens[:, -1], tokens[:, :-1]
        banks = self.pyramid(history) if self.pyramid is not None else [history]
        return self.condition_from_memory(o_now, banks, batch)

    def condition_from_memory(self, o_now: torch.Tensor, banks: list[torch.Tensor], batch: dict[str, torch.Tensor]) -> torch.Tensor:
        """STAMP's condition from the current token and the memory banks (bottom first); streaming calls this too."""
        readouts = MemoryPyramid.readout(banks)  # pyramid off: the bottom bank's newest element only
        parts = [self.fusion(o_now, readouts)]
        if self.prior is not None:
            past = self.action_norm.normalize(batch["past_actions"]) * batch["past_action_mask"][..., None].to(o_now.dtype)
            parts.append(self.prior(past))  # missing past actions are zeros in normalised units
        return self.cond_net(torch.cat(parts, dim=-1))

    def velocity(self, cond: torch.Tensor):
        return lambda x, t: self.unet(x, t * TIME_SCALE, cond)

    # ---- training -------------------------------------------------------
    def draw_noise(self, batch_size: int, generator: torch.Generator | None = None) -> FlowNoise:
        return FlowNoise.sample(self.cfg, batch_size, generator, device=self.action_norm.low.device)

    def compute_loss(self, batch: dict[str, torch.Tensor], noise: FlowNoise | None = None,
                     teacher: "Policy | None" = None) -> tuple[torch.Tensor, dict[str, Any]]:
        """Loss of one batch over the whole horizon (batch["actions"]: the H targets); `teacher` is the EMA policy that
        cfg.teacher names ('eval-ema': the evaluation EMA, 'ema': the teacher's own EMA), else ignored."""
        a1 = self.action_norm.normalize(batch["actions"])
        noise = noise if noise is not None else self.draw_noise(a1.shape[0])
        cond = self.condition(batch)
        if self.scheduler is not None:
            loss = ddim_loss(self.scheduler, a1, noise.a0, noise.u, lambda x, t: self.unet(x, t, cond))
            return loss, {"loss": loss.item()}
        student = self.velocity(cond)
        if self.cfg.teacher in ("eval-ema", "ema"):
            if teacher is None:
                raise ValueError(f"teacher={self.cfg.teacher!r} needs its EMA policy passed as `teacher`")
            with torch.no_grad():
                teacher_fn = teacher.velocity(teacher.condition(batch))
        elif self.cfg.teacher == "stopgrad":
            teacher_fn = self.velocity(cond.detach())
        else:
            teacher_fn = student
        loss, logs = cfm_loss(self.cfg, a1, noise, student, teacher_fn)
        return loss, {"loss": loss.item(), **logs}

    def forward(self, batch: dict[str, torch.Tensor], noise: FlowNoise | None = None,
                teacher: "Policy | None" = None) -> tuple[torch.Tensor, dict[str, Any]]:
        """The training loss (what DistributedDataParallel calls)."""
        return self.compute_loss(batch, noise, teacher)

    # ---- inference ------------------------------------------------------
    @torch.no_grad()
    def predict_action(self, obs: dict[str, torch.Tensor], generator: torch.Generator | None = None,
                       noise: torch.Tensor | None = None) -> torch.Tensor:
        """obs: point_cloud (B, T_o, N, 3), agent_pos (B, T_o, D_s), timesteps (B, T_o), past_actions (B, k_a, D_a),
        past_action_mask (B, k_a) -> actions a_t .. (B, H - horizon_past, D_a) in the data's units.
        `noise`: the initial a_0 (B, H, D_a) of the whole horizon, if given."""
        return self.sample_actions(self.condition(obs), generator, noise)

    @torch.no_grad()
    def sample_actions(self, cond: torch.Tensor, generator: torch.Generator | None = None, noise: torch.Tensor | None = None) -> torch.Tensor:
        """The horizon sampled from `cond`, from a_t on: the actions before a_t are the baselines' context only."""
        B = cond.shape[0]
        x = noise if noise is not None else torch.randn(B, self.cfg.action_horizon, self.cfg.action_dim, generator=generator, device=cond.device)
        if self.scheduler is not None:
            a = ddim_sample(self.scheduler, self.cfg.inference_steps, lambda x, t: self.unet(x, t, cond), x)
        else:
            a = cfm_sample(self.cfg, self.velocity(cond), x)
        return self.action_norm.unnormalize(a[:, self.cfg.horizon_past:])

    @property
    def nfe(self) -> int:
        return self.cfg.inference_steps


def make_policy(cfg: PolicyConfig, action_norm: MinMaxNormalizer | None = None, state_norm: MinMaxNormalizer | None = None,
                point_norm: MinMaxNormalizer | None = None) -> Policy:
    """The one factory for every policy name."""
    return Policy(cfg, action_norm, state_norm, point_norm)
