"""The comparison's verdict (docs/results/stamp-comparison.md) on synthetic runs: below, above or within noise of each
baseline by pooled successes, "pending" while a run is missing, the own row's headline, and the equal row's STAMP taken
from the own-settings runs only where those train at Δt 0.1."""

import importlib.util
import json
import subprocess
import sys
from pathlib import Path

import pytest

from stamp_ms.errors import StampError
from tests.conftest import REPO
from train.study_plan import Group, StudyConfig
from train.study_rules import Run

spec = importlib.util.spec_from_file_location("stamp_comparison", Path(REPO) / "scripts" / "stamp_comparison.py")
comp = importlib.util.module_from_spec(spec)
spec.loader.exec_module(comp)

TASKS, SEEDS = ["a", "b", "c", "d"], [0, 1]


def cfg(policies: list[str], delta_t: float = 0.1) -> StudyConfig:
    return StudyConfig(name="c", groups=[Group("g", "metaworld", tuple(TASKS))], policies=policies, seeds=SEEDS,
                       train={"cfm-delta-t": delta_t}, variants={"stamp-equal": {"policy": "stamp", "cfm-delta-t": 0.1},
                                                                 "flowpolicy-equal": {"policy": "flowpolicy", "cfm-delta-t": 0.1}})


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


def test_the_equal_row_reads_stamps_own_runs_only_at_delta_t_0_1():
    both = cfg(["stamp", "flowpolicy", "dp3", "stamp-equal", "flowpolicy-equal"], delta_t=0.01)
    one = cfg(["stamp", "flowpolicy", "dp3", "flowpolicy-equal"])
    assert comp.row_variants(comp.EQUAL, both) == {"STAMP": "stamp-equal", "FlowPolicy": "flowpolicy-equal", "DP3": "dp3"}
    assert comp.row_variants(comp.EQUAL, one)["STAMP"] == "stamp"
    with pytest.raises(StampError, match="no stamp-equal, but its stamp trains at Δt 0.01"):
        comp.row_variants(comp.EQUAL, cfg(["stamp", "flowpolicy", "dp3", "flowpolicy-equal"], delta_t=0.01))
    runs = {"stamp": variant("stamp", 10), "flowpolicy": variant("flowpolicy", 16), "dp3": variant("dp3", 10),
            "flowpolicy-equal": variant("flowpolicy-equal", 4)}
    text = comp.tables(runs, one, "abc")
    own, equal = text.split("### Equal settings")
    assert "**STAMP against FlowPolicy:** below · **STAMP against DP3:** within noise" in own
    assert "(own settings decide):** no: below one baseline" in own
    assert "**STAMP against FlowPolicy:** above · **STAMP against DP3:** within noise" in equal
    assert "it decides nothing" in equal and "own settings decide" not in equal
    assert "| FlowPolicy (flowpolicy) | 80.0 ± 0.0 (128/160) | 80.0 ± 0.0 (32/40) |" in own
    assert "| STAMP (stamp) | 0.1000 ± 0.0000 | 0.1000 ± 0.0000 | 0.1000 ± 0.0000 | 0.1000 ± 0.0000 |" in own  # MSE per task


def test_a_missing_baseline_variant_is_pending_not_replaced():
    runs = {"stamp": variant("stamp", 10), "flowpolicy": variant("flowpolicy", 10), "dp3": variant("dp3", 10)}
    text = comp.tables(runs, cfg(["stamp", "flowpolicy", "dp3"]), "abc")
    own, equal = text.split("### Equal settings")
    assert "(own settings decide):** yes: below neither baseline" in own
    assert "| FlowPolicy (flowpolicy-equal) | – |" in equal and "**STAMP against FlowPolicy:** pending" in equal


def test_headline():
    assert comp.headline(["below", "below"]) == "no: below both baselines"
    assert comp.headline(["within noise", "pending"]) == "pending"
    assert comp.headline(["above", "within noise"]) == "yes: below neither baseline"


STUDY = ('[study]\nname = "stamp-comparison"\npolicies = ["stamp", "flowpolicy", "dp3"]\nseeds = [0, 1]\n'
         '[[groups]]\nname = "g"\nsuite = "metaworld"\ntasks = ["dial-turn"]\n[collect]\nepisodes = 10\n[train]\ncfm-delta-t = 0.1\n')


def _study_folder(tmp_path: Path) -> None:
    """A comparison on dial-turn with STAMP's and FlowPolicy's runs finished."""
    (tmp_path / "study.toml").write_text(STUDY)
    for v, k in (("stamp", 12), ("flowpolicy", 3)):
        for seed, extra in ((0, 0), (1, 2)):
            run = tmp_path / "runs" / "metaworld" / "dial-turn" / v / f"seed{seed}"
            run.mkdir(parents=True)
            (run / "results.json").write_text(json.dumps({"held_out": [{"step": 290, "epoch": 10, "val_action_mse": 0.2}]}))
            (run / "eval.json").write_text(json.dumps({"complete": True, "successes": k + extra, "episodes": 20, "seed": seed,
                                                   "checkpoint": str(run.relative_to(tmp_path) / "latest.pt")}))


def test_the_script_reads_a_study_folder(tmp_path):
    _study_folder(tmp_path)
    doc = tmp_path / "doc.md"
    doc.write_text(f"head\n{comp.START}\nold\n{comp.END}\n")
    r = subprocess.run([sys.executable, "scripts/stamp_comparison.py", str(tmp_path), "--markdown", str(doc)], cwd=REPO,
                       capture_output=True, text=True, timeout=120)
    assert r.returncode == 0, r.stderr
    text = doc.read_text()
    assert "old" not in text and "| STAMP (stamp) | 65.0 ± 7.1 (26/40) | 65.0 ± 7.1 (26/40) | 0.2000 ± 0.0000 | 2 of 2 |" in text
    assert "**STAMP against FlowPolicy:** above · **STAMP against DP3:** pending" in text


def test_a_folder_of_another_study_is_refused(tmp_path):
    _study_folder(tmp_path)
    (tmp_path / "study.toml").write_text(STUDY.replace('"stamp-comparison"', '"cpu-smoke"'))  # refused before, but as Δt 0.01
    with pytest.raises(StampError, match="holds the study 'cpu-smoke', but this script reads the study 'stamp-comparison'"):
        comp.main([str(tmp_path)])


def test_a_cut_short_record_is_an_error_naming_it_not_a_pending_run(tmp_path):
    _study_folder(tmp_path)
    bad = tmp_path / "runs" / "metaworld" / "dial-turn" / "flowpolicy" / "seed1" / "results.json"
    bad.write_text('{"held_out": [{"step": 290, "epo')  # rc 0 and "pending" before
    doc = tmp_path / "doc.md"
    doc.write_text(f"{comp.START}\nold\n{comp.END}\n")
    r = subprocess.run([sys.executable, "scripts/stamp_comparison.py", str(tmp_path), "--markdown", str(doc)], cwd=REPO,
                       capture_output=True, text=True, timeout=120)
    assert r.returncode == 2 and r.stdout == "" and "Traceback" not in r.stderr, r.stderr
    assert r.stderr.startswith(f"error: {bad}: is not valid JSON (cut short?)") and "rerun its train stage" in r.stderr
    assert "old" in doc.read_text()
