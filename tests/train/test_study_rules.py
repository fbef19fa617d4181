"""The rules' shared reading: what the finished stages of a study folder cost, from their done/ records; and the files a
rule writes, which never replace one that exists; and the runs it reads, where a record that is there but broken is an
error naming it, never a run read as pending or a nonsense count."""

import json
from pathlib import Path

import pytest

from stamp_ms.atomic_files import write_json_atomic
from stamp_ms.errors import StampError
from train.study_plan import Group, StudyConfig, plan_stages
from train.study_rules import compute_spent, read_runs, write_new_file
from train.study_stages import record_path


def test_compute_spent_sums_each_stage_kinds_cpu_hours(tmp_path):
    cfg = StudyConfig(name="c", groups=[Group("g", "metaworld", ("reach",))], policies=["dp3"], seeds=[0],
                      collect={"workers": 2}, train={"rollout-episodes": 0})
    assert compute_spent(tmp_path, cfg) == "Compute: no stage finished yet."
    collect, train, _ = plan_stages(cfg, "cpu")
    assert (collect.num_cpus, train.num_cpus) == (2.0, 1.0)
    write_json_atomic(record_path(collect.id, tmp_path), {"settings": {}, "wall_s": 1800.0})
    write_json_atomic(record_path(train.id, tmp_path), {"settings": {}, "wall_s": 3600.0})
    text = compute_spent(tmp_path, cfg)
    assert text.startswith("Compute: 2.0 CPU hours over the finished stages (collect 1.0, train 1.0)"), text
    assert text.endswith("wall times add up to 1.5 h.")


@pytest.mark.parametrize("record, why", [
    ([], r"holds \[\], not the JSON object"),  # AttributeError before
    ({"settings": {}, "wall_s": "slow"}, 'wall_s is "slow", not a number of seconds'),  # TypeError before
    ({"wall_s": 3600.0}, "it has neither settings nor argv"),
])
def test_compute_spent_names_a_damaged_done_record(tmp_path, record, why):
    cfg = StudyConfig(name="c", groups=[Group("g", "metaworld", ("reach",))], policies=["dp3"], seeds=[0])
    train = plan_stages(cfg, "cpu")[1]
    write_json_atomic(record_path(train.id, tmp_path), record)
    with pytest.raises(StampError, match=why) as e:
        compute_spent(tmp_path, cfg)
    assert str(e.value).startswith(f"{record_path(train.id, tmp_path)} is damaged (")
    assert "delete it and its stage runs again; delete the done/ records of the stages that read its outputs too" in str(e.value)


def test_a_file_from_a_rule_never_replaces_one_that_exists(tmp_path):
    path = tmp_path / "studies" / "next.toml"
    write_new_file(path, "a\n")
    assert path.read_text() == "a\n"
    with pytest.raises(StampError, match="exists and was left as it is"):
        write_new_file(path, "b\n")
    assert path.read_text() == "a\n"


def test_a_file_from_a_rule_is_refused_where_no_file_can_go(tmp_path):
    """Under a file or onto a folder the path does not 'exist and was left as it is': each gets its own reason."""
    afile = tmp_path / "afile"
    afile.write_text("kept\n")
    with pytest.raises(StampError, match=r"afile is a file, so .*cmp.toml cannot be created under it"):
        write_new_file(afile / "cmp.toml", "b\n")
    with pytest.raises(StampError, match="is a folder; a file path is expected"):
        write_new_file(tmp_path, "b\n")
    assert afile.read_text() == "kept\n" and sorted(p.name for p in tmp_path.iterdir()) == ["afile"]


def _cfg() -> StudyConfig:
    return StudyConfig(name="c", groups=[Group("g", "metaworld", ("reach",))], policies=["dp3"], seeds=[0])


GOOD_RESULTS = {"policy": "dp3", "seed": 0, "held_out": [{"step": 58, "epoch": 2, "val_action_mse": 0.5},
                                                         {"step": 290, "epoch": 10, "val_action_mse": 0.14}]}
GOOD_EVAL = {"complete": True, "successes": 7, "episodes": 20, "seed": 0, "policy": "dp3",
             "checkpoint": "runs/metaworld/reach/dp3/seed0/latest.pt"}


def _study(tmp_path: Path, results: object = GOOD_RESULTS, ev: object = GOOD_EVAL) -> Path:
    """The one run of _cfg() with these records (text as it is, anything else as JSON); None: no file."""
    run = tmp_path / "runs" / "metaworld" / "reach" / "dp3" / "seed0"
    run.mkdir(parents=True, exist_ok=True)
    for name, content in (("results.json", results), ("eval.json", ev)):
        if content is not None:
            (run / name).write_bytes(content if isinstance(content, bytes) else json.dumps(content).encode())
    return run


def test_a_run_is_read_and_missing_records_are_pending(tmp_path):
    run = _study(tmp_path)
    (r,) = read_runs(tmp_path, _cfg())["dp3"]
    assert (r.curve, r.successes, r.episodes, r.complete) == ([(58, 0.5), (290, 0.14)], 7, 20, True)
    (run / "eval.json").unlink()
    assert read_runs(tmp_path, _cfg())["dp3"][0].complete is False  # not run yet: no error
    (run / "results.json").unlink()
    assert read_runs(tmp_path, _cfg())["dp3"][0].curve == []
    _study(tmp_path, ev={**GOOD_EVAL, "complete": False, "error": "a worker died"})  # a partial evaluation
    assert read_runs(tmp_path, _cfg())["dp3"][0].successes is None
    _study(tmp_path, ev={**GOOD_EVAL, "checkpoint": "./runs/metaworld/reach/dp3/seed0/latest.pt"})  # the same file
    assert read_runs(tmp_path, _cfg())["dp3"][0].successes == 7
    for missing in ("seed", "checkpoint"):  # pending, as `run` reruns it and the report leaves it out (counted before)
        _study(tmp_path, ev={k: v for k, v in GOOD_EVAL.items() if k != missing})
        assert read_runs(tmp_path, _cfg())["dp3"][0].successes is None


def _held_out(**entry) -> dict:
    return {**GOOD_RESULTS, "held_out": [{"step": 58, "epoch": 2, "val_action_mse": 0.5, **entry}]}


@pytest.mark.parametrize("results, why", [
    ([], r"holds \[\], not the JSON object the study writes there"),  # AttributeError before
    (b'{"held_out": [{"step": 58, "val_act', "is not valid JSON"),  # cut short: "pending" before
    (b"\xff\xfe{}", "is not valid JSON"),
    ({"policy": "dp3"}, r"held_out is missing \(a list of held-out evaluations expected\)"),
    ({"held_out": 5}, "held_out is 5, not a list of held-out evaluations"),  # TypeError before
    ({"held_out": [5]}, r"held_out\[0\] is 5, not an object with step and val_action_mse"),
    ({"held_out": [{"epoch": 2, "val_action_mse": 0.5}]}, r"held_out\[0\].step is missing"),  # KeyError before
    (_held_out(val_action_mse=float("nan")), r"held_out\[0\].val_action_mse is NaN, not a finite number >= 0"),
    (_held_out(val_action_mse="0.5"), r'held_out\[0\].val_action_mse is "0.5", not a finite number'),  # TypeError before
    (_held_out(val_action_mse=-1), "val_action_mse is -1, not a finite number >= 0"),
    (_held_out(step=True), r"held_out\[0\].step is true, not a whole number"),
    ({"held_out": [{"step": 58, "val_action_mse": 0.5}, {"step": 58, "val_action_mse": 0.4}]},
     r"held_out\[1\].step is 58, not a whole number above 58"),
    ({**GOOD_RESULTS, "seed": 1}, r"is the record of seed 1, not of this run's 0"),
    ({**GOOD_RESULTS, "policy": "stamp"}, r'is the record of policy "stamp", not of this run\'s "dp3"'),
])
def test_a_broken_results_json_is_an_error_naming_it(tmp_path, results, why):
    run = _study(tmp_path, results=results)
    with pytest.raises(StampError, match=why) as e:
        read_runs(tmp_path, _cfg())
    assert str(e.value).startswith(f"{run / 'results.json'}: ")
    assert str(e.value).endswith(f"remove it and rerun its train stage (train/study.py run {tmp_path / 'study.toml'} --out {tmp_path})")


def test_a_run_without_held_out_demos_says_to_hold_some_out_not_to_rerun(tmp_path):
    run = _study(tmp_path, results={**GOOD_RESULTS, "held_out": []})
    with pytest.raises(StampError) as e:
        read_runs(tmp_path, _cfg())
    assert str(e.value).startswith(f"{run / 'results.json'}: held_out is [], the run measured no held-out action MSE")
    assert "round(valid-fraction × episodes) ≥ 1" in str(e.value) and "rerun" not in str(e.value)


@pytest.mark.parametrize("ev, why", [
    ({"complete": True}, r"episodes is missing \(a whole number >= 1 expected\)"),  # KeyError before
    ({"complete": True, "episodes": 20}, "successes is missing"),
    ({"complete": True, "successes": "5", "episodes": 20}, r'successes is "5", not a whole number from 0 to its 20 episodes'),
    ({"complete": True, "successes": 0, "episodes": 0}, "episodes is 0, not a whole number >= 1"),  # ZeroDivisionError
    ({"complete": True, "successes": 30, "episodes": 20}, "successes is 30, not a whole number from 0 to its 20"),  # counted
    ({"complete": True, "successes": -1, "episodes": 20}, "successes is -1"),
    ({"complete": True, "successes": 5.0, "episodes": 20}, "successes is 5.0"),
    ({"complete": "yes", "successes": 5, "episodes": 20}, 'complete is "yes", not true or false'),  # counted as complete
    ({"successes": 5, "episodes": 20}, "complete is missing"),
    (b'{"complete": true, "succ', "is not valid JSON"),  # cut short: "pending" before
    ([GOOD_EVAL], "holds \\[{"),
    ({**GOOD_EVAL, "seed": 1}, "is the record of seed 1, not of this run's 0"),  # copied from another seed's folder
    ({**GOOD_EVAL, "checkpoint": "runs/metaworld/reach/other/seed0/latest.pt"},  # from another variant's: counted before
     r'is the record of checkpoint "runs/metaworld/reach/other/seed0/latest.pt", not of this run\'s '
     r'"runs/metaworld/reach/dp3/seed0/latest.pt"'),
])
def test_a_broken_eval_json_is_an_error_naming_it(tmp_path, ev, why):
    run = _study(tmp_path, ev=ev)
    with pytest.raises(StampError, match=why) as e:
        read_runs(tmp_path, _cfg())
    assert str(e.value).startswith(f"{run / 'eval.json'}: ") and "rerun its eval stage (train/study.py run" in str(e.value)
