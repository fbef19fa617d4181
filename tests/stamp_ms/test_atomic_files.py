"""Atomic writes: the file appears whole or not at all, and no temporary file stays behind."""

import json

import pytest

from stamp_ms.atomic_files import write_json_atomic, write_text_atomic, write_text_new


def test_atomic_writes_replace_whole_files(tmp_path):
    path = write_json_atomic(tmp_path / "new" / "report.json", {"a": [1, 2]})
    assert json.loads(path.read_text()) == {"a": [1, 2]}
    write_text_atomic(path, "second")
    assert path.read_text() == "second"
    assert sorted(p.name for p in path.parent.iterdir()) == ["report.json"]


def test_write_text_new_never_replaces_a_file(tmp_path):
    path = tmp_path / "sub" / "study.toml"
    assert write_text_new(path, "a\n") == path and path.read_text() == "a\n"
    with pytest.raises(FileExistsError):
        write_text_new(path, "b\n")  # no check beforehand: the link itself refuses
    assert path.read_text() == "a\n" and sorted(p.name for p in path.parent.iterdir()) == ["study.toml"]


def test_a_replaced_file_keeps_its_mode(tmp_path):
    path = tmp_path / "doc.md"
    path.write_text("old")
    path.chmod(0o444)
    write_text_atomic(path, "new")
    assert path.read_text() == "new" and path.stat().st_mode & 0o777 == 0o444
    fresh = write_text_atomic(tmp_path / "fresh.md", "x")  # a new file takes the umask's mode, as open() gives it
    assert fresh.stat().st_mode & 0o200


def test_a_symlinked_file_stays_a_link_and_its_target_is_rewritten(tmp_path):
    target = tmp_path / "docs" / "target.md"
    target.parent.mkdir()
    target.write_text("old")
    target.chmod(0o640)
    link = tmp_path / "link.md"
    link.symlink_to(target)
    write_text_atomic(link, "new Δt")
    assert link.is_symlink() and target.read_text(encoding="utf-8") == "new Δt" and target.stat().st_mode & 0o777 == 0o640
    assert sorted(p.name for p in target.parent.iterdir()) == ["target.md"]
