"""Frame-shared stretches against i.i.d. windows: the same step budget and seeds, stretch lengths side by side.

  python scripts/stretch_study.py [--tasks button-press drawer-open] [--stretches 1 4 16] [--seeds 0]
      [--steps 200] [--batch-size 32] [--out runs/stretch_study] [--markdown docs/stretch-study.md]

A stretch of 1 is DP3's batch of independent windows; longer stretches share their frames' encodings
(`stamp_ms/data/stretch_batches.py`). For each task it collects the demos once (`datagen/collect.py`, a
held-out share in mask/valid), then trains tiny STAMP with `train/run.py` once per (stretch, seed) and
reads what the run measured at its end: the held-out action MSE (mask/valid demos) and the success rate
of the EMA weights on fresh evaluation episodes. A rerun skips runs whose results.json exists. The table
it prints (and writes with --markdown) is docs/stretch-study.md.
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

from stamp_ms import cli
from stamp_ms.atomic_files import replace_file, write_json_atomic, write_text_atomic
from stamp_ms.cli import DefaultsHelpFormatter
from stamp_ms.data.hdf5_format import split_masks
from stamp_ms.doc_blocks import filled_doc
from stamp_ms.errors import StampError
from train.study_rules import success_drop

ROOT = Path(__file__).resolve().parents[1]


def run(cmd: list[str], log: Path) -> None:
    with log.open("w") as f:
        r = subprocess.run([sys.executable, *cmd], cwd=ROOT, stdout=f, stderr=subprocess.STDOUT)
    if r.returncode:
        raise SystemExit(f"{' '.join(cmd[:2])} failed (exit {r.returncode}); see {log}")


def final_metrics(run_dir: Path) -> dict[str, float]:
    """The last evaluation the run logged (the one at its end)."""
    rows = [json.loads(line) for line in (run_dir / "metrics.jsonl").read_text().splitlines()]
    last = [r for r in rows if "eval/val_action_mse" in r][-1]
    speed = [r["train/samples_per_s"] for r in rows if "train/samples_per_s" in r]
    return {"step": last["step"], "val_action_mse": last["eval/val_action_mse"],
            "success_rate": last["eval/success_rate"], "windows_per_s": sorted(speed)[len(speed) // 2]}


def wall_seconds(run_dir: Path) -> float:
    """The run's wall time; NaN for a run finished by an earlier study stopped before it noted the time."""
    wall = run_dir / "wall_s.txt"
    return float(wall.read_text()) if wall.exists() else float("nan")


def study(args: argparse.Namespace) -> list[dict]:
    rows = []
    for task in args.tasks:
        data = args.out / f"{task}.h5"
        if not data.exists() and not args.report_only:
            print(f"collecting {args.episodes} {task} demos", flush=True)
            run(["datagen/collect.py", "--suite", "metaworld", "--task", task, "--episodes", str(args.episodes),
                 "--workers", "2", "--valid-fraction", str(args.valid_fraction), "--out", str(data)], args.out / f"{task}.log")
        for seed in args.seeds:
            for stretch in args.stretches:
                run_dir = args.out / task / f"stretch{stretch}_seed{seed}"
                if args.report_only and not (run_dir / "results.json").exists():
                    continue
                if not (run_dir / "results.json").exists():
                    t0 = time.perf_counter()
                    run(["train/run.py", "--data", str(data), "--policy", "stamp", "--preset", "tiny", "--steps", str(args.steps),
                         "--batch-size", str(args.batch_size), "--stretch", str(stretch), "--seed", str(seed),
                         "--lr", "2e-3", "--warmup-steps", str(args.steps // 10), "--cfm-delta-t", "0.1",
                         "--teacher", "eval-ema", "--inpaint-prob", "0.25",  # STAMP's defaults when the study ran (issue #23)
                         "--eval-every", "0", "--rollout-episodes", str(args.eval_episodes), "--rollout-envs", "2",
                         "--final-episodes", "0", "--video-episodes", "0", "--out", str(run_dir)], args.out / f"{task}_{run_dir.name}.log")
                    write_text_atomic(run_dir / "wall_s.txt", f"{time.perf_counter() - t0:.1f}\n")
                row = {"task": task, "stretch": stretch, "seed": seed, "eval_episodes": args.eval_episodes,
                       **final_metrics(run_dir), "wall_s": wall_seconds(run_dir)}
                rows.append(row)
                print(f"{task} stretch {stretch} seed {seed}: held-out MSE {row['val_action_mse']:.4f}, "
                      f"success {row['success_rate']:.2f}, {row['windows_per_s']:.1f} windows/s", flush=True)
    return rows


def paired_gap(rows: list[dict], task: str, stretch: int, base: int) -> tuple[float, float, int] | None:
    """Mean and standard error over seeds of MSE(stretch) - MSE(base): the same seed means the same
    initial weights and demos, so the per-seed difference is the fair comparison."""
    by_seed = {r["seed"]: r["val_action_mse"] for r in rows if r["task"] == task and r["stretch"] == base}
    gaps = np.array([r["val_action_mse"] - by_seed[r["seed"]] for r in rows
                     if r["task"] == task and r["stretch"] == stretch and r["seed"] in by_seed])
    if len(gaps) < 2:
        return None
    return float(gaps.mean()), float(gaps.std(ddof=1) / np.sqrt(len(gaps))), len(gaps)


def successes(rows: list[dict], task: str, stretch: int) -> tuple[int, int]:
    """Successful and total evaluation episodes over all seeds."""
    rs = [r for r in rows if r["task"] == task and r["stretch"] == stretch]
    return round(sum(r["success_rate"] * r["eval_episodes"] for r in rs)), sum(r["eval_episodes"] for r in rs)


def table(rows: list[dict], args: argparse.Namespace) -> str:
    """One row per (task, stretch): means over seeds, and the paired gap to the first stretch (i.i.d. windows
    when it is 1). A stretch learns as well as that baseline when its MSE gap is at most two standard errors
    and its success rate is not lower by more than two standard errors."""
    base = args.stretches[0]
    lines = ["| task | stretch | seeds | held-out action MSE (mean ± sd) | MSE gap to stretch "
             f"{base} (mean ± se) | as well as stretch {base} | success (EMA) | windows/s | run wall (s) |",
             "| --- | --- | --- | --- | --- | --- | --- | --- | --- |"]
    for task in args.tasks:
        for stretch in args.stretches:
            rs = [r for r in rows if r["task"] == task and r["stretch"] == stretch]
            if not rs:
                lines.append(f"| {task} | {stretch} | 0 | not run | | | not run | | |")
                continue
            mse = np.array([r["val_action_mse"] for r in rs])
            sd = f" ± {mse.std(ddof=1):.4f}" if len(rs) > 1 else ""
            gap = paired_gap(rows, task, stretch, base) if stretch != base else None
            ok, n = successes(rows, task, stretch)
            gap_cell, verdict = ("", "") if gap is None else (
                f"{gap[0]:+.4f} ± {gap[1]:.4f} ({gap[2]} seeds)",
                "yes" if gap[0] <= 2 * gap[1] and not success_drop(successes(rows, task, base), (ok, n)) else "no")
            lines.append(f"| {task} | {stretch} | {len(rs)} | {mse.mean():.4f}{sd} | {gap_cell} | {verdict} | "
                         f"{ok / n:.2f} ({ok}/{n}) | {sum(r['windows_per_s'] for r in rs) / len(rs):.1f} | "
                         f"{sum(r['wall_s'] for r in rs) / len(rs):.0f} |")
    return "\n".join(lines)


MARKERS = ("<!-- study table: scripts/stretch_study.py -->", "<!-- end study table -->")


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0], formatter_class=DefaultsHelpFormatter)
    p.add_argument("--tasks", nargs="+", default=["button-press", "drawer-open"], help="MetaWorld tasks, each its own demos")
    p.add_argument("--stretches", nargs="+", type=cli.positive_int, default=[1, 4, 16],
                   help="stretch lengths to compare (1: i.i.d. windows, the reference)")
    p.add_argument("--seeds", nargs="+", type=cli.seed, default=[0], help="training seeds; a verdict needs 2 or more")
    p.add_argument("--steps", type=cli.positive_int, default=200, help="optimiser steps per run, the same for every stretch")
    p.add_argument("--batch-size", type=cli.positive_int, default=32, help="windows per batch, the same for every stretch")
    p.add_argument("--episodes", type=cli.Integer(2), default=12, help="demos collected per task")
    p.add_argument("--valid-fraction", type=cli.Real(0.0, 1.0, low_open=True, high_open=True), default=0.17,
                   help="share of demos held out for the action MSE")
    p.add_argument("--eval-episodes", type=cli.positive_int, default=20, help="fresh episodes per run for the success rate")
    p.add_argument("--out", type=cli.output_dir, default="runs/stretch_study",
                   help="folder of the demos, the runs and study.json; a rerun skips finished runs")
    p.add_argument("--report-only", action="store_true", help="tabulate the finished runs (others: 'not run'), start none")
    p.add_argument("--markdown", type=cli.replaceable_file, help="write the table here (between the study markers)")
    return p


def main() -> int:
    args = build_parser().parse_args()
    if args.markdown:
        filled_doc(args.markdown, MARKERS, "")  # refused before hours of runs, not after
    if not split_masks([f"demo_{i}" for i in range(args.episodes)], args.valid_fraction, 0)[1]:  # as collect splits
        raise StampError(f"--valid-fraction {args.valid_fraction:g} of --episodes {args.episodes} holds out no demo (it "
                         "rounds to 0, and one must train), so no run would measure a held-out MSE: give more episodes or "
                         "a larger fraction")
    args.out = args.out.resolve()
    args.out.mkdir(parents=True, exist_ok=True)
    rows = study(args)
    settings = {k: str(v) if isinstance(v, Path) else v for k, v in vars(args).items()}
    write_json_atomic(args.out / "study.json", {"settings": settings, "runs": rows})
    text = table(rows, args)
    print(text)
    if args.markdown:
        replace_file(args.markdown, filled_doc(args.markdown, MARKERS, text))
        print(f"wrote {args.markdown}")
    return 0


if __name__ == "__main__":
    cli.run_main(main)
