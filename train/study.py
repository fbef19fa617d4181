"""Run a whole study (tasks x policies x seeds: collect, train, evaluate) on Ray, and report it as the paper's Table I.

  python train/study.py run studies/cpu.toml --out runs/study-cpu           # a local Ray inside this process
  python train/study.py run studies/paper.toml --out /shared/study --address auto   # join a running Ray cluster
  python train/study.py report runs/study-cpu                               # tables, CSV and charts of what finished
  python train/study.py keep runs/study-cpu --to results/study-cpu           # what finished, without checkpoints or datasets

Stages are Ray tasks with the CPUs (and on a cluster with GPUs, the GPU) they use: collect once per task,
train per (task, policy, seed), a final evaluation of each run's EMA weights. Each stage is the command
a user would type (datagen/collect.py, train/run.py, train/eval.py; logs/ has its output), run in --out,
which on a cluster must be storage every node shares. A rerun skips every stage whose outputs are
complete and were made with the same command, and resumes a training's latest.pt; a killed study loses
at most the stages in flight. A failing stage is retried ([study] retries), then reported by name with
its log; the stages that do not need it go on. Study files and clusters: docs/studies.md.
"""

from __future__ import annotations

import argparse
import sys
import time
import tomllib
from dataclasses import replace
from pathlib import Path
from typing import Any

from tqdm import tqdm

from stamp_ms.atomic_files import write_json_atomic, write_text_atomic
from stamp_ms.cli import DefaultsHelpFormatter, input_dir, input_file, output_dir, positive_int, run_main
from stamp_ms.errors import StampError
from stamp_ms.output_lock import exclusive_output
from train.study_plan import STAGE_KINDS, Stage, StudyConfig, check_task_names, load_study, plan_stages
from train.study_report import write_report
from train.study_stages import check_records, execute, keep_finished, state_on_disk


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="train/study.py", description=__doc__.split("\n\n")[0],
                                formatter_class=DefaultsHelpFormatter, epilog=__doc__.split("\n\n", 1)[1])
    sub = p.add_subparsers(dest="command", required=True)
    r = sub.add_parser("run", help="run (or continue) a study", formatter_class=DefaultsHelpFormatter)
    r.add_argument("study", type=input_file, help="study file, e.g. studies/cpu.toml")
    r.add_argument("--out", type=output_dir, required=True, help="the study's folder (shared storage on a cluster)")
    r.add_argument("--address", help="Ray cluster to join (auto, or ray://HOST:PORT); default: start a local Ray in this process")
    r.add_argument("--num-cpus", type=positive_int, help="CPUs of the local Ray (default: all cores)")
    r.add_argument("--dashboard", action="store_true", help="start the Ray dashboard (local Ray) and print its address")
    r.add_argument("--no-report", action="store_true", help="do not write the report at the end")
    k = sub.add_parser("keep", help="copy what finished, without checkpoints or datasets, into a folder that a later run continues", formatter_class=DefaultsHelpFormatter)
    k.add_argument("out", type=input_dir, help="the study's folder (--out of `run`)")
    k.add_argument("--to", type=output_dir, required=True, help="where to copy it (to continue: copy it to a new --out and `run` there)")
    t = sub.add_parser("report", help="Table I, CSV and bar charts from a study's folder", formatter_class=DefaultsHelpFormatter)
    t.add_argument("out", type=input_dir, help="the study's folder (--out of `run`)")
    t.add_argument("--to", type=output_dir, help="write table.md, table.csv and the charts here (default OUT/report)")
    return p


def main() -> int:
    args = build_parser().parse_args()
    if args.command == "report":
        if not (args.out / "study.toml").is_file():
            raise StampError(f"{args.out} holds no study.toml: give the --out folder of `train/study.py run`")
        md, files = write_report(args.out, args.to)
        print(md)
        print("wrote " + ", ".join(str(f) for f in files))
        return 0
    if args.command == "keep":
        if not (args.out / "study.toml").is_file():
            raise StampError(f"{args.out} holds no study.toml: give the --out folder of `train/study.py run`")
        cfg = load_study(args.out / "study.toml")
        check_keep_target(args.out, args.to, cfg.name)
        stages = plan_stages(cfg, "cpu")
        kept = keep_finished(stages, args.out, args.to)
        size = sum(f.stat().st_size for f in args.to.rglob("*") if f.is_file())
        print(f"kept {len(kept)} of {len(stages)} stages (their records and small outputs; no checkpoints or datasets): "
              f"{size / 2**20:.1f} MiB in {args.to}")
        return 0
    if args.address and (args.num_cpus or args.dashboard):
        raise StampError("--num-cpus and --dashboard apply to the local Ray; a cluster's are set by `ray start` "
                         "(its dashboard is on the head node, port 8265)")
    cfg = load_study(args.study)
    if (held := held_study_name(args.out)) not in (None, cfg.name):
        raise StampError(f"--out {args.out} holds study {held!r} (its study.toml), not {cfg.name!r}: a study folder holds one "
                         "study; give another --out")
    check_task_names(cfg, args.study)
    # every stage's options through its program's parser, and its records read, before Ray starts or a file is written
    check_records(plan_stages(cfg, "cpu"), args.out)
    args.out.mkdir(parents=True, exist_ok=True)
    with exclusive_output(args.out / "study", "a study driver"):
        return run_study(cfg, args)


def held_study_name(folder: Path) -> str | None:
    """The [study] name of FOLDER/study.toml; None where it holds none, or one that does not parse."""
    try:
        return tomllib.loads((folder / "study.toml").read_text())["study"]["name"]
    except (OSError, UnicodeDecodeError, tomllib.TOMLDecodeError, KeyError, TypeError):
        return None


def check_keep_target(out: Path, to: Path, name: str) -> None:
    """`keep` writes into a new or empty folder, or brings up to date an earlier keep of the same study; never into the
    study folder itself, nor over another study's records or other files."""
    if to.resolve() == out.resolve() or out.resolve() in to.resolve().parents:
        raise StampError(f"--to {to} is the study folder {out} or inside it: give a folder outside it")
    if to.is_dir() and any(to.iterdir()) and (held := held_study_name(to)) != name:
        what = f"study {held!r}" if held else "files of something else"
        raise StampError(f"--to {to} holds {what}, not study {name!r}; nothing was copied: give a new or empty folder (or an "
                         "earlier keep of this same study, which is brought up to date)")


def start_ray(args: argparse.Namespace) -> list[dict[str, float]]:
    """Start a local Ray or join a cluster; the resources of each alive node."""
    import ray

    if args.address:
        ray.init(address=args.address, log_to_driver=False)
    else:
        ctx = ray.init(num_cpus=args.num_cpus, include_dashboard=args.dashboard, log_to_driver=False)
        if args.dashboard:
            print(f"Ray dashboard: http://{ctx.dashboard_url}")
    return [n["Resources"] for n in ray.nodes() if n.get("Alive")]


def stage_device(cfg: StudyConfig, nodes: list[dict[str, float]]) -> str:
    has_gpu = any(n.get("GPU") for n in nodes)
    if cfg.device == "cuda" and not has_gpu:
        raise StampError("the study asks for device = \"cuda\" but the Ray cluster has no GPU; use device = \"auto\" or \"cpu\"")
    return "cuda" if cfg.device == "cuda" or (cfg.device == "auto" and has_gpu) else "cpu"


def fit_to_nodes(stages: list[Stage], nodes: list[dict[str, float]], local: bool) -> list[Stage]:
    """On a local Ray a stage asking for more CPUs than the machine has gets them all (its program still
    starts its processes); on a cluster a stage no node can hold would wait forever: refuse it."""
    biggest = max(n.get("CPU", 0) for n in nodes)
    fitted = []
    for s in stages:
        if s.num_cpus > biggest:
            if not local:
                raise StampError(f"stage {s.label} asks for {s.num_cpus:g} CPUs, more than any node of the cluster has "
                                 f"({biggest:g}); lower [{s.kind}] {STAGE_KINDS[s.kind].processes_option}")
            s = replace(s, num_cpus=float(biggest))
        if s.num_gpus and not any(n.get("GPU", 0) >= s.num_gpus and n.get("CPU", 0) >= s.num_cpus for n in nodes):
            raise StampError(f"stage {s.label} needs a GPU and {s.num_cpus:g} CPUs on one node; no node has both")
        fitted.append(s)
    return fitted


def run_study(cfg: StudyConfig, args: argparse.Namespace) -> int:
    out = args.out.resolve()
    keep_study_file(out, cfg)
    nodes = start_ray(args)
    import ray

    try:
        stages = fit_to_nodes(plan_stages(cfg, stage_device(cfg, nodes)), nodes, local=not args.address)
        results = drive(stages, cfg, out, nodes)
    except KeyboardInterrupt:
        print(f"\ninterrupted: finished stages are kept in {out}; run the same command again to continue "
              "(stages in flight start again, trainings from their latest.pt)", file=sys.stderr)
        return 130
    finally:
        ray.shutdown()
    bad = [r for r in results.values() if r["status"] in ("failed", "blocked", "changed")]
    for r in bad:
        print(f"{r['status']}: {r['label']}: {r.get('reason', '')}" + (f"\n  log: {r['log']}" if r.get("log") else "")
              + "".join(f"\n  | {line}" for line in r.get("log_tail", [])), file=sys.stderr)
    if not args.no_report:
        md, files = write_report(out)
        print(md)
        print("report: " + ", ".join(str(f) for f in files))
    print(f"{sum(r['status'] == 'done' for r in results.values())} of {len(stages)} stages done, {len(bad)} not"
          + (" (see above; fix the cause and run the same command again)" if bad else ""))
    return 1 if bad else 0


def keep_study_file(out: Path, cfg: StudyConfig) -> None:
    """OUT/study.toml is the study of the last run; an earlier, different one is kept beside it, dated."""
    path = out / "study.toml"
    if path.is_file() and path.read_text() != cfg.source:
        old = path.with_name(f"study.{time.strftime('%Y%m%d-%H%M%S', time.localtime(path.stat().st_mtime))}.toml")
        path.rename(old)
        print(f"note: {out} held another study file, kept as {old.name}; stages it finished with other settings are "
              "reported as changed, not redone")
    write_text_atomic(path, cfg.source)


# Which ready stage goes first when CPUs free up: a run's evaluation before the next training, so that a study
# stopped midway holds whole runs (train and eval) rather than many trainings waiting for their evaluations.
KIND_ORDER = {"eval": 0, "collect": 1, "train": 2}


def drive(stages: list[Stage], cfg: StudyConfig, out: Path, nodes: list[dict[str, float]]) -> dict[str, dict[str, Any]]:
    """Run every stage that is not done, each once the stages it needs have finished, evaluations first, with no more
    stages in flight than the cluster has CPUs for; report each as it finishes."""
    import ray

    remote = ray.remote(max_retries=2)(execute)  # Ray's retries: a lost worker or node; execute retries a failing program
    results: dict[str, dict[str, Any]] = {}
    waiting: list[Stage] = []
    for s in stages:
        state, why = state_on_disk(s, out)
        if state == "done":
            results[s.id] = {"id": s.id, "label": s.label, "status": "done", "skipped": True}
        elif state == "changed":
            results[s.id] = {"id": s.id, "label": s.label, "status": "changed",
                             "reason": f"{why}; its outputs are kept: use another --out for these settings, or delete the outputs "
                                       f"of this stage and of the stages after it, with their done/ and started/ records"}
        else:
            waiting.append(s)
    cpus = sum(n.get("CPU", 0) for n in nodes)
    skipped = sum(r.get("skipped", False) for r in results.values())
    print(f"study {cfg.name}: {len(stages)} stages ({cfg.num_runs} runs), {skipped} already done, {len(waiting)} to run; "
          f"Ray: {len(nodes)} node(s), {cpus:g} CPUs, {sum(n.get('GPU', 0) for n in nodes):g} GPUs; logs in {out / 'logs'}")
    status_file = out / "study_status.json"
    order = {s.id: i for i, s in enumerate(stages)}
    refs: dict[Any, Stage] = {}
    with tqdm(total=len(stages), initial=len(results), desc="stages", unit="stage", dynamic_ncols=True) as bar:
        while waiting or refs:
            ready = sorted((s for s in waiting if all(d in results for d in s.needs)), key=lambda s: (KIND_ORDER[s.kind], order[s.id]))
            busy = sum(refs[r].num_cpus for r in refs)
            for s in ready:
                if refs and busy + s.num_cpus > cpus:
                    break
                ref = remote.options(name=s.id, num_cpus=s.num_cpus, num_gpus=s.num_gpus).remote(
                    s, str(out), cfg.retries + 1, *(results[d] for d in s.needs))
                refs[ref] = s
                busy += s.num_cpus
                waiting.remove(s)
            if not refs:  # cannot happen for a planned study: every stage's needs are stages of the same plan
                raise RuntimeError(f"stages wait on stages outside the study: {[s.id for s in waiting]}")
            done, _ = ray.wait(list(refs), num_returns=1)
            s = refs.pop(done[0])
            try:
                r = ray.get(done[0])
            except ray.exceptions.RayTaskError as e:  # a bug or an environment problem in execute itself (not the program)
                r = {"id": s.id, "label": s.label, "status": "failed", "reason": f"{type(e.cause).__name__}: {e.cause}"}
            except ray.exceptions.RayError as e:  # the worker or node was lost more often than Ray retries
                r = {"id": s.id, "label": s.label, "status": "failed", "reason": f"Ray lost the stage: {type(e).__name__}"}
            results[s.id] = r
            took = f" in {r['wall_s']:.0f} s" if "wall_s" in r else ""
            bar.write(f"{time.strftime('%H:%M:%S')} {r['status']:>7}: {s.label}{took}{' — ' + r['reason'] if r.get('reason') else ''}")
            bar.update()
            write_json_atomic(status_file, {"stages": results})
    write_json_atomic(status_file, {"stages": results})
    return results


if __name__ == "__main__":
    run_main(main)
