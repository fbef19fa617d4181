"""Farthest-point sampling throughput: batched torch (CPU or CUDA) vs Open3D one cloud at a time.

  python bench/fps.py [--device cpu|cuda] [--batch 1 16 256] [--points 16384] [--num-points 1024] [--json out.json]

Inputs are random clouds of --points points (a 128 x 128 camera), of which a random 60% are kept
(ManiSkill's clouds lose the background and the crop's outside). Reports clouds/s for each batch
size and the coverage gap (mean distance from a cloud to its nearest sample, torch vs Open3D) on
the first cloud. A benchmark, not a test.
"""

from __future__ import annotations

import argparse
import time

import numpy as np
import torch

from stamp_ms.atomic_files import write_json_atomic
from stamp_ms.cli import DefaultsHelpFormatter, output_file, positive_int, run_main
from stamp_ms.pointcloud import CropBox, make_cloud
from stamp_ms.pointcloud.batched_sampling import batched_farthest_point_sample, coverage


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(formatter_class=DefaultsHelpFormatter, description=__doc__.split("\n\n")[0])
    p.add_argument("--device", default="cpu", help="cpu or cuda")
    p.add_argument("--batch", type=positive_int, nargs="+", default=[1, 16], help="batch sizes (clouds sampled together)")
    p.add_argument("--points", type=positive_int, default=16384, help="points per input cloud")
    p.add_argument("--num-points", type=positive_int, default=1024, help="points kept by the sampling")
    p.add_argument("--json", type=output_file, help="also write the table as JSON here")
    return p


def main() -> int:
    args = build_parser().parse_args()
    dev = torch.device(args.device)
    sync = torch.cuda.synchronize if dev.type == "cuda" else (lambda: None)
    box = CropBox((-9.0,) * 3, (9.0,) * 3)
    rows = []
    for B in args.batch:
        rng = np.random.default_rng(B)
        pts = rng.normal(size=(B, args.points, 3)).astype(np.float32)
        keep = rng.random((B, args.points)) < 0.6
        t_pts, t_keep = torch.as_tensor(pts, device=dev), torch.as_tensor(keep, device=dev)
        batched_farthest_point_sample(t_pts[:1], t_keep[:1], args.num_points)  # warm-up
        sync()
        t0 = time.perf_counter()
        idx, _ = batched_farthest_point_sample(t_pts, t_keep, args.num_points)
        sync()
        torch_s = time.perf_counter() - t0
        n_o3d = min(B, 16)  # Open3D is linear in B: time a few clouds
        t0 = time.perf_counter()
        for b in range(n_o3d):
            ref = make_cloud(pts[b][keep[b]], box, args.num_points)
        o3d_s = (time.perf_counter() - t0) / n_o3d * B
        inside = torch.as_tensor(pts[n_o3d - 1][keep[n_o3d - 1]])
        gap = coverage(inside, t_pts[n_o3d - 1, idx[n_o3d - 1]].cpu()) / coverage(inside, torch.as_tensor(ref.points)) - 1
        rows.append({"batch": B, "torch_clouds_per_s": B / torch_s, "open3d_clouds_per_s": B / o3d_s, "coverage_gap": gap})
    print(f"FPS of {args.points} -> {args.num_points} points (60% kept), torch on {args.device} vs Open3D (CPU, one cloud at a time)")
    print("| batch | torch clouds/s | Open3D clouds/s | speed-up | coverage torch / Open3D - 1 |\n| --- | --- | --- | --- | --- |")
    for r in rows:
        print(f"| {r['batch']} | {r['torch_clouds_per_s']:.1f} | {r['open3d_clouds_per_s']:.1f} | "
              f"{r['torch_clouds_per_s'] / r['open3d_clouds_per_s']:.2f} | {r['coverage_gap']:+.2%} |")
    if args.json:
        write_json_atomic(args.json, {"device": args.device, "points": args.points, "num_points": args.num_points, "rows": rows})
    return 0


if __name__ == "__main__":
    run_main(main)
