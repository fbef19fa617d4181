"""The console commands that `pip install` puts on the PATH (pyproject.toml's [project.scripts]).

Each runs its script's `main` exactly as `python SCRIPT` does: through `run_main`, so an error is one line and exit 2,
Ctrl-C exit 130. `stamp-train` first restarts on tcmalloc, as train/run.py does, before torch is imported.
"""

from __future__ import annotations

from importlib import import_module
from typing import Callable

from stamp_ms.cli import run_main
from stamp_ms.cpu_allocator import run_on_tcmalloc

COMMANDS = {"stamp-collect": "datagen.collect", "stamp-inspect": "datagen.inspect_dataset", "stamp-convert": "datagen.convert",
            "stamp-train": "train.run", "stamp-eval": "train.eval", "stamp-recloud": "datagen.recloud", "stamp-study": "train.study"}


def command(name: str, on_tcmalloc: bool = False) -> Callable[[], None]:
    """The console entry point of command `name`."""
    def run() -> None:
        if on_tcmalloc:
            run_on_tcmalloc()  # before the script's module imports torch
        run_main(import_module(COMMANDS[name]).main)

    run.__doc__ = f"{name}: python {COMMANDS[name].replace('.', '/')}.py"
    return run


collect = command("stamp-collect")
inspect = command("stamp-inspect")
convert = command("stamp-convert")
train = command("stamp-train", on_tcmalloc=True)
evaluate = command("stamp-eval")
recloud = command("stamp-recloud")
study = command("stamp-study")
