"""Batched replay of stored ManiSkill states: episodes/s, and how closely the replayed clouds match the file's.

  python bench/maniskill_replay.py --data pick.h5 [--device cpu|cuda] [--replay-envs 1 64 256] [--episodes 128] [--json out.json]

What `convert.py --from maniskill` and `recloud.py` do to every episode (envs/maniskill_state_replay.py):
reset E scenes to their seeds, then set and observe every stored state. The file's demos are repeated to
--episodes episodes and observed --replay-envs at a time on --device (E > 1: ManiSkill's GPU simulation).
Agreement is measured on every replayed episode (whichever scene held it) against the clouds the file
stores, which collection made on the CPU: the share of replayed points with a stored point within 1 cm,
the clouds bit-equal, and the largest agent_pos difference. So a GPU row and a CPU row compare the GPU's
and the CPU's replays through the same reference. A benchmark, not a test.
"""

from __future__ import annotations

import argparse
import time

import numpy as np
import torch

from datagen.obs_options import replay_device
from envs.env_spec import EnvSpec
from envs.state_replay import StoredDemo, make_state_replay
from stamp_ms.atomic_files import write_json_atomic
from stamp_ms.cli import DefaultsHelpFormatter, input_file, output_file, positive_int, run_main
from stamp_ms.data.hdf5_format import demo_attrs, demo_group, demo_keys, open_dataset, read_array


def read_demos(path) -> tuple[list[StoredDemo], list[dict[str, np.ndarray]]]:
    """The file's demos as the replay takes them, and their stored clouds and agent_pos."""
    demos, stored = [], []
    with open_dataset(path) as f:
        for k in demo_keys(f):
            g = demo_group(f, k)
            demos.append(StoredDemo(demo_attrs(g)["episode_record"], read_array(g, "states")))
            stored.append({"point_cloud": read_array(g, "obs/point_cloud"), "agent_pos": read_array(g, "obs/agent_pos")})
    return demos, stored


def near_shares(a: np.ndarray, b: np.ndarray, radius: float = 0.01) -> np.ndarray:
    """(T,): per frame, the share of the points of clouds a (T, N, 3) with a point of clouds b within `radius` (m)."""
    dev = "cuda" if torch.cuda.is_available() else "cpu"
    d = torch.cdist(torch.as_tensor(a, dtype=torch.float64, device=dev), torch.as_tensor(b, dtype=torch.float64, device=dev))
    return (d.min(dim=2).values <= radius).double().mean(dim=1).cpu().numpy()


def agreement(obs: dict[str, np.ndarray], stored: dict[str, np.ndarray]) -> tuple[np.ndarray, int, float]:
    """One replayed episode against the file's: per-frame shares within 1 cm, clouds bit-equal, max agent_pos gap."""
    a, b = obs["point_cloud"], stored["point_cloud"]
    return (near_shares(a, b), sum(np.array_equal(x, y) for x, y in zip(a, b)),
            float(np.abs(obs["agent_pos"] - stored["agent_pos"]).max()))


def measure(spec: EnvSpec, demos: list[StoredDemo], stored: list[dict[str, np.ndarray]], episodes: int, num_envs: int,
            device: str) -> dict:
    todo = [demos[i % len(demos)] for i in range(episodes)]
    results = []
    with make_state_replay(spec, num_envs, device) as replay:
        backend = replay.description
        t0 = time.perf_counter()
        observed = replay.observe(todo)
        seconds = 0.0
        for i in range(episodes):  # the comparison's time is not the replay's
            obs = next(observed)
            seconds += time.perf_counter() - t0
            results.append(agreement(obs, stored[i % len(demos)]))
            t0 = time.perf_counter()
    shares = np.concatenate([r[0] for r in results])
    steps = sum(len(d.states) for d in todo)
    return {"device": device, "replay_envs": num_envs, "backend": backend, "episodes": episodes, "steps": steps,
            "seconds": seconds, "episodes_per_s": episodes / seconds, "steps_per_s": steps / seconds,
            "clouds_compared": len(shares), "clouds_bit_equal": int(sum(r[1] for r in results)),
            "mean_share_within_1cm": float(shares.mean()), "min_share_within_1cm": float(shares.min()),
            "max_agent_pos_diff": max(r[2] for r in results)}


def main() -> int:
    p = argparse.ArgumentParser(prog="bench/maniskill_replay.py", description=__doc__.split("\n\n")[0],
                                formatter_class=DefaultsHelpFormatter)
    p.add_argument("--data", type=input_file, required=True, help="a ManiSkill dataset with states (datagen/collect.py)")
    p.add_argument("--device", type=replay_device, default="cpu", help="cpu, or cuda[:K] for ManiSkill's GPU simulation")
    p.add_argument("--replay-envs", type=positive_int, nargs="+", default=[1], help="scenes observed at once (E > 1: cuda)")
    p.add_argument("--episodes", type=positive_int, default=4, help="episodes replayed per E (the file's demos repeated)")
    p.add_argument("--json", type=output_file, help="write the rows here")
    args = p.parse_args()
    spec = EnvSpec.from_file(args.data)
    demos, stored = read_demos(args.data)
    rows = [measure(spec, demos, stored, max(args.episodes, e), e, args.device) for e in args.replay_envs]
    print(f"{spec.task}, {len(demos)} demos of {len(demos[0].states)}.. steps, N = {spec.obs.num_points}")
    print(f"{'backend':<40} {'episodes':>8} {'episodes/s':>11} {'steps/s':>9} {'bit-equal':>11} {'within 1 cm (mean, min)':>24} "
          f"{'agent_pos':>10}")
    for r in rows:
        print(f"{r['backend']:<40} {r['episodes']:>8} {r['episodes_per_s']:>11.2f} {r['steps_per_s']:>9.1f} "
              f"{r['clouds_bit_equal']:>5}/{r['clouds_compared']:<5} {r['mean_share_within_1cm']:>15.4f}, {r['min_share_within_1cm']:.4f} "
              f"{r['max_agent_pos_diff']:>10.2g}")
    if args.json:
        write_json_atomic(args.json, {"task": spec.task, "data": str(args.data), "rows": rows})
    return 0


if __name__ == "__main__":
    run_main(main)
