"""scripts/bench_tables.py's refusals: a README without the block, a JSON file that is not a benchmark's output, a
missing file; each a one-line error (exit 2) with nothing written. That the committed README is current is
tests/test_docs.py's."""

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest

from tests.conftest import REPO

SCRIPT = Path(REPO) / "scripts" / "bench_tables.py"
BENCH = Path(REPO) / "docs" / "results" / "bench"


def bench_tables(*args) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, str(SCRIPT), *map(str, args)], capture_output=True, text=True, timeout=120,
                          env={**os.environ, "PYTHONPATH": REPO})


@pytest.mark.parametrize("case, says", [
    ("no block", "lacks the markers"), ("not json", "cannot be read as JSON"), ("other json", "lacks rows, ratios"),
    ("missing", "does not exist"),
])
def test_a_bad_input_is_a_one_line_error_and_writes_nothing(tmp_path, case, says):
    readme = tmp_path / "README.md"
    readme.write_text("# a readme\n" if case == "no block" else "<!-- bench-tables:start -->\n<!-- bench-tables:end -->\n")
    latency = tmp_path / "latency.json"
    if case == "not json":
        latency.write_text('{"rows": [')
    elif case == "other json":
        latency.write_text(json.dumps({"command": "x", "device": "cpu", "num_points": 512}))
    elif case == "no block":
        latency = BENCH / "latency.json"
    before = readme.read_bytes()
    r = bench_tables("--latency", latency, "--eval", BENCH / "eval_throughput.json", "--readme", readme)
    assert r.returncode == 2 and says in r.stderr and "Traceback" not in r.stderr, r.stderr
    assert readme.read_bytes() == before and sorted(p.name for p in tmp_path.iterdir()) == sorted(
        ["README.md"] + (["latency.json"] if case in ("not json", "other json") else []))
