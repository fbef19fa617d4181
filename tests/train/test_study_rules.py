"""The rules' shared reading: what the finished stages of a study folder cost, from their done/ records; and the files a
rule writes, which never replace one that exists."""

import pytest

from stamp_ms.atomic_files import write_json_atomic
from stamp_ms.errors import StampError
from train.study_plan import Group, StudyConfig, plan_stages
from train.study_rules import compute_spent, write_new_file
from train.study_stages import record_path


def test_compute_spent_sums_each_stage_kinds_cpu_hours(tmp_path):
    cfg = StudyConfig(name="c", groups=[Group("g", "metaworld", ("reach",))], policies=["dp3"], seeds=[0],
                      collect={"workers": 2}, train={"rollout-episodes": 0})
    assert compute_spent(tmp_path, cfg) == "Compute: no stage finished yet."
    collect, train, _ = plan_stages(cfg, "cpu")
    assert (collect.num_cpus, train.num_cpus) == (2.0, 1.0)
    write_json_atomic(record_path(collect.id, tmp_path), {"wall_s": 1800.0})
    write_json_atomic(record_path(train.id, tmp_path), {"wall_s": 3600.0})
    text = compute_spent(tmp_path, cfg)
    assert text.startswith("Compute: 2.0 CPU hours over the finished stages (collect 1.0, train 1.0)"), text
    assert text.endswith("wall times add up to 1.5 h.")


def test_a_file_from_a_rule_never_replaces_one_that_exists(tmp_path):
    path = tmp_path / "studies" / "next.toml"
    write_new_file(path, "a\n")
    assert path.read_text() == "a\n"
    with pytest.raises(StampError, match="exists and was left as it is"):
        write_new_file(path, "b\n")
    assert path.read_text() == "a\n"
