"""Damaged demonstration files: inspect and replay name the demo, the array and what to do, never a traceback.

Issue #10, item 7: a demo without `actions` and a corrupt compressed chunk.
The helpers here also damage the training tests' files (tests/train/test_faults_training.py).
"""

import shutil
from pathlib import Path

import h5py
import pytest

from datagen.replay import replay_demo
from stamp_ms.errors import DatasetError
from tests.conftest import run_cli


@pytest.fixture(scope="module")
def tiny_dataset(tmp_path_factory) -> Path:
    """Two real 50-step reach demos with 128-point clouds."""
    out = tmp_path_factory.mktemp("faults_data") / "reach.h5"
    r = run_cli("collect", "--task", "reach", "--episodes", "2", "--max-steps", "50", "--num-points", "128", "--out", out)
    assert r.returncode == 0, r.stderr
    return out


def damaged_copy(src: Path, dst: Path) -> Path:
    shutil.copyfile(src, dst)
    return dst


def drop_array(path: Path, array: str) -> None:
    """Delete one array (e.g. data/demo_1/actions), as an interrupted or foreign writer leaves a demo."""
    with h5py.File(path, "r+") as f:
        del f[array]


def corrupt_chunk(path: Path, array: str, chunk: int = 0) -> None:
    """Overwrite bytes in the middle of one compressed chunk of `array`: its deflate stream no longer decodes."""
    with h5py.File(path, "r") as f:
        info = f[array].id.get_chunk_info(chunk)
    with open(path, "r+b") as fh:
        fh.seek(info.byte_offset + info.size // 2)
        fh.write(b"\xff" * 64)


def assert_clear(r, *words: str) -> None:
    assert r.returncode == 2, (r.returncode, r.stderr[-3000:])
    assert "Traceback" not in r.stderr, r.stderr[-3000:]
    for w in words:
        assert w in r.stderr, (w, r.stderr[-3000:])


@pytest.mark.slow
def test_a_demo_without_actions_is_named_by_inspect_and_replay(tiny_dataset, tmp_path):
    bad = damaged_copy(tiny_dataset, tmp_path / "no_actions.h5")
    drop_array(bad, "data/demo_1/actions")
    assert_clear(run_cli("inspect_dataset", bad), str(bad), "demo_1 has no actions", "Re-collect")
    assert_clear(run_cli("inspect_dataset", bad, "--replay", "1"), "demo_1 has no actions")
    with pytest.raises(DatasetError, match="demo_1 has no actions"):
        replay_demo(str(bad), 1)
    assert replay_demo(str(bad), 0).success_replayed  # the intact demo still replays


def test_a_corrupt_chunk_is_named_by_inspect_and_replay(tiny_dataset, tmp_path):
    bad = damaged_copy(tiny_dataset, tmp_path / "corrupt.h5")
    corrupt_chunk(bad, "data/demo_0/obs/point_cloud")
    assert_clear(run_cli("inspect_dataset", bad), str(bad), "demo_0/obs/point_cloud cannot be read", "corrupt", "Re-collect", "drop demo_0")
    assert_clear(run_cli("inspect_dataset", bad, "--replay", "0"), "demo_0/obs/point_cloud cannot be read")
    with pytest.raises(DatasetError, match="demo_0/obs/point_cloud cannot be read"):
        replay_demo(str(bad), 0)
