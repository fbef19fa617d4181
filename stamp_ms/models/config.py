"""Policy configuration: one dataclass for stamp, flowpolicy and dp3, with presets.

Defaults are stamp-spec.md's; `make_config(policy, preset, **overrides)` is the
only way the rest of the project builds one, and `validate()` fails early with
a message that says what to change.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass, field, fields, replace
from typing import Any

from stamp_ms.errors import StampError

POLICIES = ("stamp", "flowpolicy", "dp3")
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
    action_horizon: int = 4  # H
    n_action_steps: int = 4  # executed per call
    # shapes of the data (filled from the dataset)
    action_dim: int = 4
    state_dim: int = 9
    num_points: int = 1024
    # encoder (spec §1)
    point_dims: tuple[int, ...] = (64, 128, 256)
    point_out: int = 64
    state_dims: tuple[int, ...] = (64, 64)
    token_dim: int = 128  # D_o
    time_embedding: bool = True  # absolute-episode-step embedding added to both branches
    max_episode_steps: int = 1000  # range of the sinusoidal embedding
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
    cfm_delta_t: float = 1e-2
    cfm_alpha: float = 1e-5
    cfm_eps: float = 1e-2
    teacher: str = "ema"  # ema | stopgrad | online
    inpaint_prob: float = 0.25
    inference_steps: int = 1  # NFE for cfm; DDIM inference steps for dp3
    # DDIM (dp3)
    ddim_train_steps: int = 100
    # EMA (spec §8)
    ema_power: float = 0.75
    ema_max_decay: float = 0.9999

    @property
    def history_len(self) -> int:
        return self.obs_horizon - 1

    def validate(self) -> "PolicyConfig":
        if self.policy not in POLICIES:
            raise StampError(f"unknown policy {self.policy!r}; choose one of {', '.join(POLICIES)}")
        if self.preset not in UNET_PRESETS:
            raise StampError(f"unknown preset {self.preset!r}; choose one of {', '.join(UNET_PRESETS)}")
        if self.policy == "stamp" and self.use_pyramid:
            L0 = self.history_len
            if L0 < 3 or L0 % 2 == 0:
                raise StampError(f"the memory pyramid needs an odd history L_0 >= 3 (7 -> 5 -> 3 -> 1); got L_0 = {L0} "
                                 f"(obs_horizon {self.obs_horizon}). Use --history 3, 5 or 7.")
        if self.pyramid_variant not in ("algorithm1", "window3"):
            raise StampError(f"pyramid_variant must be algorithm1 or window3, got {self.pyramid_variant!r}")
        if self.teacher not in ("ema", "stopgrad", "online"):
            raise StampError(f"teacher must be ema, stopgrad or online, got {self.teacher!r}")
        if self.generator not in ("cfm", "ddim"):
            raise StampError(f"generator must be cfm or ddim, got {self.generator!r}")
        if not 1 <= self.n_action_steps <= self.action_horizon:
            raise StampError(f"n_action_steps must be in 1..action_horizon ({self.action_horizon}), got {self.n_action_steps}")
        if any(d % self.n_groups for d in self.down_dims):
            raise StampError(f"every U-Net width must divide by n_groups={self.n_groups}: {self.down_dims}")
        if self.inference_steps < 1:
            raise StampError("inference_steps must be >= 1")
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


def make_config(policy: str = "stamp", preset: str = "paper", **overrides: Any) -> PolicyConfig:
    """The spec's configuration of `policy` at `preset`, then any overrides."""
    if preset not in UNET_PRESETS:
        raise StampError(f"unknown preset {preset!r}; choose one of {', '.join(UNET_PRESETS)}")
    base = PolicyConfig(policy=policy, preset=preset, down_dims=UNET_PRESETS[preset])
    if policy == "dp3":
        base = replace(base, obs_horizon=2, time_embedding=False, use_pyramid=False, use_gating=False,
                       use_action_prior=False, generator="ddim", inference_steps=10)
    elif policy == "flowpolicy":
        base = replace(base, obs_horizon=2, time_embedding=False, use_pyramid=False, use_gating=False,
                       use_action_prior=False)
    return replace(base, **overrides).validate()
