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


def _section(doc: str, title: str) -> str:
    return doc.split(f"## {title}\n", 1)[1].split("\n## ", 1)[0]


def test_readme_option_tables_name_real_options():
    """Every --option in the README's Collect / Train / Evaluate tables exists in that CLI's parser."""
    import importlib

    doc = (Path(REPO) / "README.md").read_text()
    for title, module in [("Collect", "datagen.collect"), ("Train", "train.run"), ("Evaluate", "train.eval")]:
        table = "\n".join(line for line in _section(doc, title).splitlines() if line.startswith("| `"))
        named = set(re.findall(r"`(--[a-z0-9-]+)", table)) | set(re.findall(r", `(--[a-z0-9-]+)", table))
        parser = importlib.import_module(module).build_parser()
        known = {s for a in parser._actions for s in a.option_strings}
        assert named and named <= known, (title, sorted(named - known))
