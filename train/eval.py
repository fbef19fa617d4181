"""Evaluate a checkpoint in its own task: success rate, episode length, per-call latency, videos.

  python train/eval.py --ckpt runs/button/latest.pt --episodes 100 --num-envs 8 --seed 0 --video runs/button/videos --json runs/button/eval.json

Suite, task, camera, crop box and episode length come from the checkpoint's
dataset metadata. Environments run in worker processes (gymnasium
AsyncVectorEnv, one simulator and renderer each), or, for ManiSkill on a CUDA
machine, as one GPU-simulated ManiSkill env with --num-envs parallel scenes;
the policy acts for all of them in one batched call. An episode succeeds if
its success flag is ever true ("success_once"); MetaWorld episodes then end,
ManiSkill episodes run to their step limit and also report "success_at_end".
One --seed gives the same episodes whatever --num-envs is. A worker process
that dies is restarted and its episodes rerun from their seeds.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

from stamp_ms.atomic_files import write_failure, write_json_atomic
from stamp_ms.checkpoint import policy_from_checkpoint
from stamp_ms.cli import (
    DefaultsHelpFormatter,
    device,
    episode_count,
    input_file,
    output_dir,
    output_file,
    positive_int,
    run_main,
    seed,
)
from stamp_ms.errors import StampError
from train.rollout.evaluation import RolloutEvaluator, VideoWriteError, format_table, rollout_spec, runs_to_limit
from train.rollout.runner import EvaluationAborted


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="train/eval.py", description=__doc__.split("\n\n")[0],
                                formatter_class=DefaultsHelpFormatter)
    p.add_argument("--ckpt", type=input_file, required=True, help="latest.pt or best.pt written by train/run.py")
    p.add_argument("--episodes", type=episode_count, default=100, help="episodes to run, each from its own seed")
    p.add_argument("--num-envs", type=positive_int, default=8, help="parallel environments (capped at --episodes)")
    p.add_argument("--sim", choices=("auto", "workers", "gpu"), default="auto",
                   help="workers: one process per env; gpu: ManiSkill's GPU simulation (needs CUDA); auto: gpu for ManiSkill with --device cuda")
    p.add_argument("--seed", type=seed, default=0, help="selects the evaluation episodes (never the demos' variations)")
    p.add_argument("--video", type=output_dir, help="write MP4s (camera | point cloud) of the first --video-episodes episodes here")
    p.add_argument("--video-episodes", type=episode_count, default=1, help="with --video: how many of the first episodes to record")
    p.add_argument("--json", type=output_file, help="write the report here (success_rate, episodes, mean_episode_length, latency_ms, ...)")
    p.add_argument("--device", type=device, default="cpu", help="cpu or cuda[:K] (policy inference)")
    p.add_argument("--max-steps", type=positive_int,
                   help="episode length (default: MetaWorld the dataset's budget; ManiSkill max(registered limit, 1.5 x mean demo length))")
    p.add_argument("--no-ema", action="store_true", help="use the raw weights instead of the EMA weights")
    p.add_argument("--full-episodes", action="store_true",
                   help="run every episode to its last step instead of ending at success (always so for ManiSkill)")
    p.add_argument("--no-streaming", action="store_true", help="stamp: recompute the whole window every step (slower; same actions)")
    p.add_argument("--quiet", action="store_true", help="no progress bar")
    return p


REPORT_MAX_BYTES = 64 << 20  # far above a report of thousands of episodes, far below a checkpoint of the paper preset


def check_report_target(report: Path, ckpt: Path) -> None:
    """--json replaces only an earlier report of this command: never the checkpoint it reads, a dataset, a training's
    results.json or any other file (refused before the evaluation, which takes minutes)."""
    if not report.exists():
        return
    if report.is_dir():
        raise StampError(f"--json {report} is a folder; give a file name")
    if report.samefile(ckpt):
        raise StampError(f"--json {report} is the checkpoint --ckpt reads; give the report another name (nothing was written)")
    try:
        old = json.loads(report.read_bytes()) if report.stat().st_size <= REPORT_MAX_BYTES else None
    except (OSError, ValueError):
        old = None
    if not (isinstance(old, dict) and "success_rate" in old and "episodes" in old):  # also reports from before "complete"
        raise StampError(f"--json {report} exists and is not a report of train/eval.py; it was left as it is: give another "
                         "path, or delete it first")


def main() -> int:
    args = build_parser().parse_args()
    if args.json:
        check_report_target(args.json, args.ckpt)
    policy, ck = policy_from_checkpoint(args.ckpt, use_ema=not args.no_ema)
    spec = rollout_spec(ck, str(args.ckpt), args.max_steps)
    if args.video:
        try:  # made now, not after the evaluation: a folder that cannot be made would lose the numbers
            args.video.mkdir(parents=True, exist_ok=True)
        except OSError as e:
            raise StampError(f"--video {args.video} cannot be made ({e.strerror or e}): give a folder that can be written; "
                             "nothing was run") from None
    num_envs = min(args.num_envs, args.episodes)
    record = range(args.video_episodes) if args.video else ()
    full = args.full_episodes or runs_to_limit(spec)
    meta = {"checkpoint": str(args.ckpt), "weights": "raw" if args.no_ema else "ema", "suite": spec.suite, "task": spec.task,
            "max_steps": spec.max_steps, "episode_end": "step limit" if full else "first success or step limit", "seed": args.seed,
            "policy": policy.cfg.policy, "preset": policy.cfg.preset, "device": args.device,
            "streaming": policy.uses_memory and not args.no_streaming, "command": " ".join([sys.executable, *sys.argv])}
    with RolloutEvaluator(spec, num_envs, args.device, sim=args.sim) as ev:
        try:
            result = ev.run(policy, args.episodes, args.seed, record=record, stop_on_success=not full,
                            streaming=not args.no_streaming, progress=not args.quiet)
        except EvaluationAborted as e:
            if args.json:  # keep what finished: the report says it is partial
                write_json_atomic(args.json, {**e.partial.summary(), **meta, "complete": False, "error": str(e)})
                raise StampError(f"{e}\nThe {len(e.partial.episodes)} finished episodes are in {args.json} (\"complete\": false).") from e
            raise
        videos, video_error = [], None
        if args.video:
            try:
                videos = ev.write_videos(result, args.video)
            except VideoWriteError as e:  # said after the table and the report, which keep the numbers
                video_error = e
    summary = result.summary()
    report = {**summary, **meta, "complete": True, "videos": [str(v) for v in videos]}
    print(format_table(summary, f"{policy.cfg.policy}/{policy.cfg.preset} on {spec.suite}/{spec.task}, seed {args.seed}, "
                                f"{'EMA' if not args.no_ema else 'raw'} weights of {args.ckpt}"))
    for v in videos:
        print(f"  video: {v}")
    if args.json:
        try:
            write_json_atomic(args.json, report)
        except OSError as e:
            raise StampError(write_failure(args.json, e, "the table above holds the results", "run the same command again")) from e
        print(f"  report: {args.json}")
    if video_error is not None:
        raise StampError(f"{video_error} (the results are in the table above{' and ' + str(args.json) if args.json else ''})")
    return 0


if __name__ == "__main__":
    run_main(main)
