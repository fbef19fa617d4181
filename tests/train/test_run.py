"""train/run.py end to end with rollout evaluation: TensorBoard/metrics, best.pt, results.json, curve, video; its options."""

import json
import os
import re
import subprocess
import sys
from pathlib import Path

import pytest

from stamp_ms.cpu_allocator import RESTARTED, SWITCH
from stamp_ms.errors import StampError
from stamp_ms.models import make_config
from tests.conftest import REPO
from train.run import build_parser, policy_config
from train.trainer import TrainConfig

pytestmark = pytest.mark.slow  # trains or runs rollouts: `make test-fast` leaves it out


def test_training_with_rollouts_writes_the_report(small_dataset, tmp_path):
    """Started on glibc's malloc (as a user's shell starts it, not under `make test`'s tcmalloc), the training restarts
    itself on tcmalloc and says so in results.json."""
    out = tmp_path / "run"
    env = {k: v for k, v in os.environ.items() if k not in ("LD_PRELOAD", SWITCH, RESTARTED)}
    r = subprocess.run([str(a) for a in [sys.executable, "train/run.py", "--data", small_dataset, "--preset", "tiny", "--steps", 6, "--batch-size", 32,
                        "--eval-every", 1, "--rollout-episodes", 2, "--final-episodes", 3, "--rollout-envs", 2, "--out", out]],
                       cwd=REPO, env=env, capture_output=True, text=True, timeout=900)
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
    assert "step 6" in final["definition"] and res["steps"] == 6 and res["malloc"] == "tcmalloc"
    assert len(final["videos"]) == 1 and (out / "videos").is_dir()
    assert (out / "learning_curve.png").stat().st_size > 1000 and (out / "best.pt").exists()
    assert list((out / "tb").iterdir())
    assert "paper-style" in r.stdout and "final EMA weights" in r.stdout


def test_options_build_each_policys_own_preset():
    """Issue #9: flowpolicy trains as FlowPolicy (online teacher, no inpainting) unless STAMP's options are given,
    which the baselines refuse; every option the Makefile's demo passes still parses."""
    parse = lambda *a: build_parser().parse_args(["--data", __file__, *a])  # --data must exist: any file parses
    fp = policy_config(parse("--policy", "flowpolicy"))
    assert (fp.teacher, fp.inpaint_prob, fp.n_action_steps, fp.horizon_past) == ("online", 0.0, 3, 1)
    stamp = policy_config(parse("--teacher", "stopgrad", "--time-index", "window", "--n-act", "4"))
    assert (stamp.teacher, stamp.time_index, stamp.n_action_steps) == ("stopgrad", "window", 4)
    assert (policy_config(parse()).teacher, policy_config(parse()).cfm_delta_t) == ("online", 0.1)  # issue #23
    for policy in ("stamp", "flowpolicy", "dp3"):  # no option given: the preset itself, so a default changes in one place
        assert policy_config(parse("--policy", policy, "--preset", "tiny")) == make_config(policy, "tiny"), policy
    for extra in (("--teacher", "ema"), ("--time-index", "window")):
        with pytest.raises(StampError, match="ablations"):
            policy_config(parse("--policy", "flowpolicy", *extra))
    with pytest.raises(StampError, match="n_action_steps"):
        policy_config(parse("--policy", "dp3", "--n-act", "4"))
    for extra in (("--inpaint-prob", "0"), ("--teacher-decay", "0.9"), ("--segment-weights", "1", "2")):
        with pytest.raises(StampError, match="ablations"):
            policy_config(parse("--policy", "flowpolicy", *extra))
    args = parse("--grad-clip", "1.0", "--bf16")
    assert args.grad_clip == 1.0 and args.bf16 and parse().grad_clip is None and not parse().bf16
    makefile = (Path(REPO) / "Makefile").read_text()
    lines = [m.replace("\\\n", " ") for m in re.findall(r"train/run\.py (.*?)\$\(if", makefile, re.S)]
    assert len(lines) == 2  # make demo, make demo-maniskill: both parse, with the same learning settings
    for line in lines:
        line = re.sub(r"\$\(DEMO(_MS)?\)/[\w-]+\.h5", __file__, line).replace("$(DEMO_MS)", "runs/demo-maniskill")
        demo = build_parser().parse_args(line.replace("$(DEMO)", "runs/demo").split() + ["--resume"])
        assert demo.lr == 2e-3 and demo.stretch == 16
        assert policy_config(demo) == make_config("stamp", "tiny")  # STAMP at its defaults (online, Δt 0.1: issue #23)
    assert parse().stretch == TrainConfig.stretch == 4  # docs/stretch-study.md


def test_issue23_switches_and_field_settings():
    """Issue #23: the teacher's own EMA, time index none, inpainting and lambda^i as options; --policy-set reads each
    field as its type and refuses what is not a field or not of its type."""
    parse = lambda *a: build_parser().parse_args(["--data", __file__, *a])  # --data must exist: any file parses
    s = policy_config(parse("--teacher", "ema", "--teacher-decay", "0.9", "--time-index", "none", "--inpaint-prob", "0",
                            "--segment-weights", "1", "3"))
    assert (s.teacher, s.teacher_decay, s.time_embedding, s.inpaint_prob, s.cfm_segment_weights) == ("ema", 0.9, False, 0.0, (1.0, 3.0))
    s = policy_config(parse("--policy-set", "condition=concat", "num_points=512", "fuse_frame=false", "--no-pyramid",
                            "--no-gating", "--no-action-prior", "--policy-set", "point_dims=32,64"))
    assert (s.condition, s.num_points, s.fuse_frame, s.point_dims) == ("concat", 512, False, (32, 64))
    for bad, match in ((("--policy-set", "num_points=many"), "int"), (("--policy-set", "colour=red"), "FIELD=VALUE"),
                       (("--policy-set", "policy=dp3"), "FIELD=VALUE"), (("--policy-set", "fuse_frame=maybe"), "bool"),
                       (("--policy-set", "condition=concat"), "memory condition"), (("--segment-weights", "1"), "one per segment"),
                       (("--policy-set", "teacher_decay=1.5"), "teacher_decay"),
                       (("--policy-set", "cfm_delta_t=nan"), "cfm_delta_t = nan: every number .* must be finite"),  # "diverged" before
                       (("--policy-set", "ema_power=nan"), "ema_power = nan: every number"),  # trained at max decay
                       (("--policy-set", "cfm_segment_weights=1,inf"), r"cfm_segment_weights = \(1.0, inf\): every number"),
                       (("--policy-set", "cfm_delta_t=0.9"), r"cfm_delta_t \(--cfm-delta-t\) must be in \(0, 1/K\) = \(0, 0.5\)"),
                       (("--policy-set", "ema_max_decay=2"), "ema_max_decay in"), (("--policy-set", "cfm_segments=0"), ">= 1")):
        with pytest.raises(StampError, match=match):
            policy_config(parse(*bad))
    for bad in (("--inpaint-prob", "1.5"), ("--teacher-decay", "1.5")):  # refused while parsing (stamp_ms/cli.py)
        with pytest.raises(SystemExit):
            parse(*bad)
