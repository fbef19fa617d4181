"""One table of every GPU check (issue #27), from the JSON files that bench/gpu_check.sh's sections wrote.

  python bench/gpu_summary.py WORK_DIR --out OUT_DIR

Reads WORK_DIR/sections.tsv (name, exit status, seconds, per section) and WORK_DIR/json/*.json; writes
OUT_DIR/summary.md (the table, each target with met / NOT met, each failed section with its log's tail) and
OUT_DIR/gpu_check.json (every section's numbers as they were written). A missing number reads "-", never 0.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path
from typing import Any, Callable

from stamp_ms.atomic_files import write_json_atomic

# (what, target, how to read it from the sections' JSON, the test): the targets of issues #14, #15 and #27
Target = tuple[str, str, Callable[[dict], Any], Callable[[Any], bool]]


def _row(rows: list[dict], **match: Any) -> dict:
    return next((r for r in rows if all(r.get(k) == v for k, v in match.items())), {})


def _gpu_row(j: dict) -> dict:
    return next((r for r in j.get("maniskill", {}).get("rows", []) if "one process" in r.get("backend", "")), {})


def _episode_agreement(j: dict) -> str | None:
    """CPU (worker processes) vs GPU simulation on the same seeds: episodes with the same success and length."""
    cpu, gpu = j.get("eval_cpu", {}).get("per_episode"), j.get("eval_gpu", {}).get("per_episode")
    if not cpu or not gpu:
        return None
    by_seed = {e["seed"]: e for e in gpu}
    common = [e for e in cpu if e["seed"] in by_seed]
    success = sum(e["success"] == by_seed[e["seed"]]["success"] for e in common)
    length = sum(e["length"] == by_seed[e["seed"]]["length"] for e in common)
    gap = max(abs(e["episode_return"] - by_seed[e["seed"]]["episode_return"]) for e in common) if common else 0.0
    return f"{success}/{len(common)} same success, {length}/{len(common)} same length, largest return gap {gap:.3g}"


def _most_scenes(j: dict, name: str) -> dict:
    return max(j.get(name, {}).get("rows", []), key=lambda r: r.get("replay_envs", 0), default={})


def _latency(j: dict, preset: str, batch: int, key: str) -> float | None:
    return _row(j.get("latency", {}).get("ratios", []), preset=preset, batch=batch).get(key)


TARGETS: list[Target] = [
    ("ManiSkill GPU sim, 256 scenes, clouds + tiny STAMP: env-steps/s", ">= 5000", lambda j: _gpu_row(j).get("policy"), lambda v: v >= 5000),
    ("batched STAMP (streaming), paper preset, B = 256: chunks/s", ">= 1000",
     lambda j: _row(j.get("latency", {}).get("rows", []), preset="paper", batch=256, variant="stamp_stream").get("chunks_per_s"),
     lambda v: v >= 1000),
    ("streaming STAMP / FlowPolicy per chunk, paper, B = 256", "<= 1.0",
     lambda j: _latency(j, "paper", 256, "stream_over_flowpolicy_chunk"), lambda v: v <= 1.0),
    ("streaming STAMP / FlowPolicy per env step, paper, B = 256", "<= 1.0",
     lambda j: _latency(j, "paper", 256, "stream_over_flowpolicy_env_step"), lambda v: v <= 1.0),
    ("torch FPS on the device = Open3D (reference clouds)", "all",
     lambda j: (lambda a: f"{a['identical_to_open3d']}/{a['clouds']}" if a else None)(j.get("fps", {}).get("open3d_agreement")),
     lambda v: v.split("/")[0] == v.split("/")[1]),
    ("CPU vs GPU simulation, same seeds (the tiny STAMP trained there)", "reported", _episode_agreement, lambda v: True),
    ("batched replay of stored states, most scenes: episodes/s (one CPU scene: replay_cpu)", "reported",
     lambda j: _most_scenes(j, "replay_gpu").get("episodes_per_s"), lambda v: True),
    ("GPU-replayed clouds: share of points within 1 cm of the file's (CPU) clouds", ">= 0.99",
     lambda j: _most_scenes(j, "replay_gpu").get("mean_share_within_1cm"), lambda v: v >= 0.99),
]


def fmt(v: Any) -> str:
    if v is None:
        return "-"
    if isinstance(v, float):
        return f"{v:,.1f}" if abs(v) >= 10 else f"{v:.2f}"  # rates with one decimal, ratios with two
    return str(v)


def render(work: Path, j: dict[str, Any], sections: list[list[str]]) -> str:
    env = j.get("env", {})
    lines = [f"# GPU check: {env.get('device', 'unknown device')}", "",
             f"{env.get('when', '')}; python {env.get('python', '-')}, torch {env.get('torch', '-')}, numpy {env.get('numpy', '-')}, "
             f"sapien {env.get('sapien', '-')}, mani-skill {env.get('mani_skill', '-')}. Command: `bash bench/gpu_check.sh"
             f"{' --rehearsal' if env.get('rehearsal') else ''}`.", "", "## Targets", "",
             "| check | target | measured | |", "| --- | --- | --- | --- |"]
    for what, target, get, ok in TARGETS:
        try:
            v = get(j)
        except (KeyError, TypeError, StopIteration):
            v = None
        verdict = "" if v is None else ("met" if ok(v) else "NOT met")
        lines.append(f"| {what} | {target} | {fmt(v)} | {verdict} |")
    lines += ["", "## ManiSkill throughput (env-steps/s)", "", "| backend | envs | sim alone | with clouds | clouds + tiny STAMP |",
              "| --- | --- | --- | --- | --- |"]
    for r in j.get("maniskill", {}).get("rows", []):
        lines.append(f"| {r['backend']} | {r['envs']} | {fmt(r['sim'])} | {fmt(r['clouds'])} | {fmt(r['policy'])} |")
    lines += ["", "## Inference (chunks/s; stamp_stream / flowpolicy per chunk and per env step)", "",
              "| preset | batch | stamp_stream | stamp_full | flowpolicy | dp3 | stream/flow chunk | stream/flow env step |",
              "| --- | --- | --- | --- | --- | --- | --- | --- |"]
    lat = j.get("latency", {})
    for r in lat.get("ratios", []):
        cps = {v: _row(lat["rows"], preset=r["preset"], batch=r["batch"], variant=v).get("chunks_per_s")
               for v in ("stamp_stream", "stamp_full", "flowpolicy", "dp3")}
        lines.append(f"| {r['preset']} | {r['batch']} | " + " | ".join(fmt(cps[v]) for v in cps)
                     + f" | {r['stream_over_flowpolicy_chunk']:.2f} | {r['stream_over_flowpolicy_env_step']:.2f} |")
    lines += ["", "## Training (samples/s)", "", "| preset | precision | stamp | flowpolicy | dp3 | stamp / flowpolicy step time |",
              "| --- | --- | --- | --- | --- | --- |"]
    for name in sorted(k for k in j if k.startswith("train_")):
        t = j[name]
        sps = {r["policy"]: r["samples_per_s"] for r in t.get("rows", [])}
        preset, precision = name.split("_")[1], name.split("_")[2] if name.count("_") > 1 else "fp32"
        lines.append(f"| {preset} | {precision} | {fmt(sps.get('stamp'))} | {fmt(sps.get('flowpolicy'))} | {fmt(sps.get('dp3'))} | "
                     f"{fmt(t.get('stamp_over_flowpolicy'))} |")
    lines += ["", "## Replay of stored states (bench/maniskill_replay.py)", "",
              "| backend | episodes | episodes/s | steps/s | clouds bit-equal to the file's | share of points within 1 cm | max agent_pos diff |",
              "| --- | --- | --- | --- | --- | --- | --- |"]
    for name in ("replay_gpu", "replay_cpu"):
        for r in j.get(name, {}).get("rows", []):
            lines.append(f"| {r['backend']} | {r['episodes']} | {fmt(r['episodes_per_s'])} | {fmt(r['steps_per_s'])} | "
                         f"{r['clouds_bit_equal']}/{r['clouds_compared']} | {r['mean_share_within_1cm']:.4f} (min {r['min_share_within_1cm']:.4f}) | "
                         f"{r['max_agent_pos_diff']:.2g} |")
    for name in ("eval_gpu", "eval_cpu"):
        e = j.get(name)
        if e:
            lines.append(f"\n{name}: {e.get('backend', '-')}, {e['successes']}/{e['episodes']} successes, "
                         f"{e.get('cloud_lost_episodes', '-')} ended by an empty cloud, mean length "
                         f"{e['mean_episode_length']:.1f}, {e['env_steps_per_s']:.1f} env-steps/s, plan call median {e['latency_ms']['median']:.2f} ms")
    lines += ["", "## Sections", "", "| section | exit | seconds |", "| --- | --- | --- |"]
    lines += [f"| {name} | {rc}{' (timed out)' if rc in ('124', '137') else ''} | {secs} |" for name, rc, secs in sections]
    for name, rc, _ in sections:
        if rc != "0" and not rc.startswith("not run"):
            log = work / "logs" / f"{name}.log"
            tail = log.read_text(errors="replace").replace("\r", "\n").splitlines()[-12:] if log.is_file() else ["(no log)"]
            lines += ["", f"### {name}: exit {rc}", "", "```", *tail, "```"]
    return "\n".join(lines) + "\n"


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("work", type=Path, help="bench/gpu_check.sh's work folder (sections.tsv, json/, logs/)")
    p.add_argument("--out", type=Path, required=True, help="where summary.md and gpu_check.json go")
    args = p.parse_args()
    j = {}
    for f in sorted((args.work / "json").glob("*.json")):
        try:
            j[f.stem] = json.loads(f.read_text())
        except ValueError:
            j[f.stem] = {"unreadable": str(f)}
    tsv = args.work / "sections.tsv"
    sections = [line.split("\t") for line in tsv.read_text().splitlines() if line] if tsv.is_file() else []
    args.out.mkdir(parents=True, exist_ok=True)
    write_json_atomic(args.out / "gpu_check.json", {"sections": sections, **j})  # first: the numbers come back whatever follows
    try:
        md = render(args.work, j, sections)
    except Exception:  # a section's JSON of an unexpected shape: the numbers are in gpu_check.json
        import traceback

        md = f"# GPU check: the table could not be made\n\n```\n{traceback.format_exc()}```\n\nThe numbers are in gpu_check.json.\n"
    (args.out / "summary.md").write_text(md)
    print(md)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
