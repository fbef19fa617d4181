"""Evaluation throughput of each policy beside collection throughput of the same task, in one run.

  python bench/eval_throughput.py [--task button-press] [--workers 2] [--episodes 4] [--preset tiny] [--json out.json]

collection: `collect()` of --episodes expert episodes with --workers processes (wall clock, start-up
            and writing included), env steps/s
evaluation: `RolloutEvaluator.run` (what train/eval.py and the training-time rollouts run) of each
            policy with --workers environment processes, --episodes episodes run to their step limit
            (so every policy steps as many frames), env steps/s; the policies are trained for 2 steps
            on the collected demos (throughput does not depend on how well they act)
Targets (issue #15): STAMP's evaluation >= FlowPolicy's, and >= 0.7 x collection, for tiny STAMP on
MetaWorld with 2 workers.
"""

from __future__ import annotations

import argparse
import os
import sys
import tempfile
import time
from pathlib import Path

from datagen.collection import CollectConfig, collect
from stamp_ms.atomic_files import write_json_atomic
from stamp_ms.checkpoint import checkpoint_dataset
from stamp_ms.cli import DefaultsHelpFormatter, output_file, positive_int, run_main
from stamp_ms.data import read_info
from stamp_ms.models import POLICIES, make_config
from train.rollout.evaluation import RolloutEvaluator, rollout_spec
from train.trainer import TrainConfig, Trainer


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0], formatter_class=DefaultsHelpFormatter,
                                epilog=__doc__.split("\n\n", 1)[1])
    p.add_argument("--suite", default="metaworld", help="suite of the evaluated task")
    p.add_argument("--task", default="button-press", help="evaluated task")
    p.add_argument("--workers", type=positive_int, default=2, help="collection processes and evaluation environments")
    p.add_argument("--episodes", type=positive_int, default=4, help="episodes collected, and evaluated per policy")
    p.add_argument("--preset", default="tiny", choices=["tiny", "small", "paper"], help="model size of every policy")
    p.add_argument("--policies", nargs="+", default=list(POLICIES), choices=POLICIES, help="policies to measure")
    p.add_argument("--json", type=output_file, help="also write the table as JSON here")
    return p


def main() -> int:
    args = build_parser().parse_args()
    cfg = CollectConfig.suite_default(args.suite, args.task)
    rows = []
    with tempfile.TemporaryDirectory() as tmp:
        data = Path(tmp) / "demos.h5"
        t0 = time.perf_counter()
        s = collect(cfg, data, args.episodes, workers=args.workers, valid_fraction=0.0)
        collection = s.steps / (time.perf_counter() - t0)
        rows.append({"what": f"collection ({args.workers} processes)", "env_steps_per_s": collection})
        spec = rollout_spec({"dataset": checkpoint_dataset(read_info(data))}, str(data))
        with RolloutEvaluator(spec, args.workers) as ev:
            for policy_name in args.policies:
                tcfg = TrainConfig(data=str(data), out=str(Path(tmp) / policy_name), steps=2, batch_size=16, warmup_steps=1,
                                   eval_every=0)
                trainer = Trainer(tcfg, make_config(policy_name, args.preset))
                trainer.train(progress=False)
                res = ev.run(trainer.ema.model, args.episodes, seed=0, stop_on_success=False, progress=False).summary()
                rows.append({"what": f"evaluation, {policy_name}/{args.preset} ({args.workers} envs)", "policy": policy_name,
                             "env_steps_per_s": res["env_steps_per_s"], "plan_ms_median": res["latency_ms"]["median"],
                             "observe_ms_median": res["latency_ms"]["observe_only_median"], "episodes": res["episodes"]})
                print(f"  {policy_name}: {res['env_steps_per_s']:.1f} env steps/s", flush=True)
    print(f"\n{args.suite}/{cfg.task}, {args.episodes} episodes of {cfg.max_steps} steps, {os.cpu_count()} CPUs")
    print(f"{'measure':<44}{'env steps/s':>12}{'plan ms':>9}{'frame ms':>10}")
    for r in rows:
        print(f"{r['what']:<44}{r['env_steps_per_s']:>12.1f}{r.get('plan_ms_median', float('nan')):>9.2f}"
              f"{r.get('observe_ms_median', float('nan')):>10.2f}")
    rate = {r["policy"]: r["env_steps_per_s"] for r in rows if "policy" in r}
    targets = {}
    if "stamp" in rate:
        targets["stamp_over_collection"] = rate["stamp"] / collection
        print(f"\nstamp / collection = {targets['stamp_over_collection']:.2f} (target >= 0.7)", end="")
        if "flowpolicy" in rate:
            targets["stamp_over_flowpolicy"] = rate["stamp"] / rate["flowpolicy"]
            print(f"; stamp / flowpolicy = {targets['stamp_over_flowpolicy']:.2f} (target >= 1.0)", end="")
        print()
    if args.json:
        write_json_atomic(args.json, {"command": "python bench/eval_throughput.py " + " ".join(sys.argv[1:]), "suite": args.suite,
                                      "task": cfg.task, "workers": args.workers, "cpus": os.cpu_count(),
                                      "rows": rows, **targets})
    return 0


if __name__ == "__main__":
    run_main(main)
