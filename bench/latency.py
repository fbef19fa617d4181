"""Per-call latency of stamp (streaming and full window), flowpolicy and dp3, on the same inputs, in one run.

  python bench/latency.py [--device cpu|cuda] [--preset paper|small] [--calls 100] [--json out.json]

One environment (batch 1), N = 1024 points, untrained weights (latency does not
depend on them), inputs already on the device. Each variant: warm-up calls, then
--calls timed calls of one action chunk; CUDA is synchronised before every clock read. stamp_stream
encodes one new frame per call and updates the pyramid incrementally
(stamp_ms.models.streaming); stamp_full re-encodes the whole 8-frame window.
Target: stamp_stream / flowpolicy <= 1.0 and dp3 / stamp_stream >= 5.
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import numpy as np
import torch

from stamp_ms.atomic_files import write_json_atomic
from stamp_ms.models import make_config, make_policy
from stamp_ms.models.streaming import StreamingPolicy


def window(cfg, N: int, t: int, device) -> dict[str, torch.Tensor]:
    T = cfg.obs_horizon
    g = torch.Generator().manual_seed(t)
    return {"point_cloud": torch.rand(1, T, N, 3, generator=g).to(device), "agent_pos": torch.rand(1, T, cfg.state_dim, generator=g).to(device),
            "timesteps": (torch.arange(T) + t).clamp(min=0)[None].to(device),
            "past_actions": torch.rand(1, cfg.past_actions, cfg.action_dim, generator=g).to(device),
            "past_action_mask": torch.ones(1, cfg.past_actions, dtype=torch.bool, device=device)}


def frame_of(w: dict[str, torch.Tensor]) -> dict[str, torch.Tensor]:
    return {"point_cloud": w["point_cloud"][:, -1], "agent_pos": w["agent_pos"][:, -1], "timesteps": w["timesteps"][:, -1],
            "past_actions": w["past_actions"], "past_action_mask": w["past_action_mask"]}


def time_calls(fn, calls: int, warmup: int, device: str) -> np.ndarray:
    sync = torch.cuda.synchronize if device.startswith("cuda") else (lambda: None)
    for k in range(warmup):
        fn(k)
    out = []
    for k in range(warmup, warmup + calls):
        sync()
        t0 = time.perf_counter()
        fn(k)
        sync()
        out.append(1e3 * (time.perf_counter() - t0))
    return np.asarray(out)


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--device", default="cpu")
    p.add_argument("--preset", default="paper", choices=["paper", "small", "tiny"])
    p.add_argument("--calls", type=int, default=100)
    p.add_argument("--warmup", type=int, default=10)
    p.add_argument("--num-points", type=int, default=1024)
    p.add_argument("--json", type=Path)
    args = p.parse_args()
    dev = torch.device(args.device)
    torch.manual_seed(0)
    results = {}
    for name, policy_name in [("stamp_stream", "stamp"), ("stamp_full", "stamp"), ("flowpolicy", "flowpolicy"), ("dp3", "dp3")]:
        cfg = make_config(policy_name, args.preset, num_points=args.num_points)
        policy = make_policy(cfg).to(dev).eval()
        inputs = [window(cfg, args.num_points, k + 1, dev) for k in range(args.warmup + args.calls)]  # built before the clock
        if name == "stamp_stream":
            stream = StreamingPolicy(policy, num_envs=1)
            stream.step(frame_of(window(cfg, args.num_points, -cfg.obs_horizon + 1, dev)))  # the episode's first frame (t = 0)
            frames = [frame_of(w) for w in inputs]
            fn = lambda k, s=stream: s.step(frames[k])
        else:
            fn = lambda k, pol=policy: pol.predict_action(inputs[k])
        with torch.inference_mode():
            ms = time_calls(fn, args.calls, args.warmup, args.device)
        results[name] = {"median_ms": float(np.median(ms)), "p90_ms": float(np.percentile(ms, 90)), "nfe": policy.nfe,
                         "params": sum(x.numel() for x in policy.parameters()), "calls": args.calls}
        del policy
    dev_name = torch.cuda.get_device_name(0) if args.device.startswith("cuda") else f"cpu ({torch.get_num_threads()} threads)"
    print(f"preset {args.preset}, N={args.num_points}, batch 1, {dev_name}, torch {torch.__version__}; inputs on the device before timing")
    print(f"\n{'variant':<14}{'median ms':>10}{'p90 ms':>10}{'NFE':>5}{'params':>10}")
    for name, r in results.items():
        print(f"{name:<14}{r['median_ms']:>10.2f}{r['p90_ms']:>10.2f}{r['nfe']:>5}{r['params'] / 1e6:>9.1f}M")
    s, f, d = (results[k]["median_ms"] for k in ("stamp_stream", "flowpolicy", "dp3"))
    print(f"\nstamp_stream / flowpolicy = {s / f:.2f} (target <= 1.0: {'met' if s / f <= 1.0 else 'NOT met'}); "
          f"dp3 / stamp_stream = {d / s:.1f} (target >= 5: {'met' if d / s >= 5 else 'NOT met'})")
    if args.json:
        write_json_atomic(args.json, {**results, "preset": args.preset, "device": dev_name})
    return 0


if __name__ == "__main__":
    sys.exit(main())
