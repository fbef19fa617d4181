"""Running one stage of a study and telling whether its outputs on disk are complete.

`execute` is the body of a Ray task: it runs the stage's program as a child process in the study's
folder (so a study stage is exactly the command a user would type), retries a failing program a bounded
number of times (a training resumes its latest.pt), and records the stage's settings when it starts
(started/<stage id>.json) and when it has finished (done/<stage id>.json, with the finish times of the
stages it read). A rerun of the study skips a stage whose record names the same settings, whose inputs
were not made again since, and whose outputs are valid, so a killed study loses at most the stages in
flight; a stage begun or finished with other settings is "changed" and never overwritten.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
import time
from datetime import datetime
from functools import partial
from pathlib import Path
from typing import Any

from stamp_ms.atomic_files import write_json_atomic
from stamp_ms.data.hdf5_format import content_fingerprint
from stamp_ms.source_version import source_commit
from stamp_ms.worker_lifetime import die_with_parent
from train.study_plan import STAGE_KINDS, Stage, parse_argv, stage_settings


def argv_value(stage: Stage, option: str) -> str:
    return stage.argv[stage.argv.index(option) + 1]


def record_path(stage_id: str, out: Path, which: str = "done") -> Path:
    """done/<id>.json (finished) or started/<id>.json (begun) of a stage."""
    return out / which / f"{stage_id}.json"


def log_path(stage: Stage, out: Path) -> Path:
    return out / "logs" / f"{stage.id}.log"


def read_json(path: Path) -> dict[str, Any]:
    """A record or report of the study; empty where it is missing or corrupt."""
    try:
        return json.loads(path.read_text())
    except (OSError, ValueError):
        return {}


def recorded_settings(stage: Stage, rec: dict[str, Any]) -> dict[str, Any]:
    """A record's settings as today's program would write them: an option added since the record was written takes its
    default (what the run did without it, e.g. collect's --images), so a study continues after an upgrade, while a
    recorded value is kept, so a changed default still counts as other settings. Records of the first version kept
    the argv only."""
    if "argv" not in rec:
        return rec["settings"]
    today = stage_settings(stage.kind, parse_argv(stage.kind, rec["argv"], f"the record of stage {stage.label}"))
    return {**today, **rec.get("settings", {})}


def outputs_valid(stage: Stage, out: Path) -> bool:
    """The dataset holds its demos; results.json / eval.json exist, parse and name this run (an evaluation: its seed
    and the checkpoint it read, so one copied from another variant's folder is not taken as done)."""
    try:
        if stage.kind == "collect":
            from stamp_ms.data import read_info

            return read_info(out / argv_value(stage, "--out")).num_demos >= int(argv_value(stage, "--episodes"))
        if stage.kind == "train":
            rel = Path(argv_value(stage, "--out"))
            run = out / rel
            r = json.loads((run / "results.json").read_text())
            # the checkpoint's only reader is the run's evaluation: once that is complete, a kept study (`keep`) has none
            checkpoint = (run / "latest.pt").is_file() or evaluation_complete(read_json(run / "eval.json"), rel / "latest.pt",
                                                                              int(argv_value(stage, "--seed")))
            return checkpoint and r["policy"] == argv_value(stage, "--policy") and r["seed"] == int(argv_value(stage, "--seed"))
        r = json.loads((out / argv_value(stage, "--json")).read_text())
        return evaluation_complete(r, Path(argv_value(stage, "--ckpt")), int(argv_value(stage, "--seed")))
    except Exception:  # missing, corrupt (DatasetError, JSON) or another run's: not valid
        return False


def evaluation_complete(report: dict[str, Any], checkpoint: Path, seed: int) -> bool:
    """eval.json says it finished every episode (true, not any truthy value), of this seed and checkpoint (paths relative
    to the study folder, as its stages give them)."""
    return (report.get("complete") is True and report.get("seed") == seed
            and Path(report.get("checkpoint", "")) == checkpoint)


def small_outputs(stage: Stage) -> list[str]:
    """What a finished stage made that the study's numbers need, without checkpoints (paths relative to the study)."""
    if stage.kind == "collect":  # a dataset is made again from the study file: its record keeps its fingerprint
        return []
    if stage.kind == "train":
        run = argv_value(stage, "--out")
        return [f"{run}/results.json", f"{run}/metrics.jsonl"]
    return [argv_value(stage, "--json")]


def keep_finished(stages: list[Stage], out: Path, to: Path) -> list[Stage]:
    """Copy the study file, and each done stage's record and small outputs, from `out` into `to`: a study folder
    without checkpoints, logs or datasets that a later `run` continues (copy it to a new --out) instead of starting
    again. The run collects each dataset again; one with the kept fingerprint counts as the same input."""
    import shutil

    kept = []
    to.mkdir(parents=True, exist_ok=True)
    shutil.copy2(out / "study.toml", to / "study.toml")
    for stage in stages:
        if state_on_disk(stage, out)[0] != "done":
            continue
        for rel in small_outputs(stage):
            (to / rel).parent.mkdir(parents=True, exist_ok=True)
            shutil.copy2(out / rel, to / rel)
        rec = read_json(record_path(stage.id, out))
        if stage.kind == "collect" and (out / argv_value(stage, "--out")).is_file():  # the data's own, also for old records
            rec["fingerprint"] = content_fingerprint(out / argv_value(stage, "--out"))
        write_json_atomic(record_path(stage.id, to), rec)
        kept.append(stage)
    return kept


def state_on_disk(stage: Stage, out: Path) -> tuple[str, str]:
    """(done | changed | todo, why): done is skipped, changed refused (its outputs are kept), todo run."""
    settings = stage.settings
    rec = read_json(record_path(stage.id, out))
    if not rec:
        started = read_json(record_path(stage.id, out, "started"))
        if started and recorded_settings(stage, started) != settings:
            return "changed", f"begun with other settings (started/{stage.id}.json), not finished"
        return "todo", ""
    if recorded_settings(stage, rec) != settings:
        return "changed", f"done before with other settings (done/{stage.id}.json)"
    for need, finished in rec.get("inputs", {}).items():
        if read_json(record_path(need, out)).get("finished") != finished:
            return "changed", f"its input ({need}) was made again after it ran"
    return ("done", "") if outputs_valid(stage, out) else ("todo", "")


def stage_env(stage: Stage) -> dict[str, str]:
    env = dict(os.environ)
    threads = str(max(1, int(stage.num_cpus)))  # the CPUs Ray gave the stage, not every core of the node
    env.update(OMP_NUM_THREADS=threads, MKL_NUM_THREADS=threads)
    env.setdefault("MUJOCO_GL", "egl")
    env.setdefault("PYOPENGL_PLATFORM", "egl")
    return env


def finished_record(stage: Stage, out: Path, wall: float, attempts: int) -> dict[str, Any]:
    """done/<id>.json of a stage that has just finished. A dataset made again with the fingerprint of the one recorded
    before (a kept study continued elsewhere) keeps that record's finish time, so the stages trained on it stay done."""
    now = datetime.now().isoformat(timespec="microseconds")
    rec = {"settings": stage.settings, "argv": list(stage.argv), "command": stage.shell,
           "inputs": {need: read_json(record_path(need, out)).get("finished") for need in stage.needs},
           "wall_s": round(wall, 1), "attempts": attempts, "commit": source_commit(), "finished": now}
    if stage.kind == "collect":
        rec["fingerprint"] = content_fingerprint(out / argv_value(stage, "--out"))
        before = read_json(record_path(stage.id, out))
        if before.get("fingerprint") == rec["fingerprint"] and before.get("finished"):
            rec.update(finished=before["finished"], made_again=now)
        elif before.get("fingerprint"):
            rec["previous_fingerprint"] = before["fingerprint"]
    return rec


def execute(stage: Stage, out: str, attempts: int, *upstream: dict[str, Any]) -> dict[str, Any]:
    """Run `stage` (after the stages it needs, whose results Ray passes in); never raises for a failing program."""
    out = Path(out)
    result = {"id": stage.id, "label": stage.label, "kind": stage.kind, "command": stage.shell}
    for u in upstream:
        if u["status"] != "done":
            return {**result, "status": "blocked", "reason": f"needs {u['label']}, which {u['status']}"}
    state, why = state_on_disk(stage, out)
    if state != "todo":  # Ray retried a stage that had finished (its worker was lost after the record), or it changed
        return {**result, "status": state, "reason": why, "skipped": True}
    log = log_path(stage, out)
    log.parent.mkdir(parents=True, exist_ok=True)
    write_json_atomic(record_path(stage.id, out, "started"), {"settings": stage.settings, "command": stage.shell})
    t0 = time.time()
    rc = None
    for attempt in range(1, attempts + 1):
        argv = list(stage.argv)
        if stage.kind == "train" and (out / argv_value(stage, "--out") / "latest.pt").is_file():
            argv.append("--resume")
        with log.open("a") as f:
            f.write(f"# attempt {attempt} of {attempts}, {time.strftime('%Y-%m-%d %H:%M:%S')}, in {out}: "
                    f"{stage.shell}{' --resume' if '--resume' in argv else ''}\n")
            f.flush()
            rc = subprocess.run([sys.executable, "-m", STAGE_KINDS[stage.kind].program, *argv], cwd=out, stdout=f, stderr=subprocess.STDOUT,
                                env=stage_env(stage), preexec_fn=partial(die_with_parent, os.getpid())).returncode
        if rc == 0 and outputs_valid(stage, out):
            wall = time.time() - t0
            rec = finished_record(stage, out, wall, attempt)
            write_json_atomic(record_path(stage.id, out), rec)
            if "previous_fingerprint" in rec:  # what was trained on the kept dataset is "changed" from the next run on
                return {**result, "status": "failed", "log": str(log), "log_tail": [],
                        "reason": "made again, it holds other data than the dataset the kept stages were trained on "
                                  "(another fingerprint); the stages that read it are refused from now on"}
            return {**result, "status": "done", "wall_s": wall, "attempts": attempt}
    lines = log.read_text(errors="replace").replace("\r", "\n").splitlines()  # progress bars redraw with \r
    tail = [line for line in lines if line.strip()][-3:]
    reason = f"exit {rc} after {attempts} attempt(s)" if rc else "finished without valid outputs"
    return {**result, "status": "failed", "reason": reason, "log": str(log), "log_tail": tail}
