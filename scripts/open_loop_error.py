"""Does the evaluation agent act on the windows training measured? The open-loop check of issue #23.

A checkpoint's held-out action MSE is measured on `WindowDataset`'s windows of the held-out demos (mask/valid): one
prediction per step, its first n_act actions against the demo's. A rollout instead goes through `PolicyAgent`, which
builds its windows itself (history, time indices, past actions, padding at the episode's start) and plans one chunk
every n_act steps. This script plays each held-out demo through the agent in open loop (its observations in order,
its own actions as the past actions: `stamp_ms.rollout.demo_replay`) and reports, per checkpoint:

- the held-out MSE that training logged at the checkpoint's step (its run folder's metrics.jsonl), and the same
  number recomputed here with the run's seed: equal within 1e-6 (relative), or the weights are not the ones that
  were measured;
- the held-out MSE over `--draws` noise draws (mean ± sd);
- the agent's open-loop error over `--draws` episode noise keys, with the full window and with STAMP's streaming
  memory (mean ± sd);
- the largest gap between the agent's actions and the policy's actions on the dataset's windows at the agent's
  steps with the agent's noise: 0 up to float rounding when every window the agent builds is the training window.

**The rule, declared here before the runs:** the agent's error equals the held-out MSE when the gap of the two means
is within 2 standard errors of the difference (sd/√draws each), as the diagnosis's success test; and the agent's
actions are the training windows' when the largest gap is below 1e-4 (float32 rounding; the window test in
tests/train/test_rollout_windows.py asserts exact equality on a tiny checkpoint).

  python scripts/open_loop_error.py --data runs/study-diagnosis/data/metaworld/plate-slide.h5 \\
      --ckpt runs/open-loop/t-online-dt0.1-seed0/latest.pt --json docs/results/stamp-diagnosis/open_loop.json
"""

from __future__ import annotations

import argparse
import json
import statistics
import sys
from pathlib import Path
from typing import Any

import numpy as np
import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from stamp_ms.atomic_files import write_text_atomic  # noqa: E402
from stamp_ms.checkpoint import policy_from_checkpoint  # noqa: E402
from stamp_ms.cli import DefaultsHelpFormatter, Integer, input_file, output_file, run_main  # noqa: E402
from stamp_ms.data import WindowDataset  # noqa: E402
from stamp_ms.data.hdf5_format import demo_group, open_dataset, read_array  # noqa: E402
from stamp_ms.errors import StampError  # noqa: E402
from stamp_ms.models.policy import Policy  # noqa: E402
from stamp_ms.rollout.agent import chunk_noise  # noqa: E402
from stamp_ms.rollout.demo_replay import replay_demo  # noqa: E402
from train.trainer import held_out_action_error  # noqa: E402

LOGGED = "eval/val_action_mse"  # what the trainer writes to metrics.jsonl at each evaluation
LOGGED_EQUAL = 1e-6  # relative: the same computation on the same weights, seed and windows
ACTIONS_EQUAL = 1e-4  # the rule's bound on the largest action gap (float32 rounding of the same computation)


def held_out_demos(data: Path, ds: WindowDataset) -> list[dict[str, np.ndarray]]:
    """The stored frames and actions of the held-out demos, as a rollout's observations would come."""
    with open_dataset(data) as f:
        return [{key: read_array(demo_group(f, name), path, finite=True)
                 for key, path in (("point_cloud", "obs/point_cloud"), ("agent_pos", "obs/agent_pos"), ("actions", "actions"))}
                for name in ds.demos]


def logged_mse(ckpt: Path, step: int) -> float | None:
    """The held-out MSE that training logged at `step`, from metrics.jsonl beside the checkpoint (its last such line:
    a resumed run logs a step again)."""
    try:
        lines = (ckpt.parent / "metrics.jsonl").read_text().splitlines()
    except OSError:
        return None
    found = None
    for line in lines:
        try:
            entry = json.loads(line)
        except ValueError:  # a line cut short by a killed run
            continue
        if isinstance(entry, dict) and entry.get("step") == step and isinstance(entry.get(LOGGED), (int, float)):
            found = float(entry[LOGGED])
    return found


def agent_error(policy: Policy, demos: list[dict[str, np.ndarray]], key: int, streaming: bool) -> float:
    """Mean squared error of the agent's actions against the demos', per executed step."""
    se = [((replay_demo(policy, d, key, streaming) - torch.as_tensor(d["actions"])) ** 2).mean(dim=1) for d in demos]
    return float(torch.cat(se).mean())


def window_gap(policy: Policy, ds: WindowDataset, demos: list[dict[str, np.ndarray]], key: int) -> float:
    """The largest |agent action - the policy's action on the dataset's window at the agent's step, same noise|."""
    cfg, gap = policy.cfg, 0.0
    for i, demo in enumerate(demos):
        agent = replay_demo(policy, demo, key, streaming=policy.uses_memory)
        T, n = len(demo["actions"]), cfg.n_action_steps
        for j, t in enumerate(range(0, T, n)):
            window = {k: torch.as_tensor(v)[None] for k, v in ds.read_window(i, t).items()}
            chunk = policy.predict_action(window, noise=chunk_noise(key, j, cfg.action_horizon, cfg.action_dim)[None])
            gap = max(gap, float((agent[t:t + n] - chunk[0, :n][: T - t]).abs().max()))
    return gap


def mean_sd(values: list[float]) -> tuple[float, float]:
    return statistics.fmean(values), statistics.stdev(values) if len(values) > 1 else 0.0


def check(ckpt: Path, data: Path, draws: int) -> dict[str, Any]:
    policy, ck = policy_from_checkpoint(ckpt)
    cfg = policy.cfg
    ds = WindowDataset(data, cfg.window_config(), split="valid")
    if not ds.demos:
        raise StampError(f"{data} holds no held-out demos (mask/valid): the open-loop check compares against their error")
    demos = held_out_demos(data, ds)
    step, seed = int(ck["state"]["step"]), int(ck.get("train_config", {}).get("seed", 0))
    with torch.no_grad():
        held = [held_out_action_error(policy, str(data), cfg, seed=s)["val_action_mse"] for s in range(draws)]
        recomputed = held_out_action_error(policy, str(data), cfg, seed=seed)["val_action_mse"]
        modes = {"full window": False, **({"streaming": True} if policy.uses_memory else {})}
        agent = {mode: [agent_error(policy, demos, key, streaming) for key in range(draws)] for mode, streaming in modes.items()}
        gap = window_gap(policy, ds, demos, key=0)
    h_mean, h_sd = mean_sd(held)
    logged = logged_mse(ckpt, step)
    row: dict[str, Any] = {"checkpoint": str(ckpt), "step": step, "seed": seed, "held_out_demos": len(demos),
                           "steps": sum(len(d["actions"]) for d in demos), "logged_mse": logged,
                           "recomputed_mse": recomputed, "held_out_mse": [h_mean, h_sd], "draws": draws,
                           "logged_equal": None if logged is None else abs(logged - recomputed) <= LOGGED_EQUAL * max(1.0, logged),
                           "largest_action_gap": gap, "actions_equal": gap < ACTIONS_EQUAL, "agent": {}}
    for mode, errors in agent.items():
        a_mean, a_sd = mean_sd(errors)
        two_se = 2 * (h_sd ** 2 / draws + a_sd ** 2 / draws) ** 0.5
        row["agent"][mode] = {"error": [a_mean, a_sd], "gap": a_mean - h_mean, "two_se": two_se,
                              "equal": abs(a_mean - h_mean) <= two_se}
    return row


def table(rows: list[dict[str, Any]]) -> str:
    lines = ["| checkpoint | held-out steps | logged MSE | recomputed | held-out MSE (draws) | agent, full window | "
             "agent, streaming | largest action gap | verdict |", "| --- | --- | --- | --- | --- | --- | --- | --- | --- |"]
    for r in rows:
        ms = "{:.4f} ± {:.4f}".format
        agents = [ms(*r["agent"][m]["error"]) if m in r["agent"] else "—" for m in ("full window", "streaming")]
        logged = "—" if r["logged_mse"] is None else f"{r['logged_mse']:.6f}"
        equal = all(a["equal"] for a in r["agent"].values())
        verdict = ("equal" if equal else "differs") + (", same windows" if r["actions_equal"] else ", other windows")
        verdict += {True: "", None: ", nothing logged at its step", False: ", not the logged weights"}[r["logged_equal"]]
        lines.append(f"| {r['checkpoint']} | {r['steps']} | {logged} | {r['recomputed_mse']:.6f} | {ms(*r['held_out_mse'])} | "
                     f"{agents[0]} | {agents[1]} | {r['largest_action_gap']:.1e} | {verdict} |")
    return "\n".join(lines)


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="scripts/open_loop_error.py", formatter_class=DefaultsHelpFormatter,
                                description=__doc__.split("\n\n")[0])
    p.add_argument("--ckpt", type=input_file, nargs="+", required=True, help="checkpoints (latest.pt of a run folder: "
                   "its metrics.jsonl gives the logged held-out MSE)")
    p.add_argument("--data", type=input_file, required=True, help="the dataset they were trained on (its held-out demos are used)")
    p.add_argument("--draws", type=Integer(2, 1000), default=8, help="noise draws of the held-out MSE, and episode noise keys "
                   "of the agent (at least 2: the rule compares two means by their standard errors)")
    p.add_argument("--json", type=output_file, help="write the rows here (a new file, or this script's earlier one)")
    return p


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    if args.json and args.json.resolve() in {p.resolve() for p in (*args.ckpt, args.data)}:
        raise StampError(f"--json {args.json} is one of the inputs; nothing was written: give another path")
    rows = [check(c, args.data, args.draws) for c in args.ckpt]
    print(table(rows))
    if args.json:
        write_text_atomic(args.json, json.dumps(rows, indent=1) + "\n")
        print(f"wrote {args.json}")
    return 0


if __name__ == "__main__":
    run_main(main)
