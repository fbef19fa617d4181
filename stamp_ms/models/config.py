"""Policy configuration: one dataclass for stamp, flowpolicy and dp3, with presets.

Defaults are stamp-spec.md's, except STAMP's teacher, Δt and inpainting, which the diagnosis study chose (issue #23,
docs/results/stamp-diagnosis.md); each baseline's differing defaults are its preset
in `POLICY_PRESETS`, taken from its own repository (spec §7; docs/baselines.md
lists them beside the reference values). `make_config(policy, preset, **overrides)`
is the only way the rest of the project builds one, and `validate()` fails early
with a message that says what to change.
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass, fields, replace
from typing import Any

from stamp_ms.data.window_dataset import WindowConfig
from stamp_ms.errors import StampError

POLICIES = ("stamp", "flowpolicy", "dp3")
CHOICES: dict[str, tuple[str, ...]] = {"pyramid_variant": ("algorithm1", "window3"), "condition": ("memory", "concat"),
                                       "teacher": ("eval-ema", "ema", "stopgrad", "online"), "generator": ("cfm", "ddim"),
                                       "time_index": ("absolute", "window")}
UNET_PRESETS: dict[str, tuple[int, ...]] = {
    "paper": (512, 1024, 2048),  # ~255M parameters, as DP3 and FlowPolicy
    "small": (128, 256, 384),
    "tiny": (32, 64, 128),  # tests and CPU demos
}


@dataclass(frozen=True)
class PolicyConfig:
    policy: str = "stamp"
    preset: str = "paper"
    # windows (spec: "Shapes and windows")
    obs_horizon: int = 8  # T_o; L_0 = T_o - 1 history frames
    past_actions: int = 4  # k_a
    action_horizon: int = 4  # H: actions predicted per call
    horizon_past: int = 0  # of those, before a_t (DP3 / FlowPolicy: T_o - 1 = 1, the horizon is a_{t-1} .. a_{t+2})
    n_action_steps: int = 3  # n_act: executed per call, from a_t on (DP3 and FlowPolicy execute 3 on MetaWorld)
    # shapes of the data (filled from the dataset)
    action_dim: int = 4
    state_dim: int = 9
    num_points: int = 1024  # per cloud; a larger stored cloud is farthest-point subsampled to this (baselines: 512)
    # encoder (spec §1)
    point_dims: tuple[int, ...] = (64, 128, 256)
    point_out: int = 64
    state_dims: tuple[int, ...] = (64, 64)
    token_dim: int = 128  # D_o
    fuse_frame: bool = True  # Linear + LayerNorm over [z_pc, z_s] -> D_o; off: the two features concatenated (DP3)
    time_embedding: bool = True  # time-index embedding added to both branches (train/run.py --time-index none: off)
    time_index: str = "absolute"  # absolute episode step, or "window": steps relative to the window (ablation, spec §6)
    max_episode_steps: int = 1000  # range of the sinusoidal embedding
    # how the frames become the generator's condition: "memory" is STAMP's (pyramid, gated fusion, prior and the
    # conditioning MLP, spec §2-4, each part a switch below); "concat" the baselines' (the T_o tokens concatenated)
    condition: str = "memory"
    # memory pyramid (spec §2)
    use_pyramid: bool = True
    pyramid_variant: str = "algorithm1"  # or "window3"
    attn_heads: int = 4
    # fusion (spec §3) and prior (spec §4)
    use_gating: bool = True
    cond_dim: int = 256  # D_c
    use_action_prior: bool = True
    prior_dim: int = 64  # D_token
    # action generator (spec §5)
    down_dims: tuple[int, ...] = UNET_PRESETS["paper"]
    kernel_size: int = 5
    n_groups: int = 8
    flow_time_embed_dim: int = 128
    # consistency flow matching (spec §6)
    generator: str = "cfm"  # "cfm" or "ddim"
    cfm_segments: int = 2  # K
    cfm_delta_t: float = 0.1  # the diagnosis study's rule 2 (issue #23; docs/results/stamp-diagnosis.md); the spec's 1e-2 learnt least
    cfm_alpha: float = 1e-5
    cfm_eps: float = 1e-2
    # The teacher theta^- of eq. 15: "eval-ema" the evaluation EMA below (power 0.75, max 0.9999), "ema" an EMA of its
    # own with the constant `teacher_decay`, "stopgrad" the online weights without gradient (Consistency-FM's code),
    # "online" the online weights with gradient through both branches (FlowPolicy's code). The default is the
    # diagnosis study's rule 2 (issue #23): online at Δt 0.1 learnt most; eval-ema at the spec's 1e-2 got 2/120.
    teacher: str = "online"
    # "ema" only: a target network's decay as consistency models use one (Song et al. 2023 train with mu up to 0.95);
    # Consistency-FM's own code (losses.py) takes its target under no_grad from the online weights: decay 0, "stopgrad"
    teacher_decay: float = 0.95
    cfm_segment_weights: tuple[float, ...] = ()  # lambda^i of eq. 15, one per segment (by the segment of t); (): uniform
    inpaint_prob: float = 0.0  # hybrid inpainting (spec §6); 0 by the diagnosis's rule 4: at 0.25 it lowered success and MSE
    inference_steps: int = 1  # NFE for cfm; DDIM inference steps for dp3
    # DDIM (dp3)
    ddim_train_steps: int = 100
    # EMA (spec §8)
    ema_power: float = 0.75
    ema_max_decay: float = 0.9999

    @property
    def history_len(self) -> int:
        return self.obs_horizon - 1

    @property
    def frame_dim(self) -> int:
        """Width of one frame's token: D_o, or the two concatenated features without the fuse layer."""
        return self.token_dim if self.fuse_frame else self.point_out + self.state_dims[-1]

    def window_config(self) -> WindowConfig:
        """The training windows this policy learns from."""
        return WindowConfig(self.obs_horizon, self.past_actions, self.action_horizon, horizon_past=self.horizon_past,
                            num_points=self.num_points)

    def validate(self) -> "PolicyConfig":
        if self.policy not in POLICIES:
            raise StampError(f"unknown policy {self.policy!r}; choose one of {', '.join(POLICIES)}")
        if self.preset not in UNET_PRESETS:
            raise StampError(f"unknown preset {self.preset!r}; choose one of {', '.join(UNET_PRESETS)}")
        if self.condition == "memory" and self.use_pyramid:
            L0 = self.history_len
            if L0 < 3 or L0 % 2 == 0:
                raise StampError(f"the memory pyramid needs an odd history L_0 >= 3 (7 -> 5 -> 3 -> 1); got L_0 = {L0} "
                                 f"(obs_horizon {self.obs_horizon}). Use --history 3, 5 or 7.")
        for name, allowed in CHOICES.items():
            if getattr(self, name) not in allowed:
                raise StampError(f"{name} must be {' or '.join(allowed)}, got {getattr(self, name)!r}")
        memory_parts = [name for name in ("use_pyramid", "use_gating", "use_action_prior") if getattr(self, name)]
        if self.condition == "concat" and memory_parts:
            raise StampError(f"{', '.join(memory_parts)} are parts of the memory condition; with condition 'concat' "
                             "(the frames' tokens concatenated) switch them off")
        numbers = {f.name: getattr(self, f.name) for f in fields(self) if "float" in str(f.type)}
        if bad := [f"{n} = {v}" for n, v in numbers.items()
                   if not all(math.isfinite(x) for x in (v if isinstance(v, tuple) else (v,)))]:
            raise StampError(f"{', '.join(bad)}: every number of the policy's config must be finite (nan and inf are none)")
        if small := [f"{n} = {getattr(self, n)}" for n in ("cfm_segments", "ddim_train_steps", "attn_heads", "max_episode_steps")
                     if getattr(self, n) < 1]:
            raise StampError(f"{', '.join(small)}: must be >= 1")
        if not 0.0 < self.cfm_delta_t < 1.0 / self.cfm_segments:  # Δt within a segment: t + Δt must not cross two
            raise StampError(f"cfm_delta_t (--cfm-delta-t) must be in (0, 1/K) = (0, {1.0 / self.cfm_segments:g}) for "
                             f"K = cfm_segments = {self.cfm_segments}, got {self.cfm_delta_t}")
        if not (self.cfm_alpha >= 0.0 and 0.0 <= self.cfm_eps < 1.0):
            raise StampError(f"cfm_alpha must be >= 0 and cfm_eps in [0, 1), got {self.cfm_alpha} and {self.cfm_eps}")
        if not (self.ema_power > 0.0 and 0.0 <= self.ema_max_decay < 1.0):
            raise StampError(f"ema_power must be > 0 and ema_max_decay in [0, 1), got {self.ema_power} and {self.ema_max_decay}")
        if not 0.0 <= self.teacher_decay < 1.0:
            raise StampError(f"teacher_decay (--teacher-decay) must be in [0, 1), got {self.teacher_decay}")
        weights = self.cfm_segment_weights
        if weights and (len(weights) != self.cfm_segments or not all(w >= 0 for w in weights) or not any(weights)):
            raise StampError(f"cfm_segment_weights (--segment-weights) needs {self.cfm_segments} weights >= 0, not all 0, one per "
                             f"segment (K = cfm_segments); got {list(weights)}")
        if not 0 <= self.horizon_past < self.action_horizon:
            raise StampError(f"horizon_past must be in 0..action_horizon-1 ({self.action_horizon - 1}), got {self.horizon_past}")
        future = self.action_horizon - self.horizon_past
        if not 1 <= self.n_action_steps <= future:
            raise StampError(f"n_action_steps (--n-act) must be in 1..{future}, the predicted actions from a_t on "
                             f"(horizon {self.action_horizon}, {self.horizon_past} before a_t); got {self.n_action_steps}")
        if not 0.0 <= self.inpaint_prob <= 1.0:
            raise StampError(f"inpaint_prob must be in [0, 1], got {self.inpaint_prob}")
        if any(d % self.n_groups for d in self.down_dims):
            raise StampError(f"every U-Net width must divide by n_groups={self.n_groups}: {self.down_dims}")
        if self.inference_steps < 1:
            raise StampError("inference_steps must be >= 1")
        if self.num_points < 1:
            raise StampError(f"num_points must be >= 1, got {self.num_points}")
        return self

    def to_dict(self) -> dict[str, Any]:
        return asdict(self)

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> "PolicyConfig":
        names = {f.name for f in fields(cls)}
        unknown = set(d) - names
        if unknown:
            raise StampError(f"config has unknown fields {sorted(unknown)}; was it written by a newer stamp-ms?")
        tuples = {f.name for f in fields(cls) if "tuple" in str(f.type)}
        return cls(**{k: tuple(v) if k in tuples else v for k, v in d.items()}).validate()


# DP3 and FlowPolicy as their repositories train them (spec §7): 2 frames whose per-frame point and state features are
# concatenated, a horizon of 4 from a_{t-1}, 512 points, no time embedding, memory, gating, prior or inpainting.
_BASELINE: dict[str, Any] = dict(obs_horizon=2, past_actions=0, horizon_past=1, num_points=512, fuse_frame=False, condition="concat",
                                 time_embedding=False, use_pyramid=False, use_gating=False, use_action_prior=False,
                                 inpaint_prob=0.0)
POLICY_PRESETS: dict[str, dict[str, Any]] = {
    "stamp": {},
    # compute_loss: both branches are the online model, with grad; Δt as its repository's `delta`, named here so that a
    # change of STAMP's default (the diagnosis study, issue #23) leaves FlowPolicy as its repository trains it
    "flowpolicy": {**_BASELINE, "teacher": "online", "cfm_delta_t": 1e-2},
    # DDIM reads no consistency-FM field; the two STAMP's defaults moved are pinned at their old values so that a DP3
    # config, and with it the resume of a DP3 run from before issue #23's change, stays as it was
    "dp3": {**_BASELINE, "generator": "ddim", "inference_steps": 10, "teacher": "eval-ema", "cfm_delta_t": 1e-2},
}


# STAMP's defaults before the diagnosis study chose today's (issue #23), each with its train/run.py option: a run
# begun at them resumes with these named (Trainer.load says so).
STAMP_DEFAULTS_BEFORE_ISSUE23: dict[str, tuple[Any, str]] = {"teacher": ("eval-ema", "--teacher"), "cfm_delta_t": (1e-2, "--cfm-delta-t"),
                                                              "inpaint_prob": (0.25, "--inpaint-prob")}


def make_config(policy: str = "stamp", preset: str = "paper", **overrides: Any) -> PolicyConfig:
    """The spec's configuration of `policy` at `preset`, then any overrides."""
    if preset not in UNET_PRESETS:
        raise StampError(f"unknown preset {preset!r}; choose one of {', '.join(UNET_PRESETS)}")
    if policy not in POLICY_PRESETS:
        raise StampError(f"unknown policy {policy!r}; choose one of {', '.join(POLICIES)}")
    base = PolicyConfig(policy=policy, preset=preset, down_dims=UNET_PRESETS[preset], **POLICY_PRESETS[policy])
    return replace(base, **overrides).validate()
