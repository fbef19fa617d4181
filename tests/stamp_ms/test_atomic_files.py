"""Atomic writes: the file appears whole or not at all, and no temporary file stays behind."""

import json

from stamp_ms.atomic_files import write_json_atomic, write_text_atomic


def test_atomic_writes_replace_whole_files(tmp_path):
    path = write_json_atomic(tmp_path / "new" / "report.json", {"a": [1, 2]})
    assert json.loads(path.read_text()) == {"a": [1, 2]}
    write_text_atomic(path, "second")
    assert path.read_text() == "second"
    assert sorted(p.name for p in path.parent.iterdir()) == ["report.json"]
