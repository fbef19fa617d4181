"""train/run.py end to end with rollout evaluation: TensorBoard/metrics, best.pt, results.json, curve, video."""

import json
import subprocess
import sys

from tests.conftest import REPO


def test_training_with_rollouts_writes_the_report(small_dataset, tmp_path):
    out = tmp_path / "run"
    r = subprocess.run([str(a) for a in [sys.executable, "train/run.py", "--data", small_dataset, "--preset", "tiny", "--steps", 6, "--batch-size", 32,
                        "--eval-every", 1, "--rollout-episodes", 2, "--final-episodes", 3, "--rollout-envs", 2, "--out", out]],
                       cwd=REPO, capture_output=True, text=True, timeout=900)
    assert r.returncode == 0, r.stderr
    evals = [json.loads(line) for line in (out / "metrics.jsonl").read_text().splitlines()]
    rates = [m["eval/success_rate"] for m in evals if "eval/success_rate" in m]
    assert len(rates) >= 2 and all(0 <= v <= 1 for v in rates)
    assert all("eval/val_action_mse" in m for m in evals if "eval/success_rate" in m)
    res = json.loads((out / "results.json").read_text())
    paper, final = res["paper_style"], res["final_ema"]
    best = sorted(rates, reverse=True)[:5]
    assert paper["success_rate"] == sum(best) / len(best) and paper["episodes_per_evaluation"] == 2
    assert final["episodes"] == 3 and len(final["per_episode"]) == 3 and 0 <= final["success_rate"] <= 1
    assert "step 6" in final["definition"] and res["steps"] == 6
    assert len(final["videos"]) == 1 and (out / "videos").is_dir()
    assert (out / "learning_curve.png").stat().st_size > 1000 and (out / "best.pt").exists()
    assert list((out / "tb").iterdir())
    assert "paper-style" in r.stdout and "final EMA weights" in r.stdout
