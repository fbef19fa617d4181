"""The rules' shared reading: what the finished stages of a study folder cost, from their done/ records."""

from stamp_ms.atomic_files import write_json_atomic
from train.study_plan import Group, StudyConfig, plan_stages
from train.study_rules import compute_spent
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
