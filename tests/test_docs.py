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


def test_interop_examples_run(reach_dataset, tmp_path, capsys):
    """docs/interop.md: its convert.py commands name real options, and they and its Python examples run on a real
    collected file (the LeRobot and robomimic ones only where those are installed: not beside our pins)."""
    import importlib.util
    import shlex

    from datagen import convert
    from tests.conftest import run_cli
    from tests.datagen.test_convert import write_dp3_zarr

    doc = (Path(REPO) / "docs" / "interop.md").read_text()
    src, _ = reach_dataset
    write_dp3_zarr(tmp_path / "dp3.zarr")
    paths = {"data/metaworld/assembly.h5": src, "exported/assembly-lerobot": tmp_path / "lerobot",
             "metaworld_assembly_expert.zarr": tmp_path / "dp3.zarr", "data/assembly.h5": tmp_path / "dp3.h5"}
    commands = [shlex.split(line)[2:] for block in re.findall(r"```bash\n(.*?)```", doc, re.S)
                for line in block.splitlines() if line.startswith("python datagen/convert.py")]
    assert len(commands) == 4
    for args in commands:
        known = convert.build_parser()._option_string_actions  # the paths are the docs' placeholders: check the options
        assert all(a in known for a in args if a.startswith("--")), args
        if {"lerobot", "dp3-zarr"} & set(args):
            r = run_cli("convert", *[str(paths.get(a, a)) for a in args])
            assert r.returncode == 0, r.stderr
    ran = 0
    for code in re.findall(r"```python\n(.*?)```", doc, re.S):
        needs = re.findall(r"^(?:from|import) (lerobot|robomimic)\b", code, re.M)
        if any(importlib.util.find_spec(m) is None for m in needs):
            continue
        for placeholder, path in paths.items():
            code = code.replace(placeholder, str(path))
        exec(code, {})
        ran += 1
    assert ran >= 3
    out = capsys.readouterr().out
    assert "demo_0: 100 steps of 1024 points; 2 training demos" in out
    assert "80 fps; 2 episodes; cloud mean per coordinate" in out
    assert "episodes end at [10, 25]" in out


def test_readme_benchmark_tables_are_the_committed_json(tmp_path):
    """The README's benchmark tables are rendered from docs/results/bench/*.json (scripts/bench_tables.py), and a
    number changed in the JSON makes the check fail until the tables are rendered again."""
    import json
    import subprocess
    import sys

    script = [sys.executable, str(Path(REPO) / "scripts" / "bench_tables.py")]
    check = subprocess.run([*script, "--check"], capture_output=True, text=True)
    assert check.returncode == 0, check.stderr
    latency = json.loads((Path(REPO) / "docs/results/bench/latency.json").read_text())
    latency["rows"][0]["chunk_median_ms"] += 1.0
    (tmp_path / "latency.json").write_text(json.dumps(latency))
    readme = tmp_path / "README.md"
    readme.write_text((Path(REPO) / "README.md").read_text())
    args = ["--latency", str(tmp_path / "latency.json"), "--readme", str(readme)]
    stale = subprocess.run([*script, *args, "--check"], capture_output=True, text=True)
    assert stale.returncode == 1 and "differ" in stale.stderr
    subprocess.run([*script, *args], check=True, capture_output=True)
    assert f"{latency['rows'][0]['chunk_median_ms']:.2f}" in readme.read_text()
