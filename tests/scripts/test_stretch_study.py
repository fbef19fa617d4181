"""The stretch study's verdict: a stretch learns as well as i.i.d. windows only when neither its paired MSE gap
nor its success rate says otherwise beyond noise."""

import argparse
import importlib.util
import os
import subprocess
import sys
from pathlib import Path

from tests.conftest import REPO

spec = importlib.util.spec_from_file_location("stretch_study", Path(REPO) / "scripts" / "stretch_study.py")
stretch_study = importlib.util.module_from_spec(spec)
spec.loader.exec_module(stretch_study)


def rows(mse: dict[int, list[float]], success: dict[int, float]) -> list[dict]:
    return [{"task": "t", "stretch": L, "seed": seed, "val_action_mse": m, "success_rate": success[L],
             "eval_episodes": 20, "windows_per_s": 1.0, "wall_s": 1.0}
            for L, ms in mse.items() for seed, m in enumerate(ms)]


def verdicts(rs: list[dict]) -> dict[int, str]:
    text = stretch_study.table(rs, argparse.Namespace(tasks=["t"], stretches=[1, 4, 16]))
    return {int(cells[2]): cells[6].strip() for cells in (line.split("|") for line in text.splitlines()[2:])}


def test_seed_noise_is_as_well_and_a_consistent_gap_is_not():
    # Stretch 4 moves around stretch 1 by seed; stretch 16 is worse on every seed by more than that spread.
    rs = rows({1: [0.30, 0.40, 0.35], 4: [0.32, 0.38, 0.36], 16: [0.36, 0.47, 0.41]}, {1: 0.3, 4: 0.3, 16: 0.3})
    assert verdicts(rs) == {1: "", 4: "yes", 16: "no"}
    gap, se, n = stretch_study.paired_gap(rs, "t", 16, 1)
    assert n == 3 and abs(gap - 0.0633) < 1e-3 and se < gap / 2


def test_a_success_rate_far_below_fails_the_verdict_even_with_equal_mse():
    rs = rows({1: [0.30, 0.40, 0.35], 4: [0.32, 0.38, 0.36], 16: [0.31, 0.39, 0.35]}, {1: 0.5, 4: 0.45, 16: 0.05})
    assert verdicts(rs) == {1: "", 4: "yes", 16: "no"}


def test_one_seed_gives_no_verdict():
    rs = rows({1: [0.30], 4: [0.50], 16: [0.60]}, {1: 0.3, 4: 0.3, 16: 0.3})
    assert verdicts(rs) == {1: "", 4: "", 16: ""}


def test_a_markdown_without_the_markers_is_refused_before_any_run(tmp_path):
    doc = tmp_path / "doc.md"
    doc.write_text("no markers here\n")
    r = subprocess.run([sys.executable, str(Path(REPO) / "scripts" / "stretch_study.py"), "--out", str(tmp_path / "study"),
                        "--markdown", str(doc)], capture_output=True, text=True, timeout=120, env={**os.environ, "PYTHONPATH": REPO})
    assert r.returncode == 2 and "lacks the markers" in r.stderr and "Traceback" not in r.stderr, r.stderr
    assert sorted(p.name for p in tmp_path.iterdir()) == ["doc.md"] and doc.read_text() == "no markers here\n"


def test_too_few_episodes_to_hold_one_out_are_refused_before_any_run(tmp_path):
    r = subprocess.run([sys.executable, str(Path(REPO) / "scripts" / "stretch_study.py"), "--out", str(tmp_path / "study"),
                        "--episodes", "2"], capture_output=True, text=True, timeout=120, env={**os.environ, "PYTHONPATH": REPO})
    assert r.returncode == 2 and "holds out no demo" in r.stderr and "Traceback" not in r.stderr, r.stderr
    assert list(tmp_path.iterdir()) == []
