"""Evaluate a checkpoint in its own task: success rate, episode length, per-call latency, videos.

  python train/eval.py --ckpt runs/button/latest.pt --episodes 100 --num-envs 8 --seed 0 --video runs/button/videos --json runs/button/eval.json

Suite, task, camera, crop box and episode length come from the checkpoint's
dataset metadata. Environments run in worker processes (gymnasium
AsyncVectorEnv, one simulator and renderer each); the policy acts for all of
them in one batched call. An episode succeeds if info["success"] is ever true
(it then ends); one --seed gives the same episodes whatever --num-envs is.
"""

from __future__ import annotations

import os
import sys

if sys.path and os.path.abspath(sys.path[0]) == os.path.dirname(os.path.abspath(__file__)):
    sys.path.pop(0)  # keep train/ from shadowing installed packages

import argparse  # noqa: E402
from pathlib import Path  # noqa: E402

from stamp_ms.atomic_files import write_json_atomic  # noqa: E402
from stamp_ms.cli import positive_int, require_device, run_main  # noqa: E402
from stamp_ms.errors import StampError  # noqa: E402
from train.evaluation import RolloutEvaluator, format_table, rollout_spec  # noqa: E402
from train.trainer import policy_from_checkpoint  # noqa: E402


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="train/eval.py", description=__doc__.split("\n\n")[0],
                                formatter_class=argparse.ArgumentDefaultsHelpFormatter)
    p.add_argument("--ckpt", type=Path, required=True, help="latest.pt or best.pt written by train/run.py")
    p.add_argument("--episodes", type=positive_int, default=100)
    p.add_argument("--num-envs", type=positive_int, default=8, help="environment worker processes (capped at --episodes)")
    p.add_argument("--seed", type=int, default=0, help="selects the evaluation episodes (never the demos' variations)")
    p.add_argument("--video", type=Path, help="write MP4s (camera | point cloud) of the first --video-episodes episodes here")
    p.add_argument("--video-episodes", type=positive_int, default=1)
    p.add_argument("--json", type=Path, help="write the report here (success_rate, episodes, mean_episode_length, latency_ms, ...)")
    p.add_argument("--device", default="cpu", help="cpu or cuda (policy inference)")
    p.add_argument("--max-steps", type=positive_int, help="episode length (default: the dataset's)")
    p.add_argument("--no-ema", action="store_true", help="use the raw weights instead of the EMA weights")
    p.add_argument("--full-episodes", action="store_true", help="run every episode to its last step instead of ending at success")
    p.add_argument("--no-streaming", action="store_true", help="stamp: recompute the whole window every step (slower; same actions)")
    p.add_argument("--quiet", action="store_true", help="no progress bar")
    return p


def main() -> int:
    args = build_parser().parse_args()
    require_device(args.device)
    if args.json and args.json.exists() and args.json.is_dir():
        raise StampError(f"--json {args.json} is a folder; give a file name")
    policy, ck = policy_from_checkpoint(args.ckpt, use_ema=not args.no_ema)
    spec = rollout_spec(ck, str(args.ckpt), args.max_steps)
    num_envs = min(args.num_envs, args.episodes)
    record = range(args.video_episodes) if args.video else ()
    with RolloutEvaluator(spec, num_envs, args.device) as ev:
        result = ev.run(policy, args.episodes, args.seed, record=record, stop_on_success=not args.full_episodes,
                        streaming=not args.no_streaming, progress=not args.quiet)
        videos = ev.write_videos(result, args.video) if args.video else []
    summary = result.summary()
    report = {**summary, "checkpoint": str(args.ckpt), "weights": "raw" if args.no_ema else "ema", "suite": spec.suite, "task": spec.task,
              "max_steps": spec.max_steps, "seed": args.seed, "policy": policy.cfg.policy, "preset": policy.cfg.preset,
              "device": args.device, "streaming": policy.is_stamp and not args.no_streaming, "videos": [str(v) for v in videos],
              "command": " ".join([sys.executable, *sys.argv])}
    print(format_table(summary, f"{policy.cfg.policy}/{policy.cfg.preset} on {spec.suite}/{spec.task}, seed {args.seed}, "
                                f"{'EMA' if not args.no_ema else 'raw'} weights of {args.ckpt}"))
    for v in videos:
        print(f"  video: {v}")
    if args.json:
        write_json_atomic(args.json, report)
        print(f"  report: {args.json}")
    return 0


if __name__ == "__main__":
    run_main(main)
