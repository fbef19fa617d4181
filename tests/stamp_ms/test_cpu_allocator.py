"""A training process restarts itself on tcmalloc, once, and stays on glibc's malloc when told to."""

import os
import subprocess
import sys

from stamp_ms.cpu_allocator import SWITCH, tcmalloc_library
from tests.conftest import REPO

PROBE = ("import os, sys; from stamp_ms.cpu_allocator import run_on_tcmalloc, tcmalloc_loaded; "
         "print('start', os.getpid(), flush=True); run_on_tcmalloc(); print('loaded' if tcmalloc_loaded() else 'system', sys.argv[1:])")


def probe(**env: str) -> list[str]:
    env = {k: v for k, v in os.environ.items() if k not in ("LD_PRELOAD", SWITCH)} | env
    r = subprocess.run([sys.executable, "-c", PROBE, "--an", "argument"], cwd=REPO, env=env, capture_output=True, text=True, timeout=60)
    assert r.returncode == 0, r.stderr
    return r.stdout.splitlines()


def test_setup_installs_tcmalloc_and_the_program_restarts_on_it_once_with_its_arguments():
    assert tcmalloc_library(), "no libtcmalloc: scripts/setup_system.sh installs Debian's libtcmalloc-minimal4"
    lines = probe()
    assert len(lines) == 3 and lines[0] == lines[1] and lines[0].startswith("start")  # the same process, started twice
    assert lines[2] == "loaded ['--an', 'argument']"


def test_stamp_malloc_system_keeps_glibc():
    lines = probe(**{SWITCH: "system"})
    assert lines[1:] == ["system ['--an', 'argument']"]


def test_the_module_runs_a_command_on_tcmalloc():
    env = {k: v for k, v in os.environ.items() if k not in ("LD_PRELOAD", SWITCH)}
    r = subprocess.run([sys.executable, "-m", "stamp_ms.cpu_allocator", sys.executable, "-c",
                        "from stamp_ms.cpu_allocator import tcmalloc_loaded; print(tcmalloc_loaded())"],
                       cwd=REPO, env=env, capture_output=True, text=True, timeout=60)
    assert (r.returncode, r.stdout) == (0, "True\n"), r.stderr
    r = subprocess.run([sys.executable, "-m", "stamp_ms.cpu_allocator"], cwd=REPO, capture_output=True, text=True, timeout=60)
    assert r.returncode == 1 and "usage:" in r.stderr
