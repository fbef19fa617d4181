"""A run's failure and its parts folder: a folder without a finished part goes, one with parts stays for the resume,
and a full disk says which of the two happened."""

import errno

import pytest

from stamp_ms.data.parts_folder import PartsFolder
from stamp_ms.errors import StampError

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
        folder.path("attempt_0.h5").write_bytes(b"done")
        raise FULL
    assert f"Finished attempts are kept in {folder.root}" in str(e.value) and "again to resume" in str(e.value)
    assert [p.name for p in folder.parts()] == ["attempt_0.h5"]


def test_another_failure_passes_through_and_an_unused_folder_goes(tmp_path):
    folder = PartsFolder(tmp_path / "out.h5.parts", "recloud")
    with pytest.raises(ValueError, match="bad camera"), folder.failures_explained(tmp_path / "out.h5", "demos"):
        folder.open({"a": 1})
        raise ValueError("bad camera")
    assert not folder.exists()
