"""The console commands of pyproject.toml are installed and are the same programs as the scripts, errors included."""

import subprocess
import sys
import tomllib
from pathlib import Path

import pytest

from tests.conftest import REPO
from train.commands import COMMANDS

SCRIPTS = tomllib.loads((Path(REPO) / "pyproject.toml").read_text())["project"]["scripts"]


@pytest.mark.slow
@pytest.mark.parametrize("name", sorted(SCRIPTS))
def test_console_command_prints_the_scripts_help(name):
    assert SCRIPTS[name].startswith("train.commands:")
    module = COMMANDS[name]
    exe = Path(sys.executable).parent / name
    assert exe.exists(), f"{name} is not installed: rerun `make setup` (pip install -e .)"
    ours = subprocess.run([str(exe), "--help"], capture_output=True, text=True, timeout=120)
    theirs = subprocess.run([sys.executable, module.replace(".", "/") + ".py", "--help"], cwd=REPO,
                            capture_output=True, text=True, timeout=120)
    assert ours.returncode == theirs.returncode == 0, ours.stderr
    # the same parser: identical help after the usage block (whose program name and wrapping may differ)
    after_usage = lambda text: text.split("\n\n", 1)[1]
    assert after_usage(ours.stdout) == after_usage(theirs.stdout)


@pytest.mark.slow
def test_a_console_command_reports_an_error_as_the_script_does():
    """One line and exit 2, no traceback: the commands run through run_main as the scripts do."""
    exe = Path(sys.executable).parent / "stamp-train"
    r = subprocess.run([str(exe), "--data", str(Path(REPO) / "pyproject.toml"), "--policy", "dp3", "--history", "3"],
                       capture_output=True, text=True, timeout=120)
    assert r.returncode == 2 and len(r.stderr.strip().splitlines()) == 1, r.stderr
    assert r.stderr.startswith("error: --history/") and "are STAMP ablations" in r.stderr
