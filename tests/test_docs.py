"""The plain-h5py example in docs/dataset-format.md runs on a real collected file."""

import re
from pathlib import Path

from tests.conftest import REPO


def test_dataset_format_example_runs(reach_dataset, capsys):
    doc = (Path(REPO) / "docs" / "dataset-format.md").read_text()
    code = re.findall(r"```python\n(.*?)```", doc, re.S)[-1]
    out, _ = reach_dataset
    exec(code.replace("data/metaworld/assembly.h5", str(out)), {})
    assert "2 demos; 100 steps; success: True" in capsys.readouterr().out
