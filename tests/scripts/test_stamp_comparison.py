"""The comparison's verdict (docs/results/stamp-comparison.md) on synthetic runs: below, above or within noise of each
baseline by pooled successes, "pending" while a run is missing, and a row's STAMP that the study file does not
list separately taken from the own-settings runs."""

import importlib.util
import json
import subprocess
import sys
from pathlib import Path

from tests.conftest import REPO
from train.study_plan import Group, StudyConfig
from train.study_rules import Run

spec = importlib.util.spec_from_file_location("stamp_comparison", Path(REPO) / "scripts" / "stamp_comparison.py")
comp = importlib.util.module_from_spec(spec)
spec.loader.exec_module(comp)

TASKS, SEEDS = ["a", "b", "c", "d"], [0, 1]


def cfg(policies: list[str]) -> StudyConfig:
    return StudyConfig(name="c", groups=[Group("g", "metaworld", tuple(TASKS))], policies=policies, seeds=SEEDS)


def variant(name: str, successes: int) -> list[Run]:
    return [Run(name, t, s, curve=[(290, 0.1)], successes=successes, episodes=20) for t in TASKS for s in SEEDS]


def test_below_above_and_within_noise_of_a_baseline():
    stamp = variant("stamp", 10)  # 80 of 160
    assert comp.verdict(stamp, variant("flowpolicy", 11)) == "within noise"  # 88 of 160: 0.05 apart, 2 se is 0.11
    assert comp.verdict(stamp, variant("dp3", 16)) == "below"
    assert comp.verdict(stamp, variant("dp3", 4)) == "above"
    missing = variant("dp3", 16)
    missing[3].successes = None
    assert comp.verdict(stamp, missing) == "pending"


def test_a_row_without_its_own_stamp_runs_reads_the_own_settings_ones():
    both = cfg(["stamp", "flowpolicy", "dp3", "stamp-equal", "flowpolicy-equal"])
    one = cfg(["stamp", "flowpolicy", "dp3", "flowpolicy-equal"])
    row = list(comp.ROWS)[1]
    assert comp.row_variants(row, both) == {"STAMP": "stamp-equal", "FlowPolicy": "flowpolicy-equal", "DP3": "dp3"}
    assert comp.row_variants(row, one)["STAMP"] == "stamp"
    runs = {"stamp": variant("stamp", 10), "flowpolicy": variant("flowpolicy", 16), "dp3": variant("dp3", 10),
            "flowpolicy-equal": variant("flowpolicy-equal", 4)}
    text = comp.tables(runs, one, "abc")
    assert "**STAMP against FlowPolicy:** below · **STAMP against DP3:** within noise" in text
    assert "**STAMP against FlowPolicy:** above · **STAMP against DP3:** within noise" in text
    assert "| FlowPolicy (flowpolicy) | 80.0 ± 0.0 (128/160) | 80.0 ± 0.0 (32/40) |" in text


def test_the_script_reads_a_study_folder(tmp_path):
    (tmp_path / "study.toml").write_text('[study]\npolicies = ["stamp", "flowpolicy", "dp3"]\nseeds = [0, 1]\n'
                                         '[[groups]]\nname = "g"\nsuite = "metaworld"\ntasks = ["dial-turn"]\n[collect]\nepisodes = 10\n')
    for v, k in (("stamp", 12), ("flowpolicy", 3)):
        for seed, extra in ((0, 0), (1, 2)):
            run = tmp_path / "runs" / "metaworld" / "dial-turn" / v / f"seed{seed}"
            run.mkdir(parents=True)
            (run / "results.json").write_text(json.dumps({"held_out": [{"step": 290, "epoch": 10, "val_action_mse": 0.2}]}))
            (run / "eval.json").write_text(json.dumps({"complete": True, "successes": k + extra, "episodes": 20}))
    doc = tmp_path / "doc.md"
    doc.write_text(f"head\n{comp.START}\nold\n{comp.END}\n")
    r = subprocess.run([sys.executable, "scripts/stamp_comparison.py", str(tmp_path), "--markdown", str(doc)], cwd=REPO,
                       capture_output=True, text=True, timeout=120)
    assert r.returncode == 0, r.stderr
    text = doc.read_text()
    assert "old" not in text and "| STAMP (stamp) | 65.0 ± 7.1 (26/40) | 65.0 ± 7.1 (26/40) | 0.2000 ± 0.0000 | 2 of 2 |" in text
    assert "**STAMP against FlowPolicy:** above · **STAMP against DP3:** pending" in text
