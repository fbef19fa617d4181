"""Inference cost of stamp (streaming and full window), flowpolicy and dp3 on the same inputs, in one run.

  python bench/latency.py [--device cpu|cuda] [--preset tiny small paper | all] [--batch 1 8 64 256]
      [--calls 100] [--json out.json]

N = 1024 points, untrained weights (latency does not depend on them), inputs already on the device;
CUDA is synchronised before every clock read. The four variants take turns in 5 rounds of --calls / 5
calls each, so that a slow spell of a shared machine falls on all of them. Two figures per policy,
preset and batch B:

- per chunk: one planning call for B environments (median and p90 over the calls; chunks/s = B /
  median). stamp_stream encodes one new frame per call and updates the pyramid incrementally
  (stamp_ms.models.streaming); stamp_full re-encodes the whole 8-frame window.
- per env step: what a user waits for in an evaluation. The evaluation's own agent
  (stamp_ms.rollout.PolicyAgent) steps B environments for --calls chunks' worth of steps: every
  step takes the new frames in (STAMP's streaming update, the baselines' frame window), every
  n_act-th also plans a chunk; the figure is the mean wall time per step of a round, median over
  the rounds.

Targets (issue #15): stamp_stream / flowpolicy <= 0.9 on the CPU and <= 1.0 on a GPU, per chunk and
per env step, at every preset; dp3 / stamp_stream >= 5 per chunk.
"""

from __future__ import annotations

import argparse
import itertools
import sys
import time
from typing import Callable

import numpy as np
import torch

from stamp_ms.atomic_files import write_json_atomic
from stamp_ms.cli import DefaultsHelpFormatter, non_negative_int, output_file, positive_int, run_main
from stamp_ms.models import make_config, make_policy
from stamp_ms.models.streaming import StreamingPolicy
from stamp_ms.rollout.agent import PolicyAgent

ROUNDS = 5  # the variants take turns this many times
VARIANTS = [("stamp_stream", "stamp"), ("stamp_full", "stamp"), ("flowpolicy", "flowpolicy"), ("dp3", "dp3")]


def window(cfg, B: int, N: int, t: int, device) -> dict[str, torch.Tensor]:
    T = cfg.obs_horizon
    g = torch.Generator().manual_seed(t)
    return {"point_cloud": torch.rand(B, T, N, 3, generator=g).to(device), "agent_pos": torch.rand(B, T, cfg.state_dim, generator=g).to(device),
            "timesteps": (torch.arange(T) + t).clamp(min=0)[None].expand(B, -1).to(device),
            "past_actions": torch.rand(B, cfg.past_actions, cfg.action_dim, generator=g).to(device),
            "past_action_mask": torch.ones(B, cfg.past_actions, dtype=torch.bool, device=device)}


def frame_of(w: dict[str, torch.Tensor]) -> dict[str, torch.Tensor]:
    return {"point_cloud": w["point_cloud"][:, -1], "agent_pos": w["agent_pos"][:, -1], "timesteps": w["timesteps"][:, -1],
            "past_actions": w["past_actions"], "past_action_mask": w["past_action_mask"]}


def chunk_call(name: str, policy, B: int, args: argparse.Namespace, dev: torch.device) -> Callable[[], object]:
    """One planning call per call (stamp_stream: one streamed frame and its chunk), cycling through 8 input windows
    built before the clock."""
    cfg = policy.cfg
    inputs = [window(cfg, B, args.num_points, k + 1, dev) for k in range(8)]
    k = itertools.count()
    if name == "stamp_stream":
        stream = StreamingPolicy(policy, num_envs=B)
        stream.step(frame_of(window(cfg, B, args.num_points, -cfg.obs_horizon + 1, dev)))  # the episodes' first frames (t = 0)
        frames = [frame_of(w) for w in inputs]
        return lambda: stream.step(frames[next(k) % 8])
    return lambda: policy.predict_action(inputs[next(k) % 8])


def env_step_call(name: str, policy, B: int, args: argparse.Namespace, dev: torch.device) -> Callable[[], object]:
    """One PolicyAgent.act for B environments per call: every call takes the frames in, every n_act-th plans."""
    g = torch.Generator().manual_seed(0)
    obs = [{"point_cloud": torch.rand(B, args.num_points, 3, generator=g).to(dev),
            "agent_pos": torch.rand(B, policy.cfg.state_dim, generator=g).to(dev)} for _ in range(8)]
    steps = (args.warmup + args.calls) * policy.cfg.n_action_steps
    agent = PolicyAgent(policy, B, dev, streaming=name != "stamp_full", max_steps=steps)
    agent.start(range(B), range(B))
    envs, k = list(range(B)), itertools.count()
    return lambda: agent.act(obs[next(k) % 8], envs)


def time_rounds(calls: dict[str, Callable[[], object]], per_round: int, rounds: int, warmup: int, device: str) -> dict[str, np.ndarray]:
    """(rounds, per_round) wall ms of each variant's calls, the variants taking turns round by round, so a slow spell
    of a shared machine falls on all of them rather than on one."""
    sync = torch.cuda.synchronize if device.startswith("cuda") else (lambda: None)
    out = {name: np.zeros((rounds, per_round)) for name in calls}
    with torch.inference_mode():
        for fn in calls.values():
            for _ in range(warmup):
                fn()
        for r in range(rounds):
            for name, fn in calls.items():
                for i in range(per_round):
                    sync()
                    t0 = time.perf_counter()
                    fn()
                    sync()
                    out[name][r, i] = 1e3 * (time.perf_counter() - t0)
    return out


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0], formatter_class=DefaultsHelpFormatter,
                                epilog=__doc__.split("\n\n", 1)[1])
    p.add_argument("--device", default="cpu", help="cpu or cuda")
    p.add_argument("--preset", nargs="+", default=["paper"], choices=["paper", "small", "tiny", "all"], help="model sizes to measure (all: every one)")
    p.add_argument("--batch", nargs="+", type=positive_int, default=[1], help="environments per call")
    p.add_argument("--calls", type=positive_int, default=100, help="timed calls (and chunks of env steps) per variant")
    p.add_argument("--warmup", type=non_negative_int, default=10, help="calls before timing starts")
    p.add_argument("--num-points", type=positive_int, default=1024, help="points per cloud")
    p.add_argument("--no-env-step", action="store_true", help="per-chunk figures only")
    p.add_argument("--json", type=output_file, help="also write the table as JSON here")
    return p


def main() -> int:
    args = build_parser().parse_args()
    presets = ["tiny", "small", "paper"] if "all" in args.preset else args.preset
    dev = torch.device(args.device)
    dev_name = torch.cuda.get_device_name(0) if args.device.startswith("cuda") else f"cpu ({torch.get_num_threads()} threads)"
    print(f"N={args.num_points}, {dev_name}, torch {torch.__version__}; inputs on the device before timing; {args.calls} calls")
    rows = []
    print(f"\n{'preset':<7}{'batch':>6} {'variant':<14}{'chunk ms':>10}{'p90 ms':>9}{'chunks/s':>10}{'env step ms':>13}{'NFE':>5}{'params':>9}")
    for preset in presets:
        for B in args.batch:
            policies = {}
            for name, policy_name in VARIANTS:
                torch.manual_seed(0)
                policies[name] = make_policy(make_config(policy_name, preset, num_points=args.num_points)).to(dev).eval()
            per_round = max(1, args.calls // ROUNDS)
            chunk = time_rounds({n: chunk_call(n, p, B, args, dev) for n, p in policies.items()}, per_round, ROUNDS,
                                args.warmup, args.device)
            if not args.no_env_step:  # whole chunks per round: n_act steps per planning call
                n_act = {n: p.cfg.n_action_steps for n, p in policies.items()}
                steps = time_rounds({n: env_step_call(n, p, B, args, dev) for n, p in policies.items()}, per_round * max(n_act.values()),
                                    ROUNDS, args.warmup * max(n_act.values()), args.device)
            for name, policy in policies.items():
                ms = chunk[name].ravel()
                step = float("nan") if args.no_env_step else float(np.median(steps[name].mean(axis=1)))
                r = {"preset": preset, "batch": B, "variant": name, "chunk_median_ms": float(np.median(ms)),
                     "chunk_p90_ms": float(np.percentile(ms, 90)), "chunks_per_s": 1e3 * B / float(np.median(ms)),
                     "env_step_ms": step, "n_act": policy.cfg.n_action_steps, "nfe": policy.nfe,
                     "params": sum(x.numel() for x in policy.parameters()), "calls": ms.size}
                rows.append(r)
                print(f"{preset:<7}{B:>6} {name:<14}{r['chunk_median_ms']:>10.2f}{r['chunk_p90_ms']:>9.2f}{r['chunks_per_s']:>10.1f}"
                      f"{step:>13.2f}{r['nfe']:>5}{r['params'] / 1e6:>8.1f}M", flush=True)
            del policies
    limit = 1.0 if args.device.startswith("cuda") else 0.9
    print(f"\nstamp_stream / flowpolicy (target <= {limit}) and dp3 / stamp_stream per chunk (target >= 5):")
    ratios = []
    for preset in presets:
        for B in args.batch:
            get = lambda v, k: next(r[k] for r in rows if (r["preset"], r["batch"], r["variant"]) == (preset, B, v))
            chunk = get("stamp_stream", "chunk_median_ms") / get("flowpolicy", "chunk_median_ms")
            step = get("stamp_stream", "env_step_ms") / get("flowpolicy", "env_step_ms")
            dp3 = get("dp3", "chunk_median_ms") / get("stamp_stream", "chunk_median_ms")
            ratios.append({"preset": preset, "batch": B, "stream_over_flowpolicy_chunk": chunk,
                           "stream_over_flowpolicy_env_step": step, "dp3_over_stream_chunk": dp3})
            met = lambda x: "met" if x <= limit else "NOT met"
            print(f"  {preset:<6} batch {B:<4} per chunk {chunk:.2f} ({met(chunk)}), per env step {step:.2f} ({met(step)}), "
                  f"dp3 / stream {dp3:.1f} ({'met' if dp3 >= 5 else 'NOT met'})")
    if args.json:
        write_json_atomic(args.json, {"command": "python bench/latency.py " + " ".join(sys.argv[1:]), "device": dev_name,
                                      "num_points": args.num_points, "rows": rows, "ratios": ratios})
    return 0


if __name__ == "__main__":
    run_main(main)
