"""Does the evaluation agent act on the windows training measured? The open-loop check of issue #23.

A checkpoint's held-out action MSE is measured on `WindowDataset`'s windows of the held-out demos (mask/valid): one
prediction per step, its first n_act actions against the demo's. A rollout instead goes through `PolicyAgent`, which
builds its windows itself (history, time indices, past actions, padding at the episode's start) and plans one chunk
every n_act steps. This script plays each held-out demo through the agent in open loop (the demo's observations in
order, the demo's actions as the past actions: `stamp_ms.rollout.demo_replay`), with the full window and, for STAMP,
with its streaming memory, and sets beside it the same policy on the dataset's windows at the agent's steps
(t = 0, n_act, 2 n_act, ...; the actions it executes, none past the episode's end).

**The rule, declared here before the runs.** In every agent mode:
1. *Same windows:* the largest gap between the agent's actions and the policy's actions on the dataset's windows,
   with the agent's own noise (episode key 0), is below 1e-4 (float32 rounding of the same computation;
   tests/train/test_rollout_windows.py asserts exact equality on a tiny checkpoint).
2. *Same error:* the agent's open-loop error over `--draws` episode noise keys and the dataset windows' error over
   `--draws` noise draws (mean squared error per executed step, pooled over the held-out demos) differ by at most 2
   standard errors of the difference (sd/√draws each), the diagnosis's success test.

Beside the rule, not judged by it:
- the held-out MSE as training logged it at the checkpoint's step (metrics.jsonl beside the checkpoint) and the
  same number recomputed here with the run's seed (equal within a relative 1e-6 for a CPU-trained run, or the
  weights are not the ones measured);
- the gap between that number (every window, the padded targets at an episode's end, up to 512 windows) and the
  dataset windows' error at the agent's steps: what measuring a third of the windows changes.

  python scripts/open_loop_error.py --data runs/study-diagnosis/data/metaworld/plate-slide.h5 \\
      --ckpt runs/open-loop/t-online-dt0.1-seed0/latest.pt --json docs/results/stamp-diagnosis/open_loop.json
"""

from __future__ import annotations

import argparse
import json
import math
import statistics
import sys
from pathlib import Path
from typing import Any, Callable

import numpy as np
import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from stamp_ms.atomic_files import replace_file  # noqa: E402
from stamp_ms.checkpoint import checkpoint_dataset, dataset_identity, policy_from_checkpoint  # noqa: E402
from stamp_ms.cli import DefaultsHelpFormatter, Integer, input_file, output_file, run_main  # noqa: E402
from stamp_ms.config_diff import config_differences  # noqa: E402
from stamp_ms.data import WindowDataset  # noqa: E402
from stamp_ms.data.hdf5_format import demo_group, open_dataset, read_array, read_info  # noqa: E402
from stamp_ms.errors import StampError  # noqa: E402
from stamp_ms.models.policy import Policy  # noqa: E402
from stamp_ms.rollout.agent import chunk_noise  # noqa: E402
from stamp_ms.rollout.demo_replay import replay_demo  # noqa: E402
from train.trainer import held_out_action_error  # noqa: E402

LOGGED = "eval/val_action_mse"  # what the trainer writes to metrics.jsonl at each evaluation
LOGGED_EQUAL = 1e-6  # relative: the same computation on the same weights, seed and windows
ACTIONS_EQUAL = 1e-4  # the rule's bound on the largest action gap (float32 rounding of the same computation)
BATCH = 64  # windows per forward pass, as held_out_action_error
Noise = Callable[[int, int], dict[str, Any]]  # (first chunk, chunks) -> predict_action's noise argument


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


def window_actions(policy: Policy, ds: WindowDataset, demo: int, T: int, noise: Noise) -> torch.Tensor:
    """The actions (T, D_a) the policy executes from the dataset's windows at the agent's steps: chunk j planned at
    t = j n_act, its first n_act actions, none past the episode's end. `noise(first_chunk, chunks)` gives
    predict_action's noise argument for a batch of chunks."""
    n, chunks = policy.cfg.n_action_steps, []
    steps = list(range(0, T, n))
    for lo in range(0, len(steps), BATCH):
        windows = [ds.read_window(demo, t) for t in steps[lo:lo + BATCH]]
        batch = {k: torch.as_tensor(np.stack([w[k] for w in windows])) for k in windows[0]}
        chunks.append(policy.predict_action(batch, **noise(lo, len(windows)))[:, :n])
    return torch.cat(chunks).flatten(0, 1)[:T]


def drawn_noise(seed: int) -> Noise:
    """Fresh noise from one generator, as held_out_action_error draws it."""
    g = torch.Generator().manual_seed(seed)
    return lambda first, chunks: {"generator": g}


def agent_noise(key: int, horizon: int, action_dim: int) -> Noise:
    """The noise of the agent's chunks in an episode with noise key `key`."""
    return lambda first, chunks: {"noise": torch.stack([chunk_noise(key, j, horizon, action_dim) for j in range(first, first + chunks)])}


def step_error(actions: list[torch.Tensor], demos: list[dict[str, np.ndarray]]) -> float:
    """Mean squared error per executed step, pooled over the demos."""
    return float(torch.cat([((a - torch.as_tensor(d["actions"])) ** 2).mean(dim=1) for a, d in zip(actions, demos, strict=True)]).mean())


def mean_sd(values: list[float]) -> tuple[float, float]:
    return statistics.fmean(values), statistics.stdev(values)


def logged_check(ck: dict[str, Any], logged: float | None, recomputed: float) -> tuple[bool | None, str]:
    """Whether the recomputed held-out MSE is the logged one, or why that cannot be told."""
    device = str(ck["train_config"].get("device", "cpu"))
    if logged is None:
        return None, "nothing logged at its step"
    if device != "cpu":  # the trainer drew the evaluation's noise on its device: another stream of numbers
        return None, f"trained on {device}: its logged number drew its noise there"
    same = math.isclose(logged, recomputed, rel_tol=LOGGED_EQUAL, abs_tol=1e-12)
    return same, "" if same else "not the logged weights"


def check(ckpt: Path, data: Path, draws: int) -> dict[str, Any]:
    policy, ck = policy_from_checkpoint(ckpt)
    if diffs := config_differences(dataset_identity(ck["dataset"]), dataset_identity(checkpoint_dataset(read_info(data)))):
        raise StampError(f"{ckpt} was trained on another dataset ({ck['dataset'].get('path')}), not {data}:\n  "
                         + "\n  ".join(diffs) + f"\nGive the --data it was trained on ({ck['dataset'].get('path')}).")
    cfg = policy.cfg
    ds = WindowDataset(data, cfg.window_config(), split="valid")
    if not ds.demos:
        raise StampError(f"{data} holds no held-out demos (mask/valid): the open-loop check compares against their error")
    demos = held_out_demos(data, ds)
    lengths = [len(d["actions"]) for d in demos]
    step, seed = int(ck["state"]["step"]), int(ck["train_config"]["seed"])
    with torch.no_grad():
        recomputed = held_out_action_error(policy, str(data), cfg, seed=seed)["val_action_mse"]
        drawn = []
        for s in range(draws):  # one generator per draw, across the demos
            noise = drawn_noise(s)
            drawn.append(step_error([window_actions(policy, ds, i, T, noise) for i, T in enumerate(lengths)], demos))
        same_noise = [window_actions(policy, ds, i, T, agent_noise(0, cfg.action_horizon, cfg.action_dim)) for i, T in enumerate(lengths)]
        modes = {"full window": False, **({"streaming": True} if policy.uses_memory else {})}
        replays = {mode: [[replay_demo(policy, d, key, streaming) for d in demos] for key in range(draws)] for mode, streaming in modes.items()}
    logged = logged_mse(ckpt, step)
    logged_equal, logged_why = logged_check(ck, logged, recomputed)
    w_mean, w_sd = mean_sd(drawn)
    row: dict[str, Any] = {"checkpoint": str(ckpt), "step": step, "seed": seed, "held_out_demos": len(demos), "steps": sum(lengths),
                           "n_act": cfg.n_action_steps, "draws": draws, "logged_mse": logged, "recomputed_mse": recomputed,
                           "logged_equal": logged_equal, "logged_why": logged_why, "windows_at_agent_steps": [w_mean, w_sd], "window_draws": drawn,
                           "subset_gap": w_mean - recomputed, "agent": {}}
    for mode, runs in replays.items():
        errors = [step_error(r, demos) for r in runs]
        a_mean, a_sd = mean_sd(errors)
        gap = max(float((a - w).abs().max()) for a, w in zip(runs[0], same_noise, strict=True))
        two_se = 2 * math.sqrt(w_sd ** 2 / draws + a_sd ** 2 / draws)
        row["agent"][mode] = {"error": [a_mean, a_sd], "errors": errors, "gap": a_mean - w_mean, "two_se": two_se,
                              "largest_action_gap": gap, "same_windows": gap < ACTIONS_EQUAL,
                              "same_error": abs(a_mean - w_mean) <= two_se}
    row["holds"] = all(a["same_windows"] and a["same_error"] for a in row["agent"].values())
    return row


def table(rows: list[dict[str, Any]]) -> str:
    lines = ["| checkpoint | held-out steps | mode | agent open loop | dataset windows at its steps | gap ± 2 SE | largest action "
             "gap | rule | held-out MSE logged / recomputed | subset gap |", "| --- | --- | --- | --- | --- | --- | --- | --- | --- | --- |"]
    ms = "{:.5f} ± {:.5f}".format
    for r in rows:
        logged = "—" if r["logged_mse"] is None else f"{r['logged_mse']:.6f}"
        held = f"{logged} / {r['recomputed_mse']:.6f}" + (f" ({r['logged_why']})" if r["logged_why"] else "")
        for mode, a in r["agent"].items():
            verdict = "holds" if a["same_windows"] and a["same_error"] else \
                ", ".join(w for w, ok in (("other windows", a["same_windows"]), ("other error", a["same_error"])) if not ok)
            lines.append(f"| {r['checkpoint']} | {r['steps']} | {mode} | {ms(*a['error'])} | {ms(*r['windows_at_agent_steps'])} | "
                         f"{a['gap']:+.5f} ± {a['two_se']:.5f} | {a['largest_action_gap']:.1e} | {verdict} | {held} | "
                         f"{r['subset_gap']:+.5f} |")
    return "\n".join(lines)


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="scripts/open_loop_error.py", formatter_class=DefaultsHelpFormatter,
                                description=__doc__.split("\n\n")[0])
    p.add_argument("--ckpt", type=input_file, nargs="+", required=True, help="checkpoints (latest.pt of a run folder: "
                   "its metrics.jsonl gives the logged held-out MSE)")
    p.add_argument("--data", type=input_file, required=True, help="the dataset they were trained on (its held-out demos are used)")
    p.add_argument("--draws", type=Integer(4, 1000), default=8, help="noise draws of the dataset windows, and episode noise "
                   "keys of the agent (at least 4: the rule compares two means by their standard errors)")
    p.add_argument("--json", type=output_file, help="write the rows here (a file there is replaced)")
    return p


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    if args.json and args.json.resolve() in {p.resolve() for p in (*args.ckpt, args.data)}:
        raise StampError(f"--json {args.json} is one of the inputs; nothing was written: give another path")
    rows = [check(c, args.data, args.draws) for c in args.ckpt]
    print(table(rows))
    if args.json:
        replace_file(args.json, (json.dumps(rows, indent=1) + "\n").encode())
        print(f"wrote {args.json}")
    return 0


if __name__ == "__main__":
    run_main(main)
