"""--wandb mirrors the training scalars to W&B (offline here: no account, no network); without it wandb stays unloaded."""

import json
import os
import subprocess
import sys

import pytest

from tests.conftest import REPO

pytestmark = pytest.mark.slow  # trains twice


def wandb_history(path) -> list[dict]:
    """The history rows of a .wandb file: a LevelDB-style log (7-byte file header, 32 KiB blocks, records
    with a 7-byte header: crc32, length, type FULL/FIRST/MIDDLE/LAST) of wandb_internal_pb2.Record."""
    from wandb.proto import wandb_internal_pb2 as pb

    buf, pos, pending, rows = path.read_bytes(), 7, b"", []
    while pos + 7 <= len(buf):
        if 32768 - pos % 32768 < 7:
            pos += 32768 - pos % 32768  # a block's tail too short for a header is padding
            continue
        length, kind = int.from_bytes(buf[pos + 4:pos + 6], "little"), buf[pos + 6]
        pending += buf[pos + 7:pos + 7 + length]
        pos += 7 + length
        if kind in (1, 4):  # FULL or LAST: a whole record
            rec = pb.Record()
            rec.ParseFromString(pending)
            pending = b""
            if rec.WhichOneof("record_type") == "history":
                rows.append({i.key or "/".join(i.nested_key): json.loads(i.value_json) for i in rec.history.item})
    return rows


def test_wandb_offline_mirrors_the_logged_scalars_and_a_resume_continues_the_run(small_dataset, tmp_path):
    out = tmp_path / "run"
    env = {**os.environ, "WANDB_MODE": "offline", "WANDB_SILENT": "true"}
    common = ["train/run.py", "--data", small_dataset, "--preset", "tiny", "--batch-size", "16", "--lr", "1e-3",
              "--warmup-steps", "2", "--eval-every", "0", "--rollout-episodes", "0", "--final-episodes", "0",
              "--wandb", "--wandb-project", "stamp-test", "--out", out]
    for steps, more in ((10, []), (20, ["--resume"])):
        r = subprocess.run([sys.executable, *map(str, common), "--steps", str(steps), *more], cwd=REPO, env=env,
                           capture_output=True, text=True, timeout=600)
        assert r.returncode == 0, r.stderr[-2000:]
    run_id = (out / "wandb_run_id").read_text().strip()
    runs = sorted((out / "wandb").glob(f"offline-run-*-{run_id}"))
    assert len(runs) == 2, "the resumed training logs to the same W&B run id"
    logged: dict[int, dict] = {}  # W&B keeps one row per step: the train and eval lines of a step merge
    for line in (out / "metrics.jsonl").read_text().splitlines():
        m = json.loads(line)
        logged.setdefault(m.pop("step"), {}).update({k: v for k, v in m.items() if k != "epoch"})
    mirrored = [row for run in runs for row in wandb_history(next(run.glob("*.wandb")))]
    assert [row["_step"] for row in mirrored] == sorted(logged) and len(logged) >= 2
    for row in mirrored:
        assert {k: v for k, v in row.items() if not k.startswith("_")} == logged[row["_step"]], row["_step"]


def test_without_the_flag_wandb_is_never_imported(small_dataset, tmp_path):
    code = ("import sys; from tests.train.conftest import tiny_checkpoint; "
            f"tiny_checkpoint({str(small_dataset)!r}, __import__('pathlib').Path({str(tmp_path / 'run')!r}), steps=2); "
            "assert 'wandb' not in sys.modules, 'wandb was imported'")
    r = subprocess.run([sys.executable, "-c", code], cwd=REPO, capture_output=True, text=True, timeout=600)
    assert r.returncode == 0, r.stderr[-2000:]
