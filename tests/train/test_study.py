"""train/study.py: study files checked by the programs' own parsers; what "done" means (settings, inputs);
Table I's arithmetic on synthetic runs; a real local-Ray study end to end (studies/cpu-smoke.toml plus a
task that does not exist), a driver killed mid-study and rerun, report on a missing cell. Ray starts three
times in this file (about 5 s each); the two full studies take ~2 minutes each on 2 cores."""

import dataclasses
import json
import os
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

from stamp_ms.atomic_files import write_json_atomic
from stamp_ms.errors import StampError
from tests.conftest import REPO
from train.study_plan import load_study, plan_stages, run_dir
from train.study_report import Cell, render, write_report
from train.study_stages import clear_stale_training, execute, keep_finished, read_json, record_path, state_on_disk

SMOKE = Path(REPO) / "studies" / "cpu-smoke.toml"


def smoke_with_missing_task(tmp_path: Path) -> Path:
    """cpu-smoke plus an Adroit group whose expert weights are missing, so that one collect stage fails (a misspelt
    task is refused before the study starts: test_a_misspelt_task_or_key_is_refused_before_anything_runs)."""
    path = tmp_path / "smoke.toml"
    path.write_text(SMOKE.read_text() + '\n[[groups]]\nname = "Broken"\nsuite = "adroit"\ntasks = ["door"]\n'
                    '\n[collect.adroit]\nexpert-weights = "/no/such/weights.npz"\n')
    return path


def study_cli(*args, **kw) -> subprocess.Popen | subprocess.CompletedProcess:
    cmd = [sys.executable, "train/study.py", *map(str, args)]
    if kw.pop("background", False):
        return subprocess.Popen(cmd, cwd=REPO, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    return subprocess.run(cmd, cwd=REPO, capture_output=True, text=True, timeout=900)


def stage_processes(out: Path) -> list[int]:
    """Processes working in the study's folder: its stages (each runs with the folder as its cwd)."""
    pids = []
    for proc in Path("/proc").glob("[0-9]*"):
        try:
            if Path(os.readlink(proc / "cwd")) == out:
                pids.append(int(proc.name))
        except OSError:
            pass
    return pids


@pytest.mark.parametrize("name", ["paper", "cpu", "cpu-smoke", "stamp-diagnosis"])
def test_shipped_studies_plan_with_the_programs_own_parsers(name):
    cfg = load_study(Path(REPO) / "studies" / f"{name}.toml")
    stages = plan_stages(cfg, "cpu")
    assert len(stages) == len(cfg.tasks) * (1 + 2 * len(cfg.policies) * len(cfg.seeds))
    assert {s.kind for s in stages} == {"collect", "train", "eval"}
    ids = {s.id for s in stages}
    assert len(ids) == len(stages) and all(set(s.needs) <= ids for s in stages)
    if name == "cpu":  # docs/results/cpu-study.md ran at stretch 16 (the default then, 4 now): the file says so
        for s in (s for s in stages if s.kind == "train"):
            assert s.argv[s.argv.index("--stretch") + 1] == "16" and s.argv[s.argv.index("--n-act") + 1] == "3"
            if "--policy stamp" in " ".join(s.argv):
                assert s.argv[s.argv.index("--teacher") + 1] == "eval-ema"
    if name == "paper":  # the paper's protocol: 34 MetaWorld + 3 Adroit tasks, 3 policies, seeds 0-2
        assert [len(g.tasks) for g in cfg.groups] == [21, 4, 4, 5, 3] and cfg.num_runs == 333
        for s in (s for s in stages if s.kind == "train" and "--policy stamp" in " ".join(s.argv)):  # not left to defaults
            named = {a: s.argv[i + 1] for i, a in enumerate(s.argv[:-1])}
            assert (named["--teacher"], named["--cfm-delta-t"], named["--inpaint-prob"], named["--stretch"]) == ("online", "0.1", "0.0", "4")


def test_variants_add_their_own_train_options_and_run_under_their_names(tmp_path):
    """Issue #23: [variants.NAME] = a policy and options on top of [train] and [train.<policy>]; its runs, stage ids and
    settings are its own; a variant without a known policy, or named like a policy, is refused."""
    path = tmp_path / "v.toml"
    path.write_text(SMOKE.read_text().replace('policies = ["stamp", "dp3"]', 'policies = ["stamp", "lean"]')
                    + '\n[variants.lean]\npolicy = "stamp"\nno-pyramid = true\npolicy-set = ["num_points=64"]\n')
    cfg = load_study(path)
    assert cfg.arm("lean") == ("stamp", {"no-pyramid": True, "policy-set": ["num_points=64"]}) and cfg.arm("stamp") == ("stamp", {})
    train = {s.id: s for s in plan_stages(cfg, "cpu") if s.kind == "train"}
    lean = next(s for i, s in train.items() if "-lean-seed" in i)
    plain = next(s for i, s in train.items() if "-stamp-seed" in i)
    assert "runs/metaworld/button-press/lean/seed0" in lean.argv and lean.argv[lean.argv.index("--policy") + 1] == "stamp"
    assert lean.settings["no_pyramid"] and lean.settings["policy_set"] == ["num_points=64"] and not plain.settings["no_pyramid"]
    for extra, match in (('\n[variants.odd]\nno-pyramid = true\n', "needs policy"), ('\n[variants.dp3]\npolicy = "stamp"\n', "not a policy")):
        path.write_text(SMOKE.read_text() + extra)
        with pytest.raises(StampError, match=match):
            load_study(path)


def test_a_study_option_the_program_does_not_know_is_refused_before_anything_runs(tmp_path):
    bad = tmp_path / "bad.toml"
    bad.write_text(SMOKE.read_text().replace("batch-size = 16", "batch-sise = 16"))
    with pytest.raises(StampError, match=r"train/run.py refuses these options: .*--batch-sise"):
        plan_stages(load_study(bad), "cpu")
    bad.write_text(SMOKE.read_text().replace("episodes = 3", "episodes = 3\nout = 'x.h5'"))
    with pytest.raises(StampError, match=r"\[collect\] sets \['out'\]"):
        plan_stages(load_study(bad), "cpu")


@pytest.mark.parametrize("edit, message", [
    (("[train.stamp]", "[train.stmap]"), r"unknown \[train\] sub-table key\(s\) \['stmap'\]"),
    (("retries = 1", "retry = 1"), r"unknown \[study\] key\(s\) \['retry'\]"),
    (("episodes = 3\n", ""), r"\[collect\] needs episodes"),
    (("save-every = 4", "save-every = 4\ndevice = 'cuda'"), r"\[train\] sets \['device'\]"),
])
def test_a_study_file_mistake_is_refused_not_ignored(tmp_path, edit, message):
    bad = tmp_path / "bad.toml"
    bad.write_text(SMOKE.read_text().replace(*edit, 1))
    with pytest.raises(StampError, match=message):
        plan_stages(load_study(bad), "cpu")


@pytest.mark.parametrize("edit, message", [
    (('policies = ["stamp", "dp3"]', 'policies = ["stamp", "stamp"]'), "a policy or a seed is listed twice"),
    (("seeds = [0]", "seeds = [0, 0]"), "a policy or a seed is listed twice"),
    (("seeds = [0]", "seeds = [0.5]"), r"\[study\] seeds must be a list of integers, got \[0.5\]"),
    (("seeds = [0]", 'seeds = ["a"]'), r"\[study\] seeds must be a list of integers"),
    (("retries = 1", 'retries = "two"'), r"\[study\] retries must be an integer, got 'two'"),
    (('policies = ["stamp", "dp3"]', 'policies = "stamp"'), r"\[study\] policies must be a list of strings, got 'stamp'"),
    (('tasks = ["button-press"]', 'tasks = "button-press"'), r"\[\[groups\]\] tasks must be a list of strings"),
    (("[[groups]]", "[groups]"), r"groups must be tables written \[\[groups\]\]"),
    (('policies = ["stamp", "dp3"]', 'policies = ["stamp", ".."]\n[variants.".."]\npolicy = "dp3"'), "not file-name-safe"),
    (('policies = ["stamp", "dp3"]', 'policies = ["stamp", "a/b"]\n[variants."a/b"]\npolicy = "dp3"'), "not file-name-safe"),
])
def test_a_study_file_of_wrong_types_or_unsafe_names_is_refused(tmp_path, edit, message):
    """A value of the wrong type is named rather than read letter by letter or rounded, and a run folder never leaves
    --out (a variant's name is a folder name)."""
    assert edit[0] in SMOKE.read_text()
    bad = tmp_path / "bad.toml"
    text = SMOKE.read_text().replace(*edit, 1)
    if "[variants" in edit[1]:  # a [variants] table goes after the [study] table's keys: move it to the end
        head, variant = edit[1].split("\n", 1)
        text = SMOKE.read_text().replace(edit[0], head, 1) + "\n" + variant + "\n"
    bad.write_text(text)
    with pytest.raises(StampError, match=message):
        load_study(bad)
    bad.write_bytes(b"\xff\xfe[study]")
    with pytest.raises(StampError, match="is not a UTF-8 text file"):
        load_study(bad)


def fake_finished_training(out: Path, stage, collect_finished: str = "t0") -> None:
    """The records and outputs a finished train stage leaves (the checkpoint's content is not read)."""
    run = out / stage.argv[stage.argv.index("--out") + 1]
    run.mkdir(parents=True)
    (run / "latest.pt").write_bytes(b"")
    write_json_atomic(run / "results.json", {"policy": "stamp", "seed": 0})
    write_json_atomic(record_path(stage.needs[0], out), {"settings": {}, "finished": collect_finished})
    write_json_atomic(record_path(stage.id, out), {"settings": stage.settings, "inputs": {stage.needs[0]: collect_finished}})


@pytest.mark.slow
def test_a_misspelt_task_or_key_is_refused_before_anything_runs(tmp_path):
    """Issue #26: a task no suite has, or a [train] key run.py does not know, is refused with the key to fix and the
    nearest right one, before Ray starts or a folder is made."""
    typo = tmp_path / "typo.toml"
    typo.write_text(SMOKE.read_text() + '\n[[groups]]\nname = "Typo"\nsuite = "metaworld"\ntasks = ["buton-press"]\n')
    r = study_cli("run", typo, "--out", tmp_path / "out")
    assert r.returncode == 2 and "[[groups]] 'Typo': unknown metaworld task 'buton-press'" in r.stderr, r.stderr
    key = tmp_path / "key.toml"
    key.write_text(SMOKE.read_text().replace("batch-size = 16", "bacth-size = 16"))
    r = study_cli("run", key, "--out", tmp_path / "out")
    assert r.returncode == 2 and "[train] bacth-size (did you mean batch-size?)" in r.stderr, r.stderr
    assert "Traceback" not in r.stderr and not (tmp_path / "out").exists()


def test_a_folder_of_another_study_is_refused_before_anything_runs(tmp_path):
    """A study folder holds one study: --out of another name is refused, nothing in it touched (the same study with an
    edited file goes on; its older file is kept beside, dated)."""
    out = tmp_path / "out"
    out.mkdir()
    (out / "study.toml").write_text(Path(REPO, "studies", "cpu.toml").read_text())
    r = study_cli("run", SMOKE, "--out", out)
    assert r.returncode == 2 and "holds study 'cpu' (its study.toml), not 'cpu-smoke'" in r.stderr, r.stderr
    assert sorted(p.name for p in out.iterdir()) == ["study.toml"]


def test_done_means_same_settings_same_inputs_and_valid_outputs(tmp_path):
    train = lambda path, device="cpu": next(s for s in plan_stages(load_study(path), device) if s.id.startswith("train-")
                                            and "stamp" in s.id)
    fake_finished_training(tmp_path, train(SMOKE))
    assert state_on_disk(train(SMOKE), tmp_path)[0] == "done"
    assert state_on_disk(train(SMOKE, "cuda"), tmp_path)[0] == "done"  # how it runs is not what it measures
    edited = tmp_path / "edited.toml"
    edited.write_text(SMOKE.read_text().replace("steps = 12", "steps = 24"))
    assert state_on_disk(train(edited), tmp_path) == ("changed", f"done before with other settings (done/{train(SMOKE).id}.json)")
    rec = read_json(record_path(train(SMOKE).id, tmp_path))
    older = {**rec, "argv": list(train(SMOKE).argv), "settings": {k: v for k, v in rec["settings"].items() if k != "bf16"}}
    write_json_atomic(record_path(train(SMOKE).id, tmp_path), older)  # recorded before --bf16 existed: its default, done
    assert state_on_disk(train(SMOKE), tmp_path)[0] == "done"
    older["settings"]["stretch"] = 16  # a recorded value is kept: run with another (an older default), not the same
    write_json_atomic(record_path(train(SMOKE).id, tmp_path), older)
    assert state_on_disk(train(SMOKE), tmp_path)[0] == "changed"
    write_json_atomic(record_path(train(SMOKE).id, tmp_path), rec)
    write_json_atomic(record_path(train(SMOKE).needs[0], tmp_path), {"settings": {}, "finished": "t1"})  # its data collected again since
    assert state_on_disk(train(SMOKE), tmp_path)[0] == "changed"
    record_path(train(SMOKE).id, tmp_path).unlink()  # killed mid-training, then the file was edited: never resumed into it
    write_json_atomic(record_path(train(SMOKE).id, tmp_path, "started"), {"settings": train(SMOKE).settings})
    assert state_on_disk(train(SMOKE), tmp_path)[0] == "todo"
    assert state_on_disk(train(edited), tmp_path)[0] == "changed"


def test_an_evaluation_is_done_only_with_its_own_seed_and_checkpoint(tmp_path):
    stages = plan_stages(load_study(SMOKE), "cpu")
    train = next(s for s in stages if s.id.startswith("train-") and "stamp" in s.id)
    ev = next(s for s in stages if s.kind == "eval" and s.needs == (train.id,))
    fake_finished_training(tmp_path, train)
    write_json_atomic(record_path(train.id, tmp_path), {**read_json(record_path(train.id, tmp_path)), "finished": "t1"})
    write_json_atomic(record_path(ev.id, tmp_path), {"settings": ev.settings, "inputs": {train.id: "t1"}})
    report = tmp_path / ev.argv[ev.argv.index("--json") + 1]
    good = {"complete": True, "seed": int(ev.argv[ev.argv.index("--seed") + 1]), "checkpoint": ev.argv[ev.argv.index("--ckpt") + 1]}
    (report.parent / "latest.pt").unlink()  # a kept study: the train stage is done by its complete evaluation
    for record, state in ((good, "done"), ({**good, "checkpoint": "./" + good["checkpoint"]}, "done"),
                          ({**good, "checkpoint": "runs/elsewhere/latest.pt"}, "todo"),
                          ({**good, "seed": good["seed"] + 1}, "todo"), ({**good, "complete": "yes"}, "todo")):
        write_json_atomic(report, record)
        assert state_on_disk(ev, tmp_path)[0] == state_on_disk(train, tmp_path)[0] == state, record


def test_a_damaged_done_or_started_record_is_named_not_a_traceback(tmp_path):
    """Issue P5 of the fifth probe: a record that is not an object, lacks settings and argv, or holds inputs of another
    type raised KeyError or AttributeError in `run` and `keep` (or was taken as missing); each is named, with the fix."""
    stages = plan_stages(load_study(SMOKE), "cpu")
    train = next(s for s in stages if s.id.startswith("train-") and "stamp" in s.id)
    fake_finished_training(tmp_path, train)
    assert state_on_disk(train, tmp_path)[0] == "done"
    good = read_json(record_path(train.id, tmp_path))
    for which, record, why in (("done", [], r"holds \[\], not the JSON object"), ("done", {"wall_s": "slow"}, "it has neither settings nor argv"),
                               ("done", {**good, "inputs": [1]}, r"inputs is \[1\], not an object of stage ids and finish times"),
                               ("done", {**good, "settings": []}, r"settings is \[\], not an object"),
                               ("done", {**good, "argv": "--steps 3"}, 'argv is "--steps 3", not a list of strings'),
                               ("done", b'{"settings": {', r"is not valid JSON \(cut short\?\)"),
                               ("started", {"command": "python train/run.py"}, "it has neither settings nor argv")):
        path = record_path(train.id, tmp_path, which)
        if which == "started":  # read only while the stage has no done/ record
            record_path(train.id, tmp_path).unlink()
            path.parent.mkdir(exist_ok=True)
        path.write_bytes(record if isinstance(record, bytes) else json.dumps(record).encode())
        with pytest.raises(StampError, match=why) as e:
            state_on_disk(train, tmp_path)
        assert str(e.value).startswith(f"{path} is damaged (") and "; delete it and its stage runs again" in str(e.value)
        assert ("the stages that read its outputs too" in str(e.value)) == (which == "done")  # its evaluation read them
        write_json_atomic(record_path(train.id, tmp_path), good)


def test_run_names_a_damaged_record_before_ray_starts(tmp_path):
    out = tmp_path / "out"
    stage = plan_stages(load_study(SMOKE), "cpu")[-1]
    record_path(stage.id, out).parent.mkdir(parents=True)
    record_path(stage.id, out).write_text("[]")
    r = study_cli("run", SMOKE, "--out", out)
    assert r.returncode == 2 and r.stderr == f"error: {record_path(stage.id, out)} is damaged (holds [], not the JSON object " \
        "the study writes there); delete it and its stage runs again\n", r.stderr
    assert sorted(p.name for p in out.iterdir()) == ["done"]  # no study.toml, study_status.json or logs: nothing started


def test_keep_checks_every_stage_before_it_copies_a_file(tmp_path):
    """Issue P5: a damaged record of a later stage left a half-copied --to (339 files in the probe), and a [] record was
    left out without a word; now nothing is copied and the record is named."""
    out, to = tmp_path / "out", tmp_path / "kept"
    stages = plan_stages(load_study(SMOKE), "cpu")
    train = next(s for s in stages if s.id.startswith("train-") and "stamp" in s.id)
    fake_finished_training(out, train)
    (out / "study.toml").write_text(SMOKE.read_text())
    metrics = out / train.argv[train.argv.index("--out") + 1] / "metrics.jsonl"
    metrics.write_text("{}\n")
    assert [s.id for s in keep_finished(stages, out, tmp_path / "first")] == [train.id]  # what the damage below would stop
    last = record_path(stages[-1].id, out)  # eval of the last run: checked after the train stage above is copied
    last.parent.mkdir(exist_ok=True)
    for record, why in (([], r"holds \[\]"), ({"wall_s": "slow"}, "neither settings nor argv"),
                        ({"settings": stages[-1].settings, "inputs": [1]}, r"inputs is \[1\]")):
        last.write_text(json.dumps(record))
        with pytest.raises(StampError, match=why):
            keep_finished(stages, out, to)
        assert not to.exists()
    r = study_cli("keep", out, "--to", to)
    assert r.returncode == 2 and f"error: {last} is damaged (inputs is [1]" in r.stderr and "Traceback" not in r.stderr, r.stderr
    assert not to.exists()
    last.unlink()
    metrics.unlink()  # a done stage without its small outputs: named, nothing copied (FileNotFoundError part-way before)
    with pytest.raises(StampError, match=f"{metrics} is missing, though .* says its stage finished; nothing was copied"):
        keep_finished(stages, out, to)
    assert not to.exists()


def finished_records(out: Path) -> list[Path]:
    """The smoke study with seeds 0 and 1, every run with the records its stages write (synthetic numbers: STAMP 1 of 2
    successes at seed 0, 2 of 2 at seed 1): what `report` reads. The run folders, STAMP's first."""
    out.mkdir()
    (out / "study.toml").write_text(SMOKE.read_text().replace("seeds = [0]", "seeds = [0, 1]"))
    cfg = load_study(out / "study.toml")
    runs = []
    for stage in plan_stages(cfg, "cpu"):
        write_json_atomic(record_path(stage.id, out), {"settings": stage.settings, "wall_s": 60.0})
    for policy in cfg.policies:
        for seed in cfg.seeds:
            rel = run_dir("metaworld", "button-press", policy, seed)
            runs.append(out / rel)
            who = {"policy": policy, "seed": seed, "suite": "metaworld"}
            write_json_atomic(out / rel / "results.json", {**who, "held_out": [{"step": 12, "epoch": 1, "val_action_mse": 0.5}],
                              "paper_style": {"success_rate": 0.5, "best": [{"step": 12, "epoch": 1, "success_rate": 0.5}],
                                              "evaluations": 1, "episodes_per_evaluation": 2}})
            write_json_atomic(out / rel / "eval.json", {**who, "complete": True, "checkpoint": f"{rel}/latest.pt", "episodes": 2,
                                                        "successes": 1 + seed, "success_rate": (1 + seed) / 2})
    return runs


STAMP_ROW = "| MetaWorld Easy | button-press | stamp | 2 of 2 | 50.0 ± 0.0 | 75.0 ± 35.4 |"


@pytest.mark.parametrize("damage, why", [
    (("eval", []), r"eval.json: holds \[\], not the JSON object"),  # AttributeError before
    (("eval", {"complete": True}), r"eval.json: episodes is missing"),  # KeyError before
    (("eval", {"complete": True, "episodes": 2, "successes": "high"}), r'eval.json: successes is "high", not a whole number'),
    (("results", None), "results.json: holds null"),  # TypeError before
    (("results", {"paper_style": {}}), r"results.json: paper_style.success_rate is missing"),  # KeyError before
    (("results", {"paper_style": {"success_rate": float("nan")}}), r"paper_style.success_rate is NaN, not a number from 0 to 1"),
    (("copy", None), "eval.json: is the record of seed 0, not of this run's 1"),  # 50.0 ± 0.0, "2 of 2" before
])
def test_report_reads_a_runs_records_with_the_rule_scripts_checks(tmp_path, damage, why):
    """Issue P4 of the fifth probe: the report indexed whatever JSON a record held (tracebacks), and counted an eval.json
    copied from another seed's folder; now each damaged record is a one-line error naming it and the fix, and no
    report is written."""
    out = tmp_path / "out"
    stamp0, stamp1 = finished_records(out)[:2]
    assert STAMP_ROW in write_report(out)[0]
    what, content = damage
    if what == "copy":
        shutil.copy(stamp0 / "eval.json", stamp1 / "eval.json")
    else:
        (stamp1 / f"{what}.json").write_text(json.dumps(content))
    shutil.rmtree(out / "report")
    with pytest.raises(StampError, match=why) as e:
        write_report(out)
    stage = "train" if what == "results" else "eval"
    assert str(e.value).startswith(str(stamp1)) and str(e.value).endswith(
        f"remove it and rerun its {stage} stage (train/study.py run {out / 'study.toml'} --out {out})")
    assert not (out / "report").exists()


def test_report_names_a_damaged_status_or_done_record_and_counts_only_this_runs_evaluation(tmp_path):
    """Issue P4: study_status.json or a done/ record that is not an object, or a wall_s that is not a number, raised a
    traceback; an eval.json counts only when complete for this run's seed and checkpoint (as `run` takes it)."""
    out = tmp_path / "out"
    stamp1 = finished_records(out)[1]
    status, done = out / "study_status.json", record_path("eval-metaworld-button-press-stamp-seed1", out)
    for path, record, why in ((status, [1], r"holds \[1\]"), (status, {"stages": {"x": []}}, r"stages.x is \[\], not an object"),
                              (status, {"stages": {"x": {"status": 5}}}, "stages.x.status is 5, not a string"),
                              (done, [], r"holds \[\]"), (done, {"settings": {}, "wall_s": "slow"}, 'wall_s is "slow", not a number')):
        path.write_text(json.dumps(record))
        with pytest.raises(StampError, match=why) as e:
            write_report(out)
        advice = (f"delete it: the next train/study.py run {out / 'study.toml'} --out {out} writes it again" if path == status
                  else "delete it and its stage runs again")
        assert str(e.value).startswith(f"{path} is damaged (") and str(e.value).endswith(advice), str(e.value)
        path.unlink()
    r = study_cli("report", out)  # with the damaged records deleted, the report is written again
    assert r.returncode == 0 and STAMP_ROW in r.stdout, r.stderr
    ev = json.loads((stamp1 / "eval.json").read_text())
    del ev["checkpoint"]  # complete, but not saying of which checkpoint: not counted (the eval stage runs again)
    (stamp1 / "eval.json").write_text(json.dumps(ev))
    md = write_report(out)[0]
    assert "| MetaWorld Easy | button-press | stamp | 1 of 2 | seed 1 missing: eval.json is not a complete evaluation of this " \
           "run's seed and latest.pt |" in md
    (stamp1 / "eval.json").write_text("[]")
    r = study_cli("report", out)
    assert r.returncode == 2 and r.stderr.startswith(f"error: {stamp1 / 'eval.json'}: holds [], not the JSON object"), r.stderr
    assert "Traceback" not in r.stderr


def test_table_i_averages_tasks_per_seed_and_never_over_holes(tmp_path):
    cfg = load_study(SMOKE)
    cfg.seeds = [0, 1]
    cfg.groups = [dataclasses.replace(cfg.groups[0], tasks=("button-press", "drawer-close"))]  # the smoke study has one
    rate = {("button-press", 0): 0.2, ("button-press", 1): 0.4, ("drawer-close", 0): 0.6, ("drawer-close", 1): 1.0}
    cells = [Cell("MetaWorld Easy", "metaworld", t, p, s, paper_style=rate[t, s], best=2, evaluations=2, episodes_per_evaluation=10,
                  final_ema=rate[t, s] / 2, final_episodes=20) for t in ("button-press", "drawer-close") for p in cfg.policies
             for s in cfg.seeds]
    md, rows = render(cfg, cells)
    # per seed the mean over the 2 tasks: 40 and 70 -> 55.0 ± 21.2 (final EMA: half)
    assert "| MetaWorld Easy | stamp | 2 × 2 | 55.0 ± 21.2 | 27.5 ± 10.6 | best 2 of 2 × 10 in training; 20 final | " \
           "92.3 ± 2.6 (its 21 tasks) |" in md
    assert "| MetaWorld Easy | drawer-close | dp3 | 2 of 2 | 80.0 ± 28.3 | 40.0 ± 14.1 |" in md
    assert "group,MetaWorld Easy,metaworld,,stamp,2,2,4,55.0,21.21,27.5,10.61,2,2,10,20,92.3,2.6," in rows
    cells[0].problem = "changed: train (done before with other settings)"  # its old numbers must not count
    md, rows = render(cfg, cells)
    assert "| MetaWorld Easy | stamp | 2 × 2 | incomplete (1 of 4 runs without a number) |" in md
    assert "| MetaWorld Easy | button-press | stamp | 1 of 2 | seed 0 changed: train (done before with other settings) |" in md
    assert "group,MetaWorld Easy,metaworld,,stamp,2,2,3,,,,," in rows


def test_a_study_without_rollouts_in_training_has_a_report(tmp_path):
    """The diagnosis trains without rollouts (held-out MSE instead): its runs have a final number and no paper-style one,
    which the report says, rather than calling the runs incomplete or failing."""
    cfg = load_study(SMOKE)
    cells = [Cell("MetaWorld Easy", "metaworld", t, p, s, final_ema=0.25, final_episodes=20) for g in cfg.groups for t in g.tasks
             for p in cfg.policies for s in cfg.seeds]
    md, rows = render(cfg, cells)
    assert f"| MetaWorld Easy | {cfg.policies[0]} | " in md and "— (no rollouts in training) | 25.0 |" in md
    assert "incomplete" not in md and f"task,MetaWorld Easy,metaworld,{cfg.groups[0].tasks[0]},{cfg.policies[0]}," in rows


def test_a_stage_is_the_command_a_user_would_type():
    stage = next(s for s in plan_stages(load_study(SMOKE), "cpu") if s.kind == "train" and "stamp" in s.id)
    assert stage.shell.startswith("python train/run.py --data data/metaworld/button-press.h5 --policy stamp --seed 0 ")
    assert "--history 3" in stage.shell and "--history" not in next(
        s for s in plan_stages(load_study(SMOKE), "cpu") if s.kind == "train" and "dp3" in s.id).shell


@pytest.fixture(scope="module")
def finished_study(tmp_path_factory):
    """One uninterrupted run of the smoke study with a failing task (exit 1: not every stage is done)."""
    tmp = tmp_path_factory.mktemp("study")
    study = smoke_with_missing_task(tmp)
    r = study_cli("run", study, "--out", tmp / "out")
    return study, tmp / "out", r


@pytest.mark.slow
def test_a_failing_stage_is_named_and_the_others_finish(finished_study):
    _, out, r = finished_study
    assert r.returncode == 1, r.stdout + r.stderr
    assert "failed: collect adroit/door" in r.stderr and "no DAPG expert weights" in r.stderr
    assert "log: " + str(out / "logs" / "collect-adroit-door.log") in r.stderr
    assert (out / "logs" / "collect-adroit-door.log").read_text().count("# attempt ") == 2  # retried once
    status = json.loads((out / "study_status.json").read_text())["stages"]
    assert status["collect-adroit-door"]["status"] == "failed"
    assert status["train-adroit-door-stamp-seed0"]["status"] == "blocked"
    good = [s for s in status.values() if "adroit-door" not in s["id"]]
    assert len(good) == 5 and all(s["status"] == "done" for s in good)
    table = (out / "report" / "table.md").read_text()
    assert "| Broken | door | stamp | 0 of 1 | seed 0 blocked: train (needs collect adroit/door, which failed)" in table
    assert "| all | stamp | 2 × 1 | incomplete (1 of 2 runs without a number)" in table
    assert (out / "report" / "metaworld_easy.png").stat().st_size > 0


@pytest.mark.slow
def test_a_killed_study_reruns_only_what_was_not_finished(finished_study, tmp_path):
    """The finished study with DP3's training and evaluation undone (so that the test runs 2 stages, not 10), run again
    and killed once that training has finished, then run to the end."""
    study, done_out, _ = finished_study
    out = tmp_path / "out"
    shutil.copytree(done_out, out)
    undone = [p.stem for p in (out / "done").glob("*-metaworld-button-press-dp3-*.json")]
    assert sorted(n.split("-")[0] for n in undone) == ["eval", "train"]
    for name in undone:
        (out / "done" / f"{name}.json").unlink()
        (out / "logs" / f"{name}.log").unlink()
    shutil.rmtree(out / "runs" / "metaworld" / "button-press" / "dp3")
    shutil.rmtree(out / "report")
    before = {p.name for p in (out / "done").glob("*.json")}
    proc = study_cli("run", study, "--out", out, background=True)
    deadline = time.time() + 600
    while time.time() < deadline and not list((out / "done").glob("train-*button-press-dp3*.json")) and proc.poll() is None:
        time.sleep(0.5)
    assert proc.poll() is None, proc.communicate()[0]
    os.kill(proc.pid, signal.SIGKILL)  # the driver, with its local Ray, mid-study
    proc.wait()
    deadline = time.time() + 60  # its stages die with their Ray workers (a stage may finish in those seconds)
    while stage_processes(out) and time.time() < deadline:
        time.sleep(0.5)
    assert not stage_processes(out), "a stage of the killed study runs on"
    time.sleep(3)  # a stage whose program had just ended may still be writing its done record
    finished = {p.name: p.stat().st_mtime_ns for p in (out / "done").glob("*.json")}
    new = set(finished) - before
    assert any(n.startswith("train-") for n in new) and len(new) < len(undone)
    r = study_cli("run", study, "--out", out)
    assert r.returncode == 1, r.stdout + r.stderr  # the missing task fails again; everything else finishes
    assert f"{len(finished)} already done" in r.stdout
    assert all((out / "done" / n).stat().st_mtime_ns == t for n, t in finished.items())  # not rerun
    for n in finished:  # one attempt in each finished stage's log: it ran once
        assert (out / "logs" / n.replace(".json", ".log")).read_text().count("# attempt ") == 1
    assert {p.stem for p in (out / "done").glob("*.json")} >= set(undone)
    assert (out / "report" / "table.csv").read_text() == (done_out / "report" / "table.csv").read_text()
    tables = [[line for line in (o / "report" / "table.md").read_text().splitlines() if not line.startswith("Compute:")]
              for o in (out, done_out)]  # all but the line of stage wall times
    assert tables[0] == tables[1]


@pytest.mark.slow
def test_report_names_a_missing_cell(finished_study, tmp_path):
    _, done_out, _ = finished_study
    out = tmp_path / "copy"
    shutil.copytree(done_out, out, ignore=shutil.ignore_patterns("*.pt", "tb", "data"))
    (out / "runs" / "metaworld" / "button-press" / "dp3" / "seed0" / "eval.json").unlink()
    md, files = write_report(out)
    assert "| MetaWorld Easy | button-press | dp3 | 0 of 1 | seed 0 missing: no final evaluation |" in md
    assert "| MetaWorld Easy | dp3 | 1 × 1 | " in md and "incomplete (1 of 1 runs without a number)" in md
    assert "button-press dp3 seed 0: missing: no final evaluation" in md
    r = study_cli("report", out)
    assert r.returncode == 0 and "missing: no final evaluation" in r.stdout


@pytest.mark.slow
def test_a_kept_study_continues_without_its_checkpoints(finished_study, tmp_path):
    """Issue #23: `keep` copies each done stage's record and small outputs (no checkpoints, logs or datasets); in a
    new folder every trained and evaluated stage is done again and the report is the same. The datasets are
    collected again, and one with the kept fingerprint (issue #27: the kept study must not fill the device's tree)
    keeps its record's finish time, so what was trained on it stays done; the unfinished stages are still to run."""
    study, done_out, _ = finished_study
    r = study_cli("keep", done_out, "--to", tmp_path / "kept")
    assert r.returncode == 0 and "kept 5 of 10 stages" in r.stdout, r.stdout + r.stderr
    kept = tmp_path / "kept"
    assert not list(kept.rglob("*.pt")) and not list(kept.rglob("*.h5")) and not (kept / "logs").exists()
    r = study_cli("keep", done_out, "--to", kept)  # an earlier keep of the same study: brought up to date
    assert r.returncode == 0 and "kept 5 of 10 stages" in r.stdout, r.stdout + r.stderr
    other = tmp_path / "other"
    other.mkdir()
    (other / "study.toml").write_text(Path(REPO, "studies", "cpu.toml").read_text())
    for to, message in ((done_out, "is the study folder"), (done_out / "kept", "is the study folder"),
                        (other, "holds study 'cpu', not study 'cpu-smoke'")):
        r = study_cli("keep", done_out, "--to", to)
        assert r.returncode == 2 and message in r.stderr and "Traceback" not in r.stderr, r.stderr
    assert sorted(p.name for p in other.iterdir()) == ["study.toml"] and not (done_out / "kept").exists()
    out = tmp_path / "again"
    shutil.copytree(kept, out)
    stages = {s.id: s for s in plan_stages(load_study(out / "study.toml"), "cpu")}
    states = {i: state_on_disk(s, out)[0] for i, s in stages.items()}
    collects = [i for i in stages if i.startswith("collect-metaworld-")]
    assert len(collects) == 1 and all(states[i] == "todo" for i in collects) and states["collect-adroit-door"] == "todo"
    assert sum(v == "done" for v in states.values()) == 4
    before = read_json(record_path(collects[0], out))
    assert execute(stages[collects[0]], str(out), 1)["status"] == "done"  # the real collection, made again
    after = read_json(record_path(collects[0], out))
    assert after["fingerprint"] == before["fingerprint"] and after["finished"] == before["finished"] and "made_again" in after
    assert all(state_on_disk(s, out)[0] == "done" for i, s in stages.items() if states[i] == "done")
    easy = lambda o: [line for line in (o / "report" / "table.md").read_text().splitlines() if line.startswith("| MetaWorld Easy |")]
    write_report(out)
    assert easy(out) == easy(done_out) and len(easy(out)) == 4  # 2 policies; 1 task x 2 policies
    (out / "runs" / "metaworld" / "button-press" / "stamp" / "seed0" / "eval.json").unlink()  # its checkpoint is gone too
    states = {s.id: state_on_disk(s, out)[0] for s in plan_stages(load_study(out / "study.toml"), "cpu")}
    assert states["train-metaworld-button-press-stamp-seed0"] == "todo"  # retrained: its evaluation needs a checkpoint


def test_a_stage_no_node_can_hold_is_refused_on_a_cluster_and_capped_on_a_local_ray():
    from train.study import fit_to_nodes

    stages = plan_stages(load_study(Path(REPO) / "studies" / "paper.toml"), "cpu")  # eval: num-envs 8 -> 8 CPUs
    with pytest.raises(StampError, match=r"asks for 8 CPUs, more than any node of the cluster has \(4\); lower \[eval\] num-envs"):
        fit_to_nodes(stages, [{"CPU": 4.0}, {"CPU": 2.0}], local=False)
    assert max(s.num_cpus for s in fit_to_nodes(stages, [{"CPU": 2.0}], local=True)) == 2.0
    gpu_stages = plan_stages(load_study(Path(REPO) / "studies" / "paper.toml"), "cuda")
    with pytest.raises(StampError, match=r"needs a GPU and 4 CPUs on one node"):
        fit_to_nodes(gpu_stages, [{"CPU": 16.0}, {"CPU": 2.0, "GPU": 1.0}], local=False)


def test_a_train_stage_without_latest_pt_clears_what_an_earlier_training_left(tmp_path):
    """A kept study keeps results.json and metrics.jsonl without the checkpoint; when its evaluation has not finished the
    training runs again, and train/run.py refuses a folder with an earlier run's results.json: the stage clears its own
    run folder first. With a latest.pt (a resume) nothing is touched."""
    run = tmp_path / "runs" / "metaworld" / "button-press" / "stamp" / "seed0"
    (run / "tb").mkdir(parents=True)
    for name in ("results.json", "best.pt", "metrics.jsonl", "learning_curve.png", "eval.json"):
        (run / name).write_text("old")
    clear_stale_training(run)
    assert sorted(p.name for p in run.iterdir()) == ["eval.json"]
    (run / "latest.pt").write_text("ckpt")
    (run / "results.json").write_text("old")
    clear_stale_training(run)
    assert sorted(p.name for p in run.iterdir()) == ["eval.json", "latest.pt", "results.json"]
