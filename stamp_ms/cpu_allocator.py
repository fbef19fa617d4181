"""Training runs on tcmalloc, because with glibc's malloc more than half of a CPU training step is page faults.

glibc gives every allocation over 32 MiB (the highest mmap threshold it allows) straight back to the kernel when it
is freed. The next step asks for it again, and the kernel zero-fills it page by page. A tiny STAMP batch (16 stretches
of 11 frames x 1,024 points) makes activations of 184 MB in the point encoder, several per step. tcmalloc keeps freed
memory for reuse; PyTorch's CPU performance guide recommends it or jemalloc for this. Measured on this project's 2-core
machine, one epoch (28 steps) of the diagnosis study's STAMP training at one thread: 3.31 s a step and 19.4 M minor page
faults with glibc, 1.42 s and 0.57 M with tcmalloc, and the weights, EMA and optimiser state bit-identical after the
epoch. The allocator changes speed, not numbers; it costs memory (peak RSS 1.9 -> 2.6 GB).

The allocator must be chosen before the process starts, so `run_on_tcmalloc` starts the program again, once, with
libtcmalloc preloaded (`scripts/setup_system.sh` installs Debian's libtcmalloc-minimal4). The re-exec keeps the process
id, so torchrun and the study runner keep watching the same process, and the processes it starts (rollout workers,
ffmpeg) inherit the preload. Nothing happens with STAMP_MALLOC=system, where another malloc is already preloaded, where
the program runs inside a host (IPython's %run, runpy), or a second time; where the library is missing it says so once.
"""

from __future__ import annotations

import os
import sys
import sysconfig
from pathlib import Path

SWITCH = "STAMP_MALLOC"  # tcmalloc (the default) or system: keep glibc's malloc
CHOICES = ("tcmalloc", "system")
RESTARTED = "STAMP_MALLOC_RESTARTED"  # set in the restarted environment: never restart twice, even if the loader dropped the preload
MALLOCS = ("tcmalloc", "jemalloc", "mimalloc", "hoard")  # a preload naming one of these is the user's choice of malloc
LIBRARIES = ("libtcmalloc_minimal.so.4", "libtcmalloc.so.4")


def malloc_choice() -> str:
    """STAMP_MALLOC's value; anything but tcmalloc or system is refused, not read as the default."""
    choice = os.environ.get(SWITCH, "tcmalloc")
    if choice not in CHOICES:
        print(f"error: {SWITCH}={choice!r}: use {SWITCH}=tcmalloc (the default) or {SWITCH}=system (glibc's malloc)", file=sys.stderr)
        sys.exit(2)
    return choice


def tcmalloc_library() -> str | None:
    """The path of a tcmalloc shared library on this Linux machine (its own architecture's folder first), or None."""
    if not sys.platform.startswith("linux"):
        return None
    multiarch = sysconfig.get_config_var("MULTIARCH")
    folders = [Path(sys.base_prefix) / "lib", *([Path("/usr/lib") / multiarch] if multiarch else []),
               Path("/usr/lib64"), Path("/usr/lib"), Path("/usr/local/lib")]
    for folder in folders:
        for name in LIBRARIES:
            if (folder / name).is_file():
                return str(folder / name)
    return None


def malloc_in_use() -> str:
    """The malloc this process runs on: tcmalloc, jemalloc, mimalloc or hoard where its library is mapped (Linux),
    else "system"."""
    try:
        maps = Path("/proc/self/maps").read_text()
    except OSError:
        return "system"
    return next((m for m in MALLOCS if m in maps), "system")


def tcmalloc_loaded() -> bool:
    """Whether this process runs on tcmalloc."""
    return malloc_in_use() == "tcmalloc"


def declined() -> bool:
    """Whether to stay on this process's malloc: switched off, restarted before, or a malloc (tcmalloc too) preloaded."""
    preload = os.environ.get("LD_PRELOAD", "")
    return malloc_choice() == "system" or bool(os.environ.get(RESTARTED)) or any(m in preload for m in MALLOCS)


def tcmalloc_environment() -> dict[str, str] | None:
    """This process's environment with tcmalloc preloaded, or None where declined or the library is missing (which is
    said on stderr)."""
    if declined():
        return None  # a preload that failed is not retried: the loader has already said why on stderr
    lib = tcmalloc_library()
    if lib is None:
        if sys.platform.startswith("linux"):
            print("note: no libtcmalloc on this machine, so this runs on glibc's malloc, ~2.3x slower a CPU training step "
                  f"(stamp_ms/cpu_allocator.py). scripts/setup_system.sh installs it; {SWITCH}=system hides this note.",
                  file=sys.stderr)
        return None
    preload = os.environ.get("LD_PRELOAD", "")
    return dict(os.environ, LD_PRELOAD=" ".join(filter(None, [lib, preload])), **{RESTARTED: "1"},
                TCMALLOC_LARGE_ALLOC_REPORT_THRESHOLD=str(1 << 40))  # no "large alloc" line for every big tensor


def started_for_this_program() -> bool:
    """Whether the interpreter was started to run this program (`python [options] SCRIPT|-m MODULE|-c CODE ARGS`), so
    that a restart repeats it, and not a host running it inside (IPython's %run, runpy), which a restart would replace."""
    import __main__

    head = sys.orig_argv[len(sys.orig_argv) - len(sys.argv)] if len(sys.orig_argv) > len(sys.argv) else None
    if head is None or sys.orig_argv[len(sys.orig_argv) - len(sys.argv) + 1:] != sys.argv[1:]:
        return False
    if sys.argv[0] == "-c":
        return True
    spec = getattr(__main__, "__spec__", None)
    if spec is not None and head in (spec.name, spec.name.removesuffix(".__main__")):  # python -m MODULE (or PACKAGE)
        return True
    main_file = getattr(__main__, "__file__", None)
    return main_file is not None and Path(head).resolve() == Path(main_file).resolve()


def run_on_tcmalloc() -> None:
    """Start this program again with tcmalloc preloaded, unless declined, missing, or run inside a host. Call it first
    thing in a program's main module, before torch is imported: the restart repeats what ran before."""
    env = tcmalloc_environment()
    if env is not None and started_for_this_program():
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
