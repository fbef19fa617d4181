import os

os.environ.setdefault("MUJOCO_GL", "egl")
os.environ.setdefault("PYOPENGL_PLATFORM", "egl")
# Ray starts its workers at nice 15 (for a responsive head node); beside anything else running (another test run, a
# study at nice 19 counts too) the study tests' stages would then get little CPU. Tests only: a user's study keeps
# Ray's default.
os.environ.setdefault("RAY_worker_niceness", "0")
# Two pytest-xdist workers (`make test`) on 2 cores: one compute thread per process. With torch's default of one per
# core, two workers' OpenMP teams wait on each other (the overfit test took 24 min instead of 3.6, measured). The
# programs the tests start inherit it, so a test's own worker processes stay one thread each too.
if os.environ.get("PYTEST_XDIST_WORKER"):
    os.environ.setdefault("OMP_NUM_THREADS", "1")
    os.environ.setdefault("MKL_NUM_THREADS", "1")

import pathlib
import signal
import subprocess
import sys
import time

import pytest

REPO = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
REPO_PATH = pathlib.Path(REPO)
# The longest files, longest first (measured: `pytest --durations=0`, minutes summed per file, one process): handed out
# first, so that no worker starts one of them while the other has only short files left.
LONGEST_FILES = ("tests/train/test_trainer.py", "tests/train/test_study.py", "tests/datagen/test_recloud.py",
                 "tests/train/test_eval.py", "tests/train/test_eval_maniskill.py")


def pytest_collection_modifyitems(config, items) -> None:
    """The longest files first, then the other files with slow tests, each file's tests together and in order, so that
    two workers, handed whole files in this order, end at about the same time instead of one starting a long file last. `gpu` tests run
    where CUDA is (bench/gpu_check.sh on a lent device) and are skipped elsewhere."""
    import torch

    slow_files = {item.path for item in items if "slow" in item.keywords}
    longest = {REPO_PATH / f: i for i, f in enumerate(LONGEST_FILES)}
    items.sort(key=lambda item: (longest.get(item.path, len(longest)), item.path not in slow_files))  # stable sort
    if torch.cuda.is_available():
        return
    skip = pytest.mark.skip(reason="needs CUDA (run by bench/gpu_check.sh on a GPU machine)")
    for item in items:
        if "gpu" in item.keywords:
            item.add_marker(skip)


def run_cli(script: str, *args: str, timeout: float = 600) -> subprocess.CompletedProcess:
    """Run a datagen script exactly as a user does: `python datagen/<script>.py ...` from the repo root."""
    return subprocess.run([sys.executable, f"datagen/{script}.py", *map(str, args)], cwd=REPO,
                          capture_output=True, text=True, timeout=timeout)


def assert_same_demos(a_path, b_path, demos, names) -> None:
    """Arrays `names` of `demos` are bit-equal in two dataset files (a resumed run vs an uninterrupted one)."""
    import h5py
    import numpy as np

    with h5py.File(a_path, "r") as a, h5py.File(b_path, "r") as b:
        for k in demos:
            for name in names:
                assert np.array_equal(a[f"data/{k}/{name}"][()], b[f"data/{k}/{name}"][()]), (k, name)


def kill_collection(args: list, out, parts_done: int, timeout: float, poll: float = 0.2) -> list:
    """Start `collect.py ARGS --out OUT`, `kill -9` it once `parts_done` attempts are finished (or at
    `timeout` seconds); returns the finished attempts it left in OUT.parts."""
    from datagen.collection import PartsDir

    proc = subprocess.Popen([sys.executable, "datagen/collect.py", *map(str, args), "--out", str(out)], cwd=REPO,
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE)
    parts = PartsDir(out)
    deadline = time.time() + timeout
    while time.time() < deadline and not (parts.exists() and len(parts.done()) >= parts_done):
        time.sleep(poll)
    os.kill(proc.pid, signal.SIGKILL)
    proc.wait()
    return parts.done()


def ctrl_c(args: list, when, timeout: float = 300) -> subprocess.CompletedProcess:
    """Run `python ARGS` from the repo root and press Ctrl-C once `when(pid)` holds: SIGINT to its whole process group,
    as a terminal sends it, workers included. Returns the finished process (returncode, stdout, stderr)."""
    def as_a_shell_starts_it() -> None:  # pytest's process may ignore or block SIGINT; a shell's child does neither
        signal.signal(signal.SIGINT, signal.SIG_DFL)
        signal.pthread_sigmask(signal.SIG_UNBLOCK, {signal.SIGINT})

    proc = subprocess.Popen([sys.executable, *map(str, args)], cwd=REPO, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                            start_new_session=True, preexec_fn=as_a_shell_starts_it)
    deadline = time.time() + timeout
    while time.time() < deadline and not when(proc.pid) and proc.poll() is None:
        time.sleep(0.2)
    os.killpg(proc.pid, signal.SIGINT)
    out, err = proc.communicate(timeout=120)
    deadline = time.time() + 20  # nothing of the group outlives it (a helper such as the resource tracker exits just after)
    while True:
        try:
            os.killpg(proc.pid, 0)
        except ProcessLookupError:
            break
        assert time.time() < deadline, f"processes of {args[0]} survived Ctrl-C: " + subprocess.run(
            ["ps", "-o", "pid,stat,args", "-g", str(proc.pid)], capture_output=True, text=True).stdout
        time.sleep(0.2)
    return subprocess.CompletedProcess(proc.args, proc.returncode, out, err)


def worker_processes(pid: int) -> list[int]:
    """The multiprocessing workers that process `pid` has spawned (its resource tracker left out)."""
    out = subprocess.run(["ps", "-ww", "--ppid", str(pid), "-o", "pid=,args="], capture_output=True, text=True).stdout  # -ww: whole lines
    return [int(line.split()[0]) for line in out.splitlines() if "spawn_main" in line]


@pytest.fixture(scope="session")
def reach_dataset(tmp_path_factory):
    """A real 2-episode collection, shared by the read-only tests."""
    out = tmp_path_factory.mktemp("collect") / "reach.h5"
    r = run_cli("collect", "--task", "reach", "--episodes", "2", "--max-steps", "100", "--out", out)
    assert r.returncode == 0, r.stderr
    return out, r


MANISKILL_ARGS = ("--suite", "maniskill", "--task", "PickCube-v1", "--episodes", "2", "--max-steps", "150")


@pytest.fixture(scope="session")
def maniskill_dataset(tmp_path_factory):
    """A real 2-episode motion-planned PickCube-v1 collection, shared by the read-only tests."""
    out = tmp_path_factory.mktemp("collect_maniskill") / "pick_cube.h5"
    r = run_cli("collect", *MANISKILL_ARGS, "--out", out)
    assert r.returncode == 0, r.stderr
    return out, r


ADROIT_ARGS = ("--suite", "adroit", "--task", "hammer", "--episodes", "2", "--max-steps", "60")  # the expert succeeds at step ~37


def adroit_experts_or_skip() -> None:
    """Adroit collection needs the DAPG weights, which live outside the repository (docs/adroit.md)."""
    from envs.adroit_expert import weights_file, weights_location

    path = weights_file(weights_location(), "hammer")
    if not path.is_file():
        pytest.skip(f"Adroit DAPG expert weights not found at {path} (set $STAMP_ADROIT_EXPERTS; see docs/adroit.md)")


@pytest.fixture(scope="session")
def adroit_dataset(tmp_path_factory):
    """A real 2-episode DAPG-expert hammer collection, shared by the read-only tests."""
    adroit_experts_or_skip()
    out = tmp_path_factory.mktemp("collect_adroit") / "hammer.h5"
    r = run_cli("collect", *ADROIT_ARGS, "--out", out)
    assert r.returncode == 0, r.stderr
    return out, r
