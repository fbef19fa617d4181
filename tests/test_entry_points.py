"""The console commands of pyproject.toml are installed and are the same programs as the scripts."""

import subprocess
import sys
import tomllib
from pathlib import Path

import pytest

from tests.conftest import REPO

SCRIPTS = tomllib.loads((Path(REPO) / "pyproject.toml").read_text())["project"]["scripts"]


@pytest.mark.slow
@pytest.mark.parametrize("name", sorted(SCRIPTS))
def test_console_command_prints_the_scripts_help(name):
    module = SCRIPTS[name].split(":")[0]
    exe = Path(sys.executable).parent / name
    assert exe.exists(), f"{name} is not installed: rerun `make setup` (pip install -e .)"
    ours = subprocess.run([str(exe), "--help"], capture_output=True, text=True, timeout=120)
    theirs = subprocess.run([sys.executable, module.replace(".", "/") + ".py", "--help"], cwd=REPO,
                            capture_output=True, text=True, timeout=120)
    assert ours.returncode == theirs.returncode == 0, ours.stderr
    # the same parser: identical help after the usage block (whose program name and wrapping may differ)
    after_usage = lambda text: text.split("\n\n", 1)[1]
    assert after_usage(ours.stdout) == after_usage(theirs.stdout)
