"""The README's benchmark tables, rendered from the benchmarks' JSON so that no number is typed by hand.

  python scripts/bench_tables.py [--latency docs/results/bench/latency.json]
      [--eval docs/results/bench/eval_throughput.json] [--readme README.md] [--check]

Rewrites what stands between `<!-- bench-tables:start -->` and `<!-- bench-tables:end -->` in the
README from `bench/latency.py --json` and `bench/eval_throughput.py --json` outputs (each carries
the command that made it). `--check` changes nothing and exits 1 where the README differs (a test runs
it); a README without the block, or a JSON file that is not a benchmark's output, is an error (exit 2)
that says what to do.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

from stamp_ms import cli
from stamp_ms.atomic_files import replace_file
from stamp_ms.cli import DefaultsHelpFormatter
from stamp_ms.doc_blocks import filled_doc
from stamp_ms.errors import StampError

REPO = Path(__file__).resolve().parents[1]
START, END = "<!-- bench-tables:start -->", "<!-- bench-tables:end -->"


def latency_tables(d: dict) -> str:
    rows = {(r["preset"], r["batch"], r["variant"]): r for r in d["rows"]}
    # Presets, batches and variants in the order bench/latency.py measured them.
    keys = list(dict.fromkeys((r["preset"], r["batch"]) for r in d["rows"]))
    variants = list(dict.fromkeys(r["variant"] for r in d["rows"]))
    ratio = {(r["preset"], r["batch"]): r for r in d["ratios"]}
    head = "| preset | batch | " + " | ".join(variants) + " | stream / flowpolicy |\n|" + " --- |" * (len(variants) + 3)
    out = [f"`{d['command']}` on {d['device']}, N = {d['num_points']} points, untrained weights, median of "
           f"{d['rows'][0]['calls']} calls.", "", "Per action chunk (ms; one planning call for `batch` environments):", "", head]
    for k in keys:
        cells = " | ".join(f"{rows[(*k, v)]['chunk_median_ms']:.2f}" for v in variants)
        out.append(f"| {k[0]} | {k[1]} | {cells} | {ratio[k]['stream_over_flowpolicy_chunk']:.2f} |")
    out += ["", "Per executed env step (ms; every frame taken in, a chunk planned every `n_act` steps, through the "
            "evaluation's agent):", "", head]
    for k in keys:
        cells = " | ".join(f"{rows[(*k, v)]['env_step_ms']:.2f}" for v in variants)
        out.append(f"| {k[0]} | {k[1]} | {cells} | {ratio[k]['stream_over_flowpolicy_env_step']:.2f} |")
    return "\n".join(out)


def eval_table(d: dict) -> str:
    out = [f"`{d['command']}` on {d['cpus']} CPUs, {d['suite']}/{d['task']}, {d['workers']} workers:", "",
           "| measure | env steps/s | plan ms (median) | frame-only ms (median) |", "| --- | --- | --- | --- |"]
    for r in d["rows"]:
        plan = f"{r['plan_ms_median']:.2f}" if "plan_ms_median" in r else ""
        frame = f"{r['observe_ms_median']:.2f}" if "observe_ms_median" in r else ""
        out.append(f"| {r['what']} | {r['env_steps_per_s']:.1f} | {plan} | {frame} |")
    ratios = [f"{name} = {d[key]:.2f}" for key, name in (("stamp_over_collection", "STAMP / collection"),
                                                          ("stamp_over_flowpolicy", "STAMP / FlowPolicy")) if key in d]
    return "\n".join(out + ["", "; ".join(ratios) + "."] if ratios else out)


def read_bench(path: Path, keys: tuple[str, ...]) -> dict:
    """A benchmark's --json output, with the keys its table reads; anything else is refused with what to rerun."""
    try:
        d = json.loads(path.read_text(encoding="utf-8"))
    except (OSError, ValueError) as e:
        raise StampError(f"{path} cannot be read as JSON ({e}): rerun its benchmark with --json") from None
    missing = [k for k in keys if not isinstance(d, dict) or k not in d]
    if missing:
        raise StampError(f"{path} lacks {', '.join(missing)}: it is not the --json output of the benchmark its table is "
                         "made from; rerun that benchmark with --json")
    return d


def render(latency: Path, evaluation: Path) -> str:
    return "\n\n".join([latency_tables(read_bench(latency, ("command", "device", "num_points", "rows", "ratios"))),
                        eval_table(read_bench(evaluation, ("command", "cpus", "suite", "task", "workers", "rows")))])


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0], formatter_class=DefaultsHelpFormatter,
                                epilog=__doc__.split("\n\n", 1)[1])
    # string defaults: argparse checks a default with its type only when it is a string
    p.add_argument("--latency", type=cli.input_file, default=str(REPO / "docs/results/bench/latency.json"),
                   help="the --json output of bench/latency.py")
    p.add_argument("--eval", type=cli.input_file, default=str(REPO / "docs/results/bench/eval_throughput.json"),
                   help="the --json output of bench/eval_throughput.py")
    p.add_argument("--readme", type=cli.replaceable_file, default=str(REPO / "README.md"),
                   help="the doc whose bench-tables block is rewritten")
    p.add_argument("--check", action="store_true", help="exit 1 if the README's tables differ from the JSON")
    return p


def main() -> int:
    args = build_parser().parse_args()
    new = filled_doc(args.readme, (START, END), render(args.latency, args.eval))
    if args.check:
        if new != args.readme.read_bytes():
            print(f"{args.readme}'s benchmark tables differ from {args.latency} / {args.eval}; "
                  "run `python scripts/bench_tables.py` and commit", file=sys.stderr)
            return 1
        return 0
    replace_file(args.readme, new)
    print(f"wrote the benchmark tables of {args.readme}")
    return 0


if __name__ == "__main__":
    cli.run_main(main)
