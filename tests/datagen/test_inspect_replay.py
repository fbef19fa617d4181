import json
import shutil
import subprocess
import sys

import numpy as np
import pytest

from datagen.replay import CLOUD_TOLERANCE_M, ReplayReport, cloud_distance, replay_demo
from tests.conftest import REPO, run_cli


@pytest.mark.slow
def test_replay_of_a_collected_demo_succeeds_exactly(reach_dataset):
    out, _ = reach_dataset
    rep = replay_demo(str(out), 1)
    assert rep.success_stored and rep.success_replayed
    assert rep.max_state_drift == 0.0 and rep.max_cloud_drift == 0.0 and rep.identical_clouds == rep.steps and rep.ok()
    by_states = replay_demo(str(out), 1, by_states=True)  # MetaWorld's observe_state renders a state as the step did
    assert by_states.identical_clouds == by_states.steps and by_states.ok()


def test_clouds_are_compared_as_sets_and_a_real_drift_fails():
    rng = np.random.default_rng(0)
    a = rng.uniform(-0.2, 0.2, (256, 3))
    assert cloud_distance(a, a[rng.permutation(256)]) == 0.0  # the same points in another order: no drift
    b = a.copy()
    b[7] = (0.0, 0.0, 0.6)  # one point moved out of the cloud, at least 40 cm from every other
    assert 0.4 <= cloud_distance(a, b) <= 0.6 + 0.2 * np.sqrt(3)
    report = ReplayReport("demo_0", 10, True, True, 0.0, 0.0, cloud_distance(a, b), 9)
    assert not report.ok() and ReplayReport("demo_0", 10, True, True, 0.0, 0.0, CLOUD_TOLERANCE_M / 2, 9).ok()
    assert not ReplayReport("demo_0", 10, True, True, 1e-3, 0.0, 0.0, 10).ok()  # states drifted: no longer the same run


@pytest.mark.slow
def test_inspect_cli_summary_render_and_replay(reach_dataset, tmp_path):
    out, _ = reach_dataset
    png = tmp_path / "c.png"
    r = run_cli("inspect_dataset", out, "--render", png, "--replay", "0")
    assert r.returncode == 0, r.stderr
    assert "demo_0" in r.stdout and "obs/point_cloud" in r.stdout and "[OK]" in r.stdout
    assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n" and png.stat().st_size > 10_000
    s = json.loads(run_cli("inspect_dataset", out, "--json").stdout)
    assert s["episodes"] == 2 and s["arrays"]["obs/point_cloud"]["shape"] == [200, 1024, 3]
    assert all(d["success"] for d in s["demos"])


@pytest.mark.parametrize("args, says", [
    (["--demo", "1"], "--demo goes with --render OUT.png (it says which demo is drawn; --replay K names its own demo"),
    (["--replay", "0", "--demo", "1"], "--demo goes with --render OUT.png"),
    (["--frames", "2"], "--frames goes with --render OUT.png"),
    (["--by-states"], "--by-states goes with --replay K"),
])
def test_an_option_without_the_one_it_qualifies_is_refused_not_ignored(reach_dataset, args, says):
    """--help says --demo and --frames are for --render (and --by-states for --replay): alone they would do nothing."""
    out, _ = reach_dataset
    r = run_cli("inspect_dataset", out, *args)
    assert r.returncode == 2 and f"error: {says}" in r.stderr and r.stdout == "", r.stderr


def test_render_draws_the_demo_and_frames_asked_for(reach_dataset, tmp_path):
    out, _ = reach_dataset
    png = tmp_path / "d1.png"
    r = run_cli("inspect_dataset", out, "--render", png, "--demo", "1", "--frames", "2")
    assert r.returncode == 0 and f"wrote {png}" in r.stdout, r.stderr
    assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    r = run_cli("inspect_dataset", out, "--render", tmp_path / "d2.png", "--demo", "2")
    assert r.returncode == 2 and "there is no demo 2" in r.stderr and not (tmp_path / "d2.png").exists(), r.stderr


def test_inspect_names_a_corrupt_file(tmp_path):
    bad = tmp_path / "bad.h5"
    bad.write_bytes(b"not hdf5 at all")
    r = run_cli("inspect_dataset", bad)
    assert r.returncode == 2 and "corrupt" in r.stderr and "Traceback" not in r.stderr


def test_a_reader_that_stops_early_ends_inspect_quietly(reach_dataset):
    """`inspect.py FILE | head`: the reader has gone before inspect writes (here `true`, at once)."""
    out, _ = reach_dataset
    r = subprocess.run(["bash", "-c", f"{sys.executable} datagen/inspect_dataset.py {out} | true; echo ${{PIPESTATUS[0]}} >&2"], cwd=REPO,
                       capture_output=True, text=True, timeout=300)
    assert "Traceback" not in r.stderr and "BrokenPipeError" not in r.stderr, r.stderr
    assert r.stderr.split()[-1] == "141"  # as a C tool killed by SIGPIPE: `set -o pipefail` sees it


@pytest.mark.slow
def test_json_with_render_and_replay_keeps_stdout_one_json_object(reach_dataset, tmp_path):
    """Fifth probe, P9: the `wrote` and `replay` lines followed the JSON on stdout, so `| python -m json.tool` failed."""
    out, _ = reach_dataset
    png = tmp_path / "c.png"
    r = run_cli("inspect_dataset", out, "--render", png, "--frames", "2", "--replay", "1", "--json")
    assert r.returncode == 0, r.stderr
    s = json.loads(r.stdout)  # the whole of stdout
    assert s["episodes"] == 2 and s["render"] == str(png) and png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    assert s["replay"]["demo"] == "demo_1" and s["replay"]["ok"] is True and s["replay"]["identical_clouds"] == s["replay"]["steps"]
    assert f"wrote {png}" in r.stderr and "replay demo_1:" in r.stderr and "[OK]" in r.stderr


def test_render_refuses_a_suffix_matplotlib_cannot_write_and_names_the_file_it_writes(reach_dataset, tmp_path):
    """Fifth probe, P10: `--render x.h5` was a traceback after the summary; `--render noext` said `wrote noext` of noext.png."""
    out, _ = reach_dataset
    r = run_cli("inspect_dataset", out, "--render", tmp_path / "x.h5")
    assert r.returncode == 2 and r.stdout == "" and "Traceback" not in r.stderr, r.stderr
    assert r.stderr.splitlines()[-1].startswith("datagen/inspect_dataset.py: error: argument --render: matplotlib cannot write .h5 files")
    assert list(tmp_path.iterdir()) == []
    r = run_cli("inspect_dataset", out, "--render", tmp_path / "noext", "--frames", "1")
    assert r.returncode == 0, r.stderr
    assert r.stdout.splitlines()[-1] == f"wrote {tmp_path / 'noext.png'}" and [p.name for p in tmp_path.iterdir()] == ["noext.png"]


@pytest.mark.parametrize("train, valid, says", [
    (["demo_0", "demo_1"], ["demo_0"], "lists demo_0 in both mask/train and mask/valid"),
    (["demo_1", "demo_7"], [], "mask/train names demo_7, which the file holds no demo for"),
])
def test_inspect_names_a_hand_edited_mask_slip(reach_dataset, tmp_path, train, valid, says):
    """Fifth probe, P12: inspect printed `masks {'train': 3, 'valid': 1}` for an overlap; it now refuses the file as
    training does, naming the demo and what to do."""
    from tests.stamp_ms.data.test_hdf5_format import set_masks

    bad = tmp_path / "edited.h5"
    shutil.copyfile(reach_dataset[0], bad)
    set_masks(bad, train, valid)
    r = run_cli("inspect_dataset", bad)
    assert r.returncode == 2 and "Traceback" not in r.stderr, r.stderr
    assert r.stderr.startswith(f"error: {bad}") and says in r.stderr and "in one mask only" in r.stderr, r.stderr
