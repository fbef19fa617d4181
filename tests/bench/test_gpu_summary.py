"""The GPU check's table (bench/gpu_summary.py) from the JSON its sections write: each target met or NOT met from the
numbers, a missing number "-" (never 0), a failed section with its log's tail. Also bench/fps.py's Open3D
reference, which the check compares the device's sampling against."""

import json
import subprocess
import sys

import pytest

from bench.gpu_summary import render
from tests.conftest import REPO


def work_dir(tmp_path, **jsons):
    (tmp_path / "json").mkdir()
    (tmp_path / "logs").mkdir()
    for name, j in jsons.items():
        (tmp_path / "json" / f"{name}.json").write_text(json.dumps(j))
    return tmp_path


def test_targets_are_judged_from_the_numbers_and_missing_ones_say_so(tmp_path):
    rows = [{"preset": "paper", "batch": 256, "variant": v, "chunks_per_s": c} for v, c in
            (("stamp_stream", 1500.0), ("stamp_full", 900.0), ("flowpolicy", 1400.0), ("dp3", 100.0))]
    ratios = [{"preset": "paper", "batch": 256, "stream_over_flowpolicy_chunk": 0.93, "stream_over_flowpolicy_env_step": 1.2,
               "dp3_over_stream_chunk": 15.0}]
    ep = lambda seed, success, length: {"seed": seed, "success": success, "length": length, "episode_return": length / 10}
    report = lambda eps: {"per_episode": eps, "backend": "b", "successes": sum(e["success"] for e in eps), "episodes": len(eps),
                          "mean_episode_length": 1.0, "env_steps_per_s": 1.0, "latency_ms": {"median": 1.0}}
    work = work_dir(tmp_path, env={"device": "NVIDIA H100 80GB HBM3"}, latency={"rows": rows, "ratios": ratios},
                    maniskill={"rows": [{"backend": "physx_cuda, one process", "envs": 256, "sim": 9e4, "clouds": 6e3, "policy": 4e3}]},
                    fps={"open3d_agreement": {"clouds": 4, "identical_to_open3d": 3}},
                    eval_gpu=report([ep(1, True, 50), ep(2, False, 110), ep(3, True, 60)]),
                    eval_cpu=report([ep(1, True, 50), ep(2, False, 110)]))
    (work / "logs" / "train_small.log").write_text("line\nRuntimeError: CUDA out of memory\n")
    md = render(work, json.loads(json.dumps({p.stem: json.loads(p.read_text()) for p in (work / "json").glob("*.json")})),
                [["maniskill", "0", "80"], ["train_small", "1", "12"], ["latency", "124", "150"]])
    assert md.startswith("# GPU check: NVIDIA H100 80GB HBM3")
    assert "| ManiSkill GPU sim, 256 scenes, clouds + tiny STAMP: env-steps/s | >= 5000 | 4,000.0 | NOT met |" in md
    assert "| batched STAMP (streaming), paper preset, B = 256: chunks/s | >= 1000 | 1,500.0 | met |" in md
    assert "per chunk, paper, B = 256 | <= 1.0 | 0.93 | met |" in md and "per env step, paper, B = 256 | <= 1.0 | 1.20 | NOT met |" in md
    assert "| torch FPS on the device = Open3D (reference clouds) | all | 3/4 | NOT met |" in md
    assert "2/2 same success, 2/2 same length, largest return gap 0 |" in md
    assert "| latency | 124 (timed out) | 150 |" in md
    assert "### train_small: exit 1" in md and "RuntimeError: CUDA out of memory" in md


def test_a_check_with_no_numbers_reads_dashes_not_zeros(tmp_path):
    md = render(work_dir(tmp_path), {}, [["install", "1", "3"]])
    targets = [line for line in md.splitlines() if line.startswith("| ") and ">=" in line]
    assert targets and all(line.endswith("| - |  |") for line in targets)
    assert "### install: exit 1" in md and "(no log)" in md


@pytest.mark.slow
def test_the_open3d_reference_is_what_torch_samples_on_the_cpu(tmp_path):
    ref = tmp_path / "ref.npz"
    for args in (["--write-reference", ref], ["--batch", "1", "--points", "2048", "--reference", ref, "--json", tmp_path / "f.json"]):
        r = subprocess.run([sys.executable, "bench/fps.py", *map(str, args)], cwd=REPO, capture_output=True, text=True, timeout=300)
        assert r.returncode == 0, r.stderr
    agreement = json.loads((tmp_path / "f.json").read_text())["open3d_agreement"]
    assert agreement == {"reference": str(ref), "clouds": 4, "identical_to_open3d": 4}
