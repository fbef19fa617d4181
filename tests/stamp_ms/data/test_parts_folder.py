"""A run's failure and its parts folder: a folder without a finished part goes, one with parts stays for the resume,
and a full disk says which of the two happened."""

import errno

import pytest

from stamp_ms.data.hdf5_format import read_info
from stamp_ms.data.parts_folder import PartsFolder
from stamp_ms.errors import StampError
from tests.conftest import run_cli

FULL = OSError(errno.ENOSPC, "No space left on device")


def test_a_full_disk_before_the_first_part_keeps_nothing_and_says_so(tmp_path):
    folder = PartsFolder(tmp_path / "out.h5.parts", "collection")
    with pytest.raises(StampError) as e, folder.failures_explained(tmp_path / "out.h5", "attempts"):
        folder.open({"a": 1})
        raise FULL
    assert "No new attempt had finished, so no parts folder was kept" in str(e.value) and "resume" not in str(e.value)
    assert not folder.exists()


def test_a_full_disk_after_a_part_keeps_the_parts_and_says_where(tmp_path):
    folder = PartsFolder(tmp_path / "out.h5.parts", "collection")
    with pytest.raises(StampError) as e, folder.failures_explained(tmp_path / "out.h5", "attempts"):
        folder.open({"a": 1})
        folder.path("attempt_000000.h5").write_bytes(b"done")
        raise FULL
    assert f"Finished attempts are kept in {folder.root}" in str(e.value) and "again to resume" in str(e.value)
    assert [p.name for p in folder.parts()] == ["attempt_000000.h5"]


def test_another_failure_passes_through_and_an_unused_folder_goes(tmp_path):
    folder = PartsFolder(tmp_path / "out.h5.parts", "recloud")
    with pytest.raises(ValueError, match="bad camera"), folder.failures_explained(tmp_path / "out.h5", "demos"):
        folder.open({"a": 1})
        raise ValueError("bad camera")
    assert not folder.exists()


def test_remove_deletes_only_what_the_run_wrote(tmp_path, capsys):
    """Fifth probe: a training run started inside OUT.parts/ went with the parts when the collection finished."""
    folder = PartsFolder(tmp_path / "out.h5.parts", "collection")
    folder.open({"a": 1})
    for name in ("attempt_000000.h5", "attempt_000001.failed", ".tmp-123-attempt_000002.h5"):
        folder.path(name).write_bytes(b"ours")
    (folder.root / "run").mkdir()
    (folder.root / "run" / "latest.pt").write_bytes(b"a user's checkpoint")
    (folder.root / "notes.txt").write_text("a user's notes")
    folder.remove()
    assert sorted(p.name for p in folder.root.iterdir()) == ["notes.txt", "run"]
    assert (folder.root / "run" / "latest.pt").read_bytes() == b"a user's checkpoint"
    err = capsys.readouterr().err
    assert "the folder was kept: it also holds notes.txt, run/, which the collection did not write" in err, err
    assert [p.name for p in folder.parts()] == []
    (folder.root / "notes.txt").unlink()
    (folder.root / "run" / "latest.pt").unlink()
    (folder.root / "run").rmdir()
    folder.open({"a": 1})
    folder.path("attempt_000000.h5").write_bytes(b"ours")
    folder.remove()  # nothing else there: the folder goes, without a note
    assert not folder.exists() and capsys.readouterr().err == ""


@pytest.mark.slow
def test_a_collection_finishing_keeps_a_run_folder_made_inside_its_parts(tmp_path):
    """The probe's steps with the real collector: a collection stopped short keeps OUT.parts/, a training run is put in
    it, and the same command run again assembles OUT and leaves the run (and a line that says why the folder stayed)."""
    out = tmp_path / "pp.h5"
    args = ("--task", "reach", "--episodes", "2", "--max-steps", "50", "--num-points", "64", "--width", "64", "--height", "64",
            "--out", out)
    r = run_cli("collect", *args, "--max-attempts", "1")
    assert r.returncode == 2 and "Finished attempts are kept" in r.stderr, r.stderr
    run = tmp_path / "pp.h5.parts" / "run"
    run.mkdir()
    (run / "latest.pt").write_bytes(b"a user's checkpoint")
    r = run_cli("collect", *args)
    assert r.returncode == 0 and read_info(out).num_demos == 2, r.stderr
    assert sorted(p.name for p in run.parent.iterdir()) == ["run"] and (run / "latest.pt").read_bytes() == b"a user's checkpoint"
    assert "\nnote: the collection's own files were removed from" in r.stderr and "it also holds run/" in r.stderr, r.stderr
    written = out.stat().st_mtime_ns  # the kept folder holds no run of ours: the same command has nothing to do
    r = run_cli("collect", *args)
    assert r.returncode == 0 and "nothing to do" in r.stdout and "interrupted run" not in r.stdout, r.stdout + r.stderr
    assert out.stat().st_mtime_ns == written and "folder was kept" not in r.stderr
