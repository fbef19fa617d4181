"""Running one stage of a study and telling whether its outputs on disk are complete.

`execute` is the body of a Ray task: it runs the stage's program as a child process in the study's
folder (so a study stage is exactly the command a user would type), retries a failing program a bounded
number of times (a training resumes its latest.pt), and records the stage's settings when it starts
(started/<stage id>.json) and when it has finished (done/<stage id>.json, with the finish times of the
stages it read). A rerun of the study skips a stage whose record names the same settings, whose inputs
were not made again since, and whose outputs are valid, so a killed study loses at most the stages in
flight; a stage begun or finished with other settings is "changed" and never overwritten.

A record is read strictly (read_stage_record): a damaged one is an error naming it, not a stage run again
or left out without a word. Its readers (read_object, record_field) also check a run's results.json and
eval.json for the rule scripts and the report (train/study_rules.py:read_run).
"""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
import time
from datetime import datetime
from functools import partial
from pathlib import Path
from typing import Any, Callable

from stamp_ms.atomic_files import write_json_atomic
from stamp_ms.data.hdf5_format import content_fingerprint
from stamp_ms.errors import StampError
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
    """A stage's output as the check of whether it is valid reads it: empty where it is missing, corrupt or not an object
    (the stage then runs again). Records that a wrong reading would misreport are read by read_stage_record."""
    try:
        data = json.loads(path.read_text())
    except (OSError, ValueError):
        return {}
    return data if isinstance(data, dict) else {}


class BadRecord(Exception):
    """What is wrong with a study's JSON record (a stage's done/ or started/ record, a run's results.json or eval.json,
    study_status.json); its reader adds the path and what to do: `advice` where the usual remedy would not help."""

    def __init__(self, what: str, advice: str = "") -> None:
        super().__init__(what)
        self.advice = advice


_MISSING = object()


def read_object(path: Path) -> dict[str, Any] | None:
    """The JSON object in `path`; None where there is no file. Anything else is a BadRecord: read as missing, a damaged
    record would make its stage run again or its run look pending; read as it is, a traceback."""
    try:
        data = json.loads(path.read_bytes())
    except FileNotFoundError:
        return None
    except OSError as e:
        raise BadRecord(f"cannot be read ({e.strerror or e})") from None
    except ValueError as e:  # also bytes that are not UTF-8
        raise BadRecord(f"is not valid JSON (cut short?): {e}") from None
    if not isinstance(data, dict):
        raise BadRecord(f"holds {show(data)}, not the JSON object the study writes there")
    return data


def record_field(obj: dict[str, Any], key: str, ok: Callable[[Any], bool], expected: str, where: str = "") -> Any:
    """obj[key], where `ok` accepts it (a BadRecord naming the key, as `where.key`, otherwise)."""
    name = f"{where}.{key}" if where else key
    if (v := obj.get(key, _MISSING)) is _MISSING:
        raise BadRecord(f"{name} is missing ({expected} expected)")
    if not ok(v):
        raise BadRecord(f"{name} is {show(v)}, not {expected}")
    return v


def is_number(v: Any) -> bool:
    return isinstance(v, (int, float)) and not isinstance(v, bool)  # JSON's true is no number


def is_whole(v: Any) -> bool:
    return isinstance(v, int) and not isinstance(v, bool)


def show(v: Any, limit: int = 40) -> str:
    """A JSON value as the file spells it, cut to a readable length."""
    text = json.dumps(v, default=str)
    return text if len(text) <= limit else text[:limit - 3] + "..."


# The fields of a done/ or started/ record that the study reads, each where present: (key, accepts, what it must be).
STAGE_RECORD_FIELDS: tuple[tuple[str, Callable[[Any], bool], str], ...] = (
    ("settings", lambda v: isinstance(v, dict), "an object"),
    ("argv", lambda v: isinstance(v, list) and all(isinstance(a, str) for a in v), "a list of strings"),
    ("inputs", lambda v: isinstance(v, dict) and all(t is None or isinstance(t, str) for t in v.values()),
     "an object of stage ids and finish times"),
    ("wall_s", lambda v: is_number(v) and 0 <= v < float("inf"), "a number of seconds"),
    ("finished", lambda v: isinstance(v, str), "a time"),
)


def read_stage_record(path: Path) -> dict[str, Any] | None:
    """A stage's done/ or started/ record (record_path); None where there is none. A damaged one (not an object, without
    settings or argv, a field of another type) is a StampError naming it, before anything is run or copied: read as
    it is it raised a traceback part-way, read as missing its stage ran again or was left out without a word."""
    try:
        rec = read_object(path)
        if rec is not None:
            if "settings" not in rec and "argv" not in rec:
                raise BadRecord("it has neither settings nor argv")
            for key, ok, expected in STAGE_RECORD_FIELDS:
                if key in rec:
                    record_field(rec, key, ok, expected)
    except BadRecord as e:
        readers = path.parent.name == "done" and not path.name.startswith("eval-")  # an evaluation's outputs have none
        raise StampError(f"{path} is damaged ({e}); delete it and its stage runs again"
                         + ("; delete the done/ records of the stages that read its outputs too, or they count as changed"
                            if readers else "")) from None
    return rec


def check_records(stages: list[Stage], out: Path) -> None:
    """Read every stage's done/ and started/ record, so that a damaged one is named before the study starts (Ray, the
    first stage), not once it runs."""
    for stage in stages:
        for which in ("done", "started"):
            read_stage_record(record_path(stage.id, out, which))


def finish_time(stage_id: str, out: Path) -> str | None:
    """When the stage finished (its done/ record), as the records of the stages that read its outputs keep it."""
    return (read_stage_record(record_path(stage_id, out)) or {}).get("finished")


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
    again. The run collects each dataset again; one with the kept fingerprint counts as the same input. Every stage is
    checked, and every record read, before the first file is copied: a damaged one leaves `to` as it was."""
    done = [s for s in stages if state_on_disk(s, out)[0] == "done"]
    records = {}
    for stage in done:
        rec = read_stage_record(record_path(stage.id, out))
        if stage.kind == "collect" and (out / argv_value(stage, "--out")).is_file():  # the data's own, also for old records
            rec["fingerprint"] = content_fingerprint(out / argv_value(stage, "--out"))
        for rel in small_outputs(stage):
            if not (out / rel).is_file():
                raise StampError(f"{out / rel} is missing, though {record_path(stage.id, out)} says its stage finished; "
                                 "nothing was copied: delete that record (its stage runs again) and keep again")
        records[stage.id] = rec
    to.mkdir(parents=True, exist_ok=True)
    shutil.copy2(out / "study.toml", to / "study.toml")
    for stage in done:
        for rel in small_outputs(stage):
            (to / rel).parent.mkdir(parents=True, exist_ok=True)
            shutil.copy2(out / rel, to / rel)
        write_json_atomic(record_path(stage.id, to), records[stage.id])
    return done


def state_on_disk(stage: Stage, out: Path) -> tuple[str, str]:
    """(done | changed | todo, why): done is skipped, changed refused (its outputs are kept), todo run. A damaged record
    of the stage or of an input is a StampError (read_stage_record)."""
    settings = stage.settings
    rec = read_stage_record(record_path(stage.id, out))
    if rec is None:
        started = read_stage_record(record_path(stage.id, out, "started"))
        if started is not None and recorded_settings(stage, started) != settings:
            return "changed", f"begun with other settings (started/{stage.id}.json), not finished"
        return "todo", ""
    if recorded_settings(stage, rec) != settings:
        return "changed", f"done before with other settings (done/{stage.id}.json)"
    for need, finished in rec.get("inputs", {}).items():
        if finish_time(need, out) != finished:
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
           "inputs": {need: finish_time(need, out) for need in stage.needs},
           "wall_s": round(wall, 1), "attempts": attempts, "commit": source_commit(), "finished": now}
    if stage.kind == "collect":
        rec["fingerprint"] = content_fingerprint(out / argv_value(stage, "--out"))
        before = read_stage_record(record_path(stage.id, out)) or {}
        if before.get("fingerprint") == rec["fingerprint"] and before.get("finished"):
            rec.update(finished=before["finished"], made_again=now)
        elif before.get("fingerprint"):
            rec["previous_fingerprint"] = before["fingerprint"]
    return rec


STALE_TRAINING = ("results.json", "best.pt", "metrics.jsonl", "learning_curve.png")


def clear_stale_training(run: Path) -> None:
    """Before a train stage that has no latest.pt to resume: remove what an earlier training left in its own run folder
    (a kept study keeps results.json and the log without the checkpoint; `delete it and its stage runs again`), which
    train/run.py would otherwise refuse as another run's. The folder is the stage's alone."""
    if (run / "latest.pt").is_file():
        return
    for name in STALE_TRAINING:
        (run / name).unlink(missing_ok=True)
    shutil.rmtree(run / "tb", ignore_errors=True)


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
    if stage.kind == "train":
        clear_stale_training(out / argv_value(stage, "--out"))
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
