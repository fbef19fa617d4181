"""Training throughput of stamp, flowpolicy and dp3 at the same batch and preset, in one run.

  python bench/train_throughput.py [--preset small] [--batch-size 128] [--steps 10] [--device cpu|cuda] [--bf16] [--json out.json]

Each policy trains `--steps` optimiser steps (after 2 warm-up steps) on
synthetic clouds shaped like the real data (N points, 200-step episodes),
with frame sharing as train/run.py uses it, each policy in a fresh process.
Reports samples/s, step time and peak memory (CUDA: max allocated; CPU: the
process's peak resident set size). It runs on tcmalloc as train/run.py does (STAMP_MALLOC=system
measures glibc's malloc; stamp_ms/cpu_allocator.py).
Target: STAMP's step time within 1.5x FlowPolicy's.
"""

from __future__ import annotations

if __name__ == "__main__":  # first, before torch: the bench restarts on tcmalloc as a training does
    from stamp_ms.cpu_allocator import run_on_tcmalloc

    run_on_tcmalloc()

import argparse
import resource
import tempfile
import time
from concurrent.futures import ProcessPoolExecutor
from multiprocessing import get_context
from pathlib import Path

import numpy as np
import torch

from stamp_ms.atomic_files import write_json_atomic
from stamp_ms.cli import DefaultsHelpFormatter, output_file, positive_int, run_main
from stamp_ms.cpu_allocator import malloc_in_use
from stamp_ms.data.hdf5_format import Episode, write_dataset
from stamp_ms.models import make_config
from train.trainer import TrainConfig, Trainer


def synthetic_dataset(path: Path, episodes: int, steps: int, num_points: int) -> None:
    rng = np.random.default_rng(0)

    def ep() -> Episode:
        d = np.zeros(steps, np.uint8)
        d[-1] = 1
        return Episode(actions=rng.uniform(-1, 1, (steps, 4)).astype(np.float32), rewards=np.zeros(steps, np.float32), dones=d,
                       obs={"point_cloud": rng.uniform(-0.5, 0.5, (steps, num_points, 3)).astype(np.float32),
                            "agent_pos": rng.normal(size=(steps, 9)).astype(np.float32)})

    write_dataset(path, (ep() for _ in range(episodes)), suite="synthetic", task="bench", env_args={}, config={}, extra={},
                  valid_fraction=0.0)


def measure(policy: str, args: argparse.Namespace, data: Path, out: Path) -> dict:
    pcfg = make_config(policy, args.preset)
    total = args.steps + 2
    tcfg = TrainConfig(data=str(data), out=str(out / policy), steps=total, batch_size=args.batch_size, stretch=args.stretch,
                       device=args.device, eval_every=0, save_every=10**9, log_every=10**9, bf16=args.bf16)
    tr = Trainer(tcfg, pcfg, eval_hook=lambda p, e: {})
    tr.train(progress=False, stop_at=2)  # warm-up: allocator, kernels
    if args.device.startswith("cuda"):
        torch.cuda.synchronize()
        torch.cuda.reset_peak_memory_stats()
    t0 = time.perf_counter()
    tr.train(progress=False, stop_at=total)
    if args.device.startswith("cuda"):
        torch.cuda.synchronize()
        peak = torch.cuda.max_memory_allocated() / 2**20
    else:
        peak = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024  # KiB on Linux
    dt = (time.perf_counter() - t0) / args.steps
    return {"policy": policy, "step_ms": 1e3 * dt, "samples_per_s": args.batch_size / dt, "peak_mem_mib": peak,
            "params": sum(p.numel() for p in tr.policy.parameters()), "frames_per_window": pcfg.obs_horizon,
            "malloc": malloc_in_use()}


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(formatter_class=DefaultsHelpFormatter, description=__doc__.split("\n\n")[0])
    p.add_argument("--preset", default="small", help="model size")
    p.add_argument("--batch-size", type=positive_int, default=128, help="windows per batch")
    p.add_argument("--stretch", type=positive_int, default=TrainConfig.stretch, help="consecutive windows per stretch (frame sharing)")
    p.add_argument("--steps", type=positive_int, default=10, help="timed optimiser steps")
    p.add_argument("--num-points", type=positive_int, default=1024, help="points per cloud")
    p.add_argument("--device", default="cpu", help="cpu or cuda")
    p.add_argument("--bf16", action="store_true", help="bf16 autocast, as train/run.py --bf16")
    p.add_argument("--json", type=output_file, help="also write the table as JSON here")
    return p


def main() -> int:
    args = build_parser().parse_args()
    with tempfile.TemporaryDirectory() as tmp:
        data = Path(tmp) / "synthetic.h5"
        synthetic_dataset(data, episodes=2, steps=200, num_points=args.num_points)
        rows = []
        for name in ("flowpolicy", "dp3", "stamp"):  # a fresh process each, so peak memory is its own
            with ProcessPoolExecutor(1, mp_context=get_context("spawn")) as pool:
                rows.append(pool.submit(measure, name, args, data, Path(tmp)).result())
    by = {r["policy"]: r for r in rows}
    ratio = by["stamp"]["step_ms"] / by["flowpolicy"]["step_ms"]
    print(f"preset {args.preset}, batch {args.batch_size} windows (stretch {args.stretch}), N={args.num_points}, "
          f"device {args.device}{', bf16' if args.bf16 else ''}, torch {torch.__version__}, {torch.get_num_threads()} threads, "
          f"malloc {rows[0]['malloc']}")
    print(f"\n{'policy':<12}{'frames/win':>11}{'params':>12}{'step ms':>10}{'samples/s':>11}{'peak MiB':>10}")
    for r in rows:
        print(f"{r['policy']:<12}{r['frames_per_window']:>11}{r['params'] / 1e6:>11.2f}M{r['step_ms']:>10.1f}"
              f"{r['samples_per_s']:>11.1f}{r['peak_mem_mib']:>10.0f}")
    print(f"\nstamp / flowpolicy step time = {ratio:.2f} (target <= 1.5: {'met' if ratio <= 1.5 else 'NOT met'})")
    if args.json:
        write_json_atomic(args.json, {"rows": rows, "stamp_over_flowpolicy": ratio, "args": vars(args) | {"json": str(args.json)}})
    return 0


if __name__ == "__main__":
    run_main(main)
