import os
import subprocess
import sys

import pytest

REPO = os.path.dirname(os.path.dirname(os.path.dirname(os.path.abspath(__file__))))


def run_cli(script: str, *args: str, timeout: float = 600) -> subprocess.CompletedProcess:
    """Run a datagen script exactly as a user does: `python datagen/<script>.py ...` from the repo root."""
    return subprocess.run([sys.executable, f"datagen/{script}.py", *map(str, args)], cwd=REPO,
                          capture_output=True, text=True, timeout=timeout)


@pytest.fixture(scope="session")
def reach_dataset(tmp_path_factory):
    """A real 2-episode collection, shared by the read-only tests."""
    out = tmp_path_factory.mktemp("collect") / "reach.h5"
    r = run_cli("collect", "--task", "reach", "--episodes", "2", "--max-steps", "100", "--out", out)
    assert r.returncode == 0, r.stderr
    return out, r
