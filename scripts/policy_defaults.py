"""docs/baselines.md from the code's configs: every default of each policy beside its reference repository's value.

  .venv/bin/python scripts/policy_defaults.py           # rewrite docs/baselines.md
  .venv/bin/python scripts/policy_defaults.py --check   # exit 1 if the committed file is not what the code gives

Our values come from `make_config(policy, "paper")` and `TrainConfig`'s defaults; the reference values, each with the
file it is read from, are the ones below (spec §7: a baseline must be its repository's algorithm).
"""

from __future__ import annotations

import argparse
from dataclasses import fields
from pathlib import Path
from typing import Any

from stamp_ms.atomic_files import replace_file
from stamp_ms.cli import DefaultsHelpFormatter, run_main
from stamp_ms.data import MinMaxNormalizer
from stamp_ms.models import POLICIES, PolicyConfig, make_config, make_policy
from train.trainer import TrainConfig

DOC = Path(__file__).resolve().parents[1] / "docs" / "baselines.md"
DP3 = "YanjieZe/3D-Diffusion-Policy", "3D-Diffusion-Policy/diffusion_policy_3d/"
FP = "zql-kk/FlowPolicy", "FlowPolicy/flow_policy_3d/"
SAME = "as DP3"  # FlowPolicy forks DP3: where it keeps DP3's value, in its own copy of the same file

# name (a PolicyConfig or TrainConfig field, or a derived row below) -> (DP3's value, its file; FlowPolicy's, its file)
REFERENCE: dict[str, tuple[str, str, str, str]] = {
    "obs_horizon": ("2 (`n_obs_steps`)", "config/dp3.yaml", SAME, "config/flowpolicy.yaml"),
    "action_horizon": ("4 (`horizon`)", "config/dp3.yaml", SAME, "config/flowpolicy.yaml"),
    "horizon_past": ("1: the horizon starts at the first frame, `start = To - 1`", "policy/dp3.py", SAME,
                     "policy/flowpolicy.py"),
    "n_action_steps": ("3: `action_pred[:, 1:4]`", "config/dp3.yaml", "4 in the yaml, but `action_pred[:, 1:5]` of a "
                       "horizon of 4 holds 3", "config/flowpolicy.yaml, policy/flowpolicy.py"),
    "past_actions": ("none", "policy/dp3.py", SAME, "policy/flowpolicy.py"),
    "num_points": ("512 (`point_cloud` shape)", "config/task/metaworld_*.yaml", SAME, "config/task/metaworld_*.yaml"),
    "point_dims": ("64-128-256, LayerNorm + ReLU (`PointNetEncoderXYZ`)", "model/vision/pointnet_extractor.py", SAME,
                   "model/vision/pointnet_extractor.py"),
    "point_out": ("64 (`encoder_output_dim`), LayerNorm", "config/dp3.yaml", SAME, "config/flowpolicy.yaml"),
    "state_dims": ("64-64 (`state_mlp_size`)", "model/vision/pointnet_extractor.py", SAME,
                   "model/vision/pointnet_extractor.py"),
    "fuse_frame": ("no: `cat([pn_feat, state_feat])`", "model/vision/pointnet_extractor.py", SAME,
                   "model/vision/pointnet_extractor.py"),
    "condition": ("256: `obs_feature_dim * n_obs_steps`", "policy/dp3.py", SAME, "policy/flowpolicy.py"),
    "time_embedding": ("no", "policy/dp3.py", SAME, "policy/flowpolicy.py"),
    "use_pyramid": ("no", "policy/dp3.py", SAME, "policy/flowpolicy.py"),
    "use_gating": ("no", "policy/dp3.py", SAME, "policy/flowpolicy.py"),
    "use_action_prior": ("no", "policy/dp3.py", SAME, "policy/flowpolicy.py"),
    "down_dims": ("512-1024-2048", "config/dp3.yaml", SAME, "config/flowpolicy.yaml"),
    "kernel_size": ("5", "config/dp3.yaml", SAME, "config/flowpolicy.yaml"),
    "n_groups": ("8", "config/dp3.yaml", SAME, "config/flowpolicy.yaml"),
    "flow_time_embed_dim": ("128 (`diffusion_step_embed_dim`)", "config/dp3.yaml", SAME, "config/flowpolicy.yaml"),
    "generator": ("DDIM, `prediction_type: sample`, `squaredcos_cap_v2`, `clip_sample`", "config/dp3.yaml",
                  "consistency flow matching", "policy/flowpolicy.py"),
    "ddim_train_steps": ("100 (`num_train_timesteps`)", "config/dp3.yaml", "", ""),
    "inference_steps": ("10 (`num_inference_steps`)", "config/dp3.yaml", "1 (`num_inference_step`)", "policy/flowpolicy.py"),
    "cfm_segments": ("", "", "2 (`num_segments`)", "policy/flowpolicy.py"),
    "cfm_delta_t": ("", "", "0.01 (`delta`)", "policy/flowpolicy.py"),
    "cfm_alpha": ("", "", "1e-05 (`alpha`)", "policy/flowpolicy.py"),
    "cfm_eps": ("", "", "0.01 (`eps`)", "policy/flowpolicy.py"),
    "teacher": ("", "", "online: `vt` and `vr` both from `self.model`, with gradient", "policy/flowpolicy.py"),
    "inpaint_prob": ("", "", "0: the condition mask is all False with `obs_as_global_cond`", "policy/flowpolicy.py"),
    "ema_power": ("0.75", "config/dp3.yaml", SAME, "config/flowpolicy.yaml"),
    "ema_max_decay": ("0.9999", "config/dp3.yaml", SAME, "config/flowpolicy.yaml"),
    "normalisers": ("min/max (`limits`): action, agent_pos, point_cloud", "dataset/metaworld_dataset.py", SAME,
                    "dataset/metaworld_dataset.py"),
    "lr": ("0.0001", "config/dp3.yaml", SAME, "config/flowpolicy.yaml"),
    "betas": ("0.95, 0.999", "config/dp3.yaml", SAME, "config/flowpolicy.yaml"),
    "weight_decay": ("1e-06", "config/dp3.yaml", SAME, "config/flowpolicy.yaml"),
    "warmup_steps": ("500 (`lr_warmup_steps`), cosine", "config/dp3.yaml", SAME, "config/flowpolicy.yaml"),
    "epochs": ("3000", "config/dp3.yaml", SAME, "config/flowpolicy.yaml"),
    "batch_size": ("128", "config/dp3.yaml", SAME, "config/flowpolicy.yaml"),
    "stretch": ("1: 128 independent windows (`shuffle: True`)", "config/dp3.yaml", SAME, "config/flowpolicy.yaml"),
    "grad_clip": ("none: no `clip_grad_norm_`", "train.py", "none: `max_grad_norm: 1.0` is never read",
                  "train.py, config/flowpolicy.yaml"),
    "bf16": ("no: fp32, no autocast", "train.py", SAME, "train.py"),
    "eval_every": ("200 (`rollout_every`)", "config/dp3.yaml", SAME, "config/flowpolicy.yaml"),
}
DERIVED = {  # rows that are not one field
    "condition": lambda c: c.cond_dim if c.condition == "memory" else c.obs_horizon * c.frame_dim,
    "normalisers": lambda c: "min/max: " + ", ".join(  # the policy's own normaliser modules (a tiny one: same modules)
        n for n, m in make_policy(make_config(c.policy, "tiny")).named_children() if isinstance(m, MinMaxNormalizer)),
}
LABELS = {"condition": "condition width", "normalisers": "normalisers (fitted on the training set, in the checkpoint)"}
NOTES = """\
## Where a baseline still differs from its repository

- FlowPolicy's consistency target at a segment end (`boundary = 1`): it takes the true point
  only when r reaches 1, and extrapolates `x_r + (s - r) v_r` when r has passed the first
  segment's end. Ours, for flowpolicy and stamp alike, takes the true point whenever r reaches
  the segment end (spec §6). Away from segment ends the two losses are equal (tested).
- FlowPolicy's one-step sampler evaluates the network at t = ε and steps by 1; ours steps by
  1 − ε (spec §6, eq. 14).
- FlowPolicy's dataset pads `n_action_steps - 1 = 3` steps after an episode (its yaml's
  n_action_steps of 4), which adds one window per episode; DP3 and we have one window per step.
- Batches: DP3 and FlowPolicy draw 128 independent windows; we draw stretches of `stretch`
  consecutive windows (the row above) that encode their shared frames once. At the same steps,
  stretches of 4 learned as well as independent windows within noise and stretches of 16 did
  not (docs/stretch-study.md); `--stretch 1` is DP3's sampling.
- MetaWorld crop: like DP3's, ours drops the table and the floor, but it is our own box; its
  points on objects and gripper, before and after, are in docs/metaworld-crop.md.
"""


def ours(cfg: PolicyConfig, train: TrainConfig, name: str) -> str:
    if name in DERIVED:
        value = DERIVED[name](cfg)
    elif not applies(cfg, name):
        return "–"
    else:
        value = getattr(cfg if hasattr(cfg, name) else train, name)
    return f"`{fmt(value)}`"


def applies(cfg: PolicyConfig, name: str) -> bool:
    """Whether the field changes what this policy computes."""
    cfm = {f.name for f in fields(PolicyConfig) if f.name.startswith("cfm_")} | {"teacher", "inpaint_prob"}
    if name in cfm:
        return cfg.generator == "cfm"
    if name == "ddim_train_steps":
        return cfg.generator == "ddim"
    if name == "past_actions":
        return cfg.use_action_prior
    return True


def fmt(v: Any) -> str:
    if isinstance(v, bool):
        return "yes" if v else "no"
    if v is None:
        return "none"
    if isinstance(v, tuple):
        return "-".join(map(fmt, v)) if all(isinstance(x, int) for x in v) else ", ".join(map(fmt, v))
    if isinstance(v, float):
        return f"{v:g}"
    return str(v)


def render() -> str:
    configs = {p: make_config(p, "paper") for p in POLICIES}
    train = TrainConfig(data="", out="")
    rows = ["| setting | `dp3` | DP3 | `flowpolicy` | FlowPolicy | `stamp` |", "| --- | --- | --- | --- | --- | --- |"]
    for name, (dp3_value, dp3_file, fp_value, fp_file) in REFERENCE.items():
        ref = lambda value, file: f"{value}; `{file}`" if file else "–"
        fp = ref(dp3_value if fp_value == SAME else fp_value, fp_file)
        label = LABELS.get(name, f"`{name}`")
        rows.append(f"| {label} | {ours(configs['dp3'], train, name)} | {ref(dp3_value, dp3_file)} | "
                    f"{ours(configs['flowpolicy'], train, name)} | {fp} | {ours(configs['stamp'], train, name)} |")
    return f"""# Baselines and every default, beside the reference repositories

Generated by `scripts/policy_defaults.py` from the code's configs (`make_config(policy, "paper")`
and `TrainConfig`); do not edit it by hand: rerun the script (a test checks that this file is
what the code gives). Reference files are under `{DP3[1]}` of `{DP3[0]}` (DP3) and
`{FP[1]}` of `{FP[0]}` (FlowPolicy). `–`: the setting does not apply to that policy.
Our field names are `PolicyConfig`'s and `TrainConfig`'s; `train/run.py` sets the
training ones (`--lr`, `--grad-clip`, `--bf16`, ...).

{chr(10).join(rows)}

{NOTES}"""


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0], formatter_class=DefaultsHelpFormatter,
                                epilog=__doc__.split("\n\n", 1)[1])
    p.add_argument("--check", action="store_true", help="exit 1 if docs/baselines.md is not current")
    return p


def main() -> int:
    args = build_parser().parse_args()
    text = render()
    if args.check:
        current = DOC.exists() and DOC.read_text(encoding="utf-8") == text
        print(f"{DOC} is {'current' if current else 'out of date: run scripts/policy_defaults.py'}")
        return 0 if current else 1
    replace_file(DOC, text.encode("utf-8"))
    print(f"wrote {DOC}")
    return 0


if __name__ == "__main__":
    run_main(main)
