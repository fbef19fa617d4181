"""Training runs on tcmalloc, because with glibc's malloc more than half of a CPU training step is page faults.

glibc gives every allocation over 32 MiB (the highest mmap threshold it allows) straight back to the kernel when it
is freed. The next step asks for it again, and the kernel zero-fills it page by page. A tiny STAMP batch (16 stretches
of 11 frames x 1,024 points) makes activations of 184 MB in the point encoder, several per step. tcmalloc keeps freed
memory for reuse; PyTorch's CPU performance guide recommends it or jemalloc for this. Measured on this project's 2-core
machine, one epoch (28 steps) of the diagnosis study's STAMP training at one thread: 3.31 s a step and 19.4 M minor page
faults with glibc, 1.42 s and 0.57 M with tcmalloc, and the weights, EMA and optimiser state bit-identical after the
epoch. The allocator changes speed, not numbers; it costs memory (peak RSS 1.9 -> 2.6 GB).

The allocator must be chosen before the process starts, so `run_on_tcmalloc` starts the program again, once, with
libtcmalloc preloaded (`scripts/setup_system.sh` installs Debian's libtcmalloc-minimal4). Nothing happens where the
library is missing, where it is already preloaded, or with STAMP_MALLOC=system. The re-exec keeps the process id, so
torchrun and the study runner keep watching the same process.
"""

from __future__ import annotations

import os
import sys
from pathlib import Path

SWITCH = "STAMP_MALLOC"  # "system": keep glibc's malloc
LIBRARIES = ("libtcmalloc_minimal.so.4", "libtcmalloc.so.4")
FOLDERS = ("/usr/lib/x86_64-linux-gnu", "/usr/lib/aarch64-linux-gnu", "/usr/lib64", "/usr/lib", "/usr/local/lib")


def tcmalloc_library() -> str | None:
    """The path of a tcmalloc shared library on this machine, or None."""
    for folder in FOLDERS:
        for name in LIBRARIES:
            if (Path(folder) / name).is_file():
                return str(Path(folder) / name)
    return None


def tcmalloc_loaded() -> bool:
    """Whether this process runs on tcmalloc (Linux: a tcmalloc library is mapped)."""
    try:
        return "tcmalloc" in Path("/proc/self/maps").read_text()
    except OSError:
        return False


def tcmalloc_environment() -> dict[str, str] | None:
    """This process's environment with tcmalloc preloaded, or None: switched off, missing, or already preloaded."""
    if os.environ.get(SWITCH, "tcmalloc") == "system" or "tcmalloc" in os.environ.get("LD_PRELOAD", ""):
        return None  # a preload that failed is not retried: the loader has already said why on stderr
    lib = tcmalloc_library()
    if lib is None:
        return None
    return dict(os.environ, LD_PRELOAD=" ".join(filter(None, [lib, os.environ.get("LD_PRELOAD", "")])),
                TCMALLOC_LARGE_ALLOC_REPORT_THRESHOLD=str(1 << 40))  # no "large alloc" line for every big tensor


def run_on_tcmalloc() -> None:
    """Start this program again with tcmalloc preloaded, unless it is switched off, missing, or already preloaded.
    Call it first thing in a program's main module, before torch is imported: the restart repeats what ran before."""
    env = tcmalloc_environment()
    if env is not None:
        sys.stdout.flush()
        sys.stderr.flush()
        os.execve(sys.executable, [sys.executable, *sys.orig_argv[1:]], env)


def main(argv: list[str]) -> None:
    """`python -m stamp_ms.cpu_allocator COMMAND ...`: run COMMAND on tcmalloc (`make test` runs pytest so)."""
    if not argv:
        sys.exit("usage: python -m stamp_ms.cpu_allocator COMMAND [ARG ...]  (runs COMMAND with tcmalloc preloaded)")
    os.execvpe(argv[0], argv, tcmalloc_environment() or dict(os.environ))


if __name__ == "__main__":
    main(sys.argv[1:])
