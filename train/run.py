"""Train STAMP, FlowPolicy or DP3 on a stamp-ms HDF5 dataset.

  python train/run.py --data data/metaworld/assembly.h5 --policy stamp --preset small --epochs 100 --out runs/assembly
  torchrun --nproc-per-node 4 train/run.py --data ... --device cuda        # DistributedDataParallel

Writes to --out: latest.pt and best.pt (weights, EMA weights, optimiser and
scheduler state, normalisers, both configs, the dataset's metadata),
metrics.jsonl and TensorBoard logs under tb/, learning_curve.png. --resume
continues latest.pt exactly where it stopped.

Every --eval-every epochs the EMA policy is evaluated: held-out action error
on mask/valid and --rollout-episodes episodes in the dataset's own task
(success rate, episode length; best.pt keeps the best success rate). At the
end results.json gives the paper-style number (mean of the best 5 rollout
evaluations) beside a large-sample number of the final EMA weights
(--final-episodes), each with its episode count, and videos/ one rollout video.
"""

from __future__ import annotations

if __name__ == "__main__":  # first, before torch: the program restarts on tcmalloc (stamp_ms/cpu_allocator.py says why)
    from stamp_ms.cpu_allocator import run_on_tcmalloc

    run_on_tcmalloc()

import argparse
import json
import os
import sys
from dataclasses import fields
from pathlib import Path
from typing import Any, Callable

from stamp_ms.atomic_files import write_failure, write_json_atomic
from stamp_ms.checkpoint import checkpoint_dataset
from stamp_ms.cli import (
    DefaultsHelpFormatter,
    Real,
    device,
    episode_count_or_none,
    fraction,
    input_file,
    non_negative_float,
    non_negative_int,
    output_dir,
    positive_float,
    positive_int,
    probability,
    run_main,
    seed,
)
from stamp_ms.cpu_allocator import malloc_in_use
from stamp_ms.data import read_info
from stamp_ms.errors import StampError
from stamp_ms.models import POLICIES, UNET_PRESETS, Policy, PolicyConfig, make_config
from stamp_ms.models.config import CHOICES
from stamp_ms.output_lock import exclusive_output
from train.rollout.evaluation import RolloutEvaluator, VideoWriteError, format_table, rollout_spec
from train.trainer import TrainConfig, Trainer

_STAMP = make_config("stamp")
STAMP_TIME_INDEX = _STAMP.time_index if _STAMP.time_embedding else "none"  # --time-index's default: STAMP's own


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="train/run.py", description=__doc__.split("\n\n")[0],
                                formatter_class=DefaultsHelpFormatter)
    p.add_argument("--data", type=input_file, required=True, help="stamp-ms .h5 dataset (trains on mask/train, evaluates on mask/valid)")
    p.add_argument("--policy", choices=POLICIES, default="stamp", help="STAMP or a baseline (docs/baselines.md)")
    p.add_argument("--preset", choices=list(UNET_PRESETS), default="paper", help="U-Net size: paper 512/1024/2048, small 128/256/384, tiny 32/64/128")
    p.add_argument("--epochs", type=positive_int, default=3000, help="passes over the training windows")
    p.add_argument("--steps", type=positive_int, help="optimiser steps (overrides --epochs)")
    p.add_argument("--batch-size", type=positive_int, default=128, help="windows per global batch (split over torchrun processes)")
    p.add_argument("--stretch", type=positive_int, default=TrainConfig.stretch,
                   help="consecutive windows per stretch; their frames are encoded once (1: independent windows, as DP3; docs/stretch-study.md)")
    p.add_argument("--lr", type=positive_float, default=1e-4, help="AdamW learning rate after the warm-up (cosine decay to 0)")
    p.add_argument("--warmup-steps", type=non_negative_int, default=500, help="linear learning-rate warm-up before the cosine decay")
    p.add_argument("--seed", type=seed, default=0, help="seeds the weights, the batch order, the noise and the rollouts")
    p.add_argument("--out", type=output_dir, default=Path("runs/train"), help="run folder: checkpoints, metrics.jsonl, tb/, results.json, videos/")
    p.add_argument("--resume", action="store_true", help="continue from OUT/latest.pt")
    p.add_argument("--device", type=device, default="cpu", help="cpu or cuda")
    p.add_argument("--workers", type=non_negative_int, default=0, help="DataLoader worker processes")
    p.add_argument("--save-every", type=positive_int, default=1000,
                   help="steps between latest.pt writes (also written at every evaluation and at the end)")
    p.add_argument("--save-minutes", type=non_negative_float, default=10.0,
                   help="also write latest.pt at the first epoch end this many minutes after the last write (0: every epoch end)")
    p.add_argument("--eval-every", type=non_negative_int, default=200, help="epochs between evaluations (0: only at the end)")
    p.add_argument("--wandb", action="store_true", help="also log the scalars to Weights & Biases (pip install 'stamp-ms[wandb]'; "
                   "WANDB_MODE=offline logs without an account)")
    p.add_argument("--wandb-project", default="stamp-ms", help="W&B project (with --wandb)")
    r = p.add_argument_group("rollout evaluation (DP3 / FlowPolicy protocol)")
    r.add_argument("--rollout-episodes", type=episode_count_or_none, help="episodes per evaluation (default 20 where the dataset says how to rebuild "
                   "its environment, as collect.py's files do; 0: held-out action error only)")
    r.add_argument("--rollout-envs", type=positive_int, default=min(8, os.cpu_count() or 1), help="environment worker processes")
    r.add_argument("--final-episodes", type=episode_count_or_none, help="episodes of the final EMA weights for results.json (default 100 as above; 0: none)")
    r.add_argument("--video-episodes", type=episode_count_or_none, default=1, help="videos of the final evaluation's first episodes, in OUT/videos")
    a = p.add_argument_group("model and ablations (paper Tables III, IV)")
    a.add_argument("--history", type=positive_int, default=7, help="L_0 history frames (3, 5 or 7); stamp only")
    a.add_argument("--no-pyramid", action="store_true", help="no memory pyramid: only the newest history token")
    a.add_argument("--no-gating", action="store_true", help="fuse read-outs without the gate (f = r)")
    a.add_argument("--no-action-prior", action="store_true", help="no GRU over past actions")
    a.add_argument("--pyramid-variant", choices=["algorithm1", "window3"], default="algorithm1", help="the memory pyramid's update: the paper's Algorithm 1 or the 3-frame window variant")
    a.add_argument("--time-index", choices=["absolute", "window", "none"], default=STAMP_TIME_INDEX,
                   help="stamp: the frames' time embedding indexes the episode step, or the step within the window; none: "
                   f"no time embedding, as the baselines (default {STAMP_TIME_INDEX})")
    a.add_argument("--teacher", choices=CHOICES["teacher"], help=f"stamp: consistency-FM teacher θ⁻ (default {_STAMP.teacher}; "
                   "eval-ema: the evaluation EMA; ema: an EMA of its own with --teacher-decay; stopgrad: the online weights "
                   "without gradient, as Consistency-FM; online: with gradient, as FlowPolicy trains)")
    a.add_argument("--teacher-decay", type=fraction, help=f"stamp, --teacher ema: the teacher EMA's constant decay "
                   f"(default {_STAMP.teacher_decay})")
    a.add_argument("--inpaint-prob", type=probability, help=f"stamp: probability that a training sample reveals a prefix "
                   f"of its future actions (default {_STAMP.inpaint_prob}; 0: no inpainting, as the baselines)")
    a.add_argument("--segment-weights", type=non_negative_float, nargs="+", metavar="W",
                   help="stamp: λ^i of eq. 15, one weight per consistency-FM segment (default: uniform)")
    a.add_argument("--policy-set", nargs="+", action="extend", default=[], metavar="FIELD=VALUE",
                   help="set any PolicyConfig field (stamp_ms/models/config.py), e.g. condition=concat num_points=512 "
                   "fuse_frame=false; applied last, on any policy (the diagnosis study's ladder uses it)")
    a.add_argument("--cfm-delta-t", type=Real(0.0, 0.5, low_open=True, high_open=True), help=f"consistency-FM time step Δt (default: stamp {_STAMP.cfm_delta_t:g}, "
                   f"flowpolicy {make_config('flowpolicy').cfm_delta_t:g} as its repository)")
    a.add_argument("--inference-steps", type=positive_int, help=f"NFE for flow policies (default {_STAMP.inference_steps}), "
                   f"DDIM steps for dp3 (default {make_config('dp3').inference_steps})")
    a.add_argument("--n-act", type=positive_int, help=f"actions executed per policy call, from a_t on (default "
                   f"{_STAMP.n_action_steps} for every policy, as DP3 and FlowPolicy on MetaWorld)")
    o = p.add_argument_group("optimisation (DP3 / FlowPolicy: fp32, no clipping)")
    o.add_argument("--grad-clip", type=positive_float, help="clip the gradient norm to this (default: no clipping)")
    o.add_argument("--bf16", action="store_true", help="bf16 autocast (the consistency loss is still formed in fp32)")
    return p


def policy_config(args: argparse.Namespace) -> PolicyConfig:
    """The policy's preset (docs/baselines.md) with the options given; STAMP's ablations refused for the baselines."""
    overrides: dict[str, Any] = {}
    stamp_only = {"inpaint_prob": args.inpaint_prob, "teacher_decay": args.teacher_decay,
                  "cfm_segment_weights": tuple(args.segment_weights) if args.segment_weights else None}
    if args.policy == "stamp":
        overrides.update(obs_horizon=args.history + 1, use_pyramid=not args.no_pyramid, use_gating=not args.no_gating,
                         use_action_prior=not args.no_action_prior, pyramid_variant=args.pyramid_variant,
                         **({"time_embedding": False} if args.time_index == "none" else {"time_index": args.time_index}),
                         **{k: v for k, v in stamp_only.items() if v is not None})
        if args.teacher:
            overrides["teacher"] = args.teacher
    elif (args.history != 7 or args.no_pyramid or args.no_gating or args.no_action_prior or args.teacher
          or args.time_index != STAMP_TIME_INDEX or any(v is not None for v in stamp_only.values())):
        raise StampError(f"--history/--no-pyramid/--no-gating/--no-action-prior/--teacher/--teacher-decay/--time-index/"
                         f"--inpaint-prob/--segment-weights are STAMP ablations; {args.policy} trains as its own repository "
                         "does (docs/baselines.md); --policy-set changes any field of any policy")
    if args.inference_steps:
        overrides["inference_steps"] = args.inference_steps
    if args.n_act:
        overrides["n_action_steps"] = args.n_act
    if args.cfm_delta_t is not None:
        overrides["cfm_delta_t"] = args.cfm_delta_t
    overrides.update(parse_field_settings(args.policy_set))
    return make_config(args.policy, args.preset, **overrides)


def parse_field_settings(items: list[str]) -> dict[str, Any]:
    """--policy-set FIELD=VALUE ... -> PolicyConfig overrides, each value read as its field's type
    (true/false, a number, a comma-separated tuple)."""
    types = {f.name: str(f.type) for f in fields(PolicyConfig)}
    out: dict[str, Any] = {}
    for item in items:
        name, sep, text = item.partition("=")
        if not sep or name not in types or name == "policy":
            known = ", ".join(n for n in types if n != "policy")
            raise StampError(f"--policy-set {item!r}: expected FIELD=VALUE with FIELD one of {known}")
        kind = types[name]
        try:
            if kind == "bool":
                if text.lower() not in ("true", "false", "1", "0"):
                    raise ValueError(text)
                value: Any = text.lower() in ("true", "1")
            elif "tuple" in kind:
                element = int if "int" in kind else float
                value = tuple(element(x) for x in text.split(",") if x)
            else:
                value = {"int": int, "float": float}.get(kind, str)(text)
        except ValueError:
            raise StampError(f"--policy-set {item!r}: {name} takes a {kind} value, got {text!r}") from None
        out[name] = value
    return out


def main() -> int:
    args = build_parser().parse_args()
    pcfg = policy_config(args)
    if args.grad_clip is not None and not args.grad_clip > 0:
        raise StampError(f"--grad-clip must be > 0, got {args.grad_clip} (leave it out for no clipping)")
    tcfg = TrainConfig(data=str(args.data), out=str(args.out), epochs=args.epochs, steps=args.steps, batch_size=args.batch_size,
                       stretch=args.stretch, lr=args.lr, warmup_steps=args.warmup_steps, grad_clip=args.grad_clip, bf16=args.bf16,
                       seed=args.seed, device=args.device, num_workers=args.workers, save_every=args.save_every, save_minutes=args.save_minutes,
                       eval_every=args.eval_every, wandb_project=args.wandb_project if args.wandb else None)
    if int(os.environ.get("RANK", 0)) == 0:  # one writer per --out: a second training into it refuses at once
        with exclusive_output(args.out, "a training run"):
            return train(args, tcfg, pcfg)
    return train(args, tcfg, pcfg)


def train(args: argparse.Namespace, tcfg: TrainConfig, pcfg: PolicyConfig) -> int:
    latest = args.out / "latest.pt"
    if latest.exists() and not args.resume:
        raise StampError(f"{latest} exists; pass --resume to continue it, or choose another --out (nothing was overwritten)")
    if not latest.exists() and (args.out / "results.json").exists():
        # a finished run's outputs (its latest.pt deleted to save space): a new run would leave them beside its own. A
        # best.pt alone is no such proof: a run killed between best.pt and latest.pt leaves one, and its retry must go on
        done = [n for n in ("best.pt", "results.json") if (args.out / n).exists()]
        raise StampError(f"{args.out} holds {' and '.join(done)} of an earlier run but no latest.pt to resume: a new run there "
                         f"would mix the two. Choose another --out, or delete {', '.join(done)} first (nothing was changed)")
    evaluator = make_evaluator(args) if int(os.environ.get("RANK", 0)) == 0 else None
    try:
        trainer = Trainer(tcfg, pcfg, rollout_hook=rollout_hook(evaluator, args))
        if args.resume:
            if not latest.exists():
                raise StampError(f"--resume: {latest} does not exist")
            trainer.load(latest)
            if trainer.state.step > trainer.total_steps:  # results.json would report more steps than asked
                raise StampError(f"--resume: {latest} is at step {trainer.state.step}, past the {trainer.total_steps} steps "
                                 "these options train; give --steps (or --epochs) at least that to continue or finish it, "
                                 "or another --out (nothing was changed)")
        state = trainer.train()
        if trainer.rank == 0:
            last = state.history[-1] if state.history else {}
            print(f"trained {trainer.pcfg.policy}/{trainer.pcfg.preset} for {state.step} steps ({state.epoch} epochs); "
                  f"last evaluation {json.dumps(last)}; checkpoints in {args.out}")
            write_results(trainer, evaluator, args)
    finally:
        if evaluator is not None:
            evaluator.close()
    return 0


def rollout_hook(evaluator: RolloutEvaluator | None, args: argparse.Namespace) -> Callable[[Policy, int], dict[str, float]] | None:
    """Training's rollouts at each evaluation (--rollout-episodes), or None without them."""
    if evaluator is None or not args.rollout_episodes:
        return None

    def rollouts(policy: Policy, epoch: int) -> dict[str, float]:
        res = evaluator.run(policy, args.rollout_episodes, args.seed, desc=f"rollouts (epoch {epoch})")
        return {"success_rate": res.success_rate, "mean_episode_length": res.summary()["mean_episode_length"]}
    return rollouts


def make_evaluator(args: argparse.Namespace) -> RolloutEvaluator | None:
    """Worker envs for the rollouts, built before training so that a dataset that cannot be rolled out fails
    (rollouts asked for) or says so (the defaults) before any time is spent."""
    asked = bool(args.rollout_episodes or args.final_episodes)  # a non-zero count given on the command line
    args.rollout_episodes = 20 if args.rollout_episodes is None else args.rollout_episodes
    args.final_episodes = 100 if args.final_episodes is None else args.final_episodes
    if not (args.rollout_episodes or args.final_episodes):
        return None
    info = read_info(args.data)  # a missing or corrupt file is an error of its own
    try:
        spec = rollout_spec({"dataset": checkpoint_dataset(info)}, str(args.data))
    except StampError as e:
        if asked:
            raise
        print(f"note: no rollout evaluation ({e}); training evaluates the held-out action error only. "
              "Pass --rollout-episodes 0 --final-episodes 0 to silence this.", file=sys.stderr)
        args.rollout_episodes = args.final_episodes = 0
        return None
    return RolloutEvaluator(spec, min(args.rollout_envs, max(args.rollout_episodes, args.final_episodes)), args.device)


def write_results(trainer: Trainer, evaluator: RolloutEvaluator | None, args: argparse.Namespace) -> None:
    """results.json: the held-out action error along training, and with rollouts the paper-style best-5 mean beside a
    large-sample number of the final EMA weights."""
    evals = [h for h in trainer.state.history if "success_rate" in h]
    best = sorted(evals, key=lambda h: h["success_rate"], reverse=True)[:5]
    results = {"policy": trainer.pcfg.policy, "preset": trainer.pcfg.preset, "suite": trainer.info.suite, "task": trainer.info.task,
               "seed": args.seed, "steps": trainer.state.step, "epochs": trainer.state.epoch,
               "malloc": malloc_in_use(),
               "held_out": [{"step": h["step"], "epoch": h["epoch"], "val_action_mse": h["val_action_mse"]}
                            for h in trainer.state.history if "val_action_mse" in h]}
    if evals:
        results["paper_style"] = {
            "success_rate": sum(h["success_rate"] for h in best) / len(best),
            "definition": f"mean of the best {len(best)} of {len(evals)} evaluations during training (EMA weights); optimistic",
            "episodes_per_evaluation": args.rollout_episodes, "evaluations": len(evals),
            "best": [{"step": h["step"], "epoch": h["epoch"], "success_rate": h["success_rate"]} for h in best]}
    if evaluator is not None and args.final_episodes:
        res = evaluator.run(trainer.ema.model, args.final_episodes, args.seed, record=range(args.video_episodes), desc="final evaluation")
        summary = res.summary()
        try:
            videos = evaluator.write_videos(res, args.out / "videos")
        except VideoWriteError as e:  # the numbers still go into results.json
            print(f"warning: {e}", file=sys.stderr)
            videos = []
        results["final_ema"] = {
            "success_rate": summary["success_rate"], "episodes": summary["episodes"], "successes": summary["successes"],
            "mean_episode_length": summary["mean_episode_length"], "latency_ms": summary["latency_ms"],
            "definition": f"final EMA weights (latest.pt, step {trainer.state.step}), {summary['episodes']} evaluation episodes",
            "videos": [str(v) for v in videos], "per_episode": summary["per_episode"]}
        print(format_table(summary, f"final EMA weights on {evaluator.spec.suite}/{evaluator.spec.task}"))
    try:
        out = write_json_atomic(args.out / "results.json", results)
    except OSError as e:
        raise StampError(write_failure(args.out / "results.json", e, f"the checkpoints are complete (latest.pt, step {trainer.state.step})",
                                       f"get the final numbers with `python train/eval.py --ckpt {args.out / 'latest.pt'} "
                                       f"--episodes {args.final_episodes or 100} --json {args.out / 'eval.json'}`")) from e
    if "paper_style" in results:
        print(f"paper-style (best {len(best)} of {len(evals)} evaluations x {args.rollout_episodes} episodes): "
              f"{results['paper_style']['success_rate']:.3f}")
    print(f"results: {out}")


if __name__ == "__main__":
    run_main(main)
