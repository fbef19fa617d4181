"""A training process restarts itself on tcmalloc, once, and stays on its malloc when told to, when the user preloaded
another one, and when a host runs it inside."""

import os
import subprocess
import sys

from stamp_ms.cpu_allocator import RESTARTED, SWITCH, tcmalloc_library
from tests.conftest import REPO

PROBE = ("import os, sys; from stamp_ms.cpu_allocator import run_on_tcmalloc, tcmalloc_loaded; "
         "print('start', os.getpid(), flush=True); run_on_tcmalloc(); print('loaded' if tcmalloc_loaded() else 'system', sys.argv[1:])")


def glibc_environment(**env: str) -> dict[str, str]:
    """This environment as a user's shell has it: not under `make test`'s tcmalloc."""
    return {k: v for k, v in os.environ.items() if k not in ("LD_PRELOAD", SWITCH, RESTARTED)} | env


def probe(**env: str) -> list[str]:
    """The probe's output lines; on a machine with tcmalloc, so that "system" means it was kept off, not missing."""
    assert tcmalloc_library(), "no libtcmalloc: scripts/setup_system.sh installs Debian's libtcmalloc-minimal4"
    r = subprocess.run([sys.executable, "-c", PROBE, "--an", "argument"], cwd=REPO, env=glibc_environment(**env),
                       capture_output=True, text=True, timeout=60)
    assert r.returncode == 0, r.stderr
    return r.stdout.splitlines()


def test_setup_installs_tcmalloc_and_the_program_restarts_on_it_once_with_its_arguments():
    assert tcmalloc_library(), "no libtcmalloc: scripts/setup_system.sh installs Debian's libtcmalloc-minimal4"
    lines = probe()
    assert len(lines) == 3 and lines[0] == lines[1] and lines[0].startswith("start")  # the same process, started twice
    assert lines[2] == "loaded ['--an', 'argument']"


def test_stamp_malloc_system_keeps_glibc_and_another_value_is_refused():
    lines = probe(**{SWITCH: "system"})
    assert lines[1:] == ["system ['--an', 'argument']"]
    r = subprocess.run([sys.executable, "-c", PROBE], cwd=REPO, env=glibc_environment(**{SWITCH: "glibc"}),
                       capture_output=True, text=True, timeout=60)
    assert r.returncode == 2 and f"{SWITCH}='glibc'" in r.stderr and f"{SWITCH}=system" in r.stderr


def test_no_restart_over_a_preloaded_malloc_or_a_second_time():
    """A user's jemalloc stays (the loader only warns that this one is missing), and a restarted environment whose
    preload the loader dropped does not restart again."""
    assert probe(LD_PRELOAD="/nonexistent/libjemalloc.so.2")[1:] == ["system ['--an', 'argument']"]
    assert probe(**{RESTARTED: "1"})[1:] == ["system ['--an', 'argument']"]


def test_a_host_running_the_program_inside_is_not_replaced(tmp_path):
    """runpy (as IPython's %run) runs the program as __main__ inside the host: a restart would replace the host."""
    (tmp_path / "program.py").write_text(PROBE)
    assert tcmalloc_library()
    host = f"import runpy; runpy.run_path({str(tmp_path / 'program.py')!r}, run_name='__main__'); print('host goes on')"
    r = subprocess.run([sys.executable, "-c", host], cwd=REPO, env=glibc_environment(), capture_output=True, text=True, timeout=60)
    assert r.returncode == 0, r.stderr
    assert r.stdout.splitlines()[1:] == ["system []", "host goes on"]


def test_the_module_runs_a_command_on_tcmalloc():
    r = subprocess.run([sys.executable, "-m", "stamp_ms.cpu_allocator", sys.executable, "-c",
                        "from stamp_ms.cpu_allocator import tcmalloc_loaded; print(tcmalloc_loaded())"],
                       cwd=REPO, env=glibc_environment(), capture_output=True, text=True, timeout=60)
    assert (r.returncode, r.stdout) == (0, "True\n"), r.stderr
    r = subprocess.run([sys.executable, "-m", "stamp_ms.cpu_allocator"], cwd=REPO, capture_output=True, text=True, timeout=60)
    assert r.returncode == 1 and "usage:" in r.stderr
