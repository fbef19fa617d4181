"""Ctrl-C during a training stops it at the end of the step, with latest.pt saved, so nothing since the last save
is lost: a second Ctrl-C stops at once, as before.

The first Ctrl-C only sets a flag that the training loop reads between steps (an evaluation under way finishes
first): stopping inside a step could leave the weights, EMA and optimiser at different steps. Nothing is installed
where Ctrl-C is ignored, off the main thread, or under DistributedDataParallel, where ranks stopping at different
steps would wait for each other for ever; there Ctrl-C stops at once, and the last save is what is kept.
"""

from __future__ import annotations

import os
import signal
import threading
from types import FrameType, TracebackType
from typing import Any, Callable, Union

Handler = Union[Callable[[int, Union[FrameType, None]], Any], int, None]  # what signal.signal returns


class StopRequest:
    """A context in which the first Ctrl-C sets `requested` and a second one raises KeyboardInterrupt."""

    def __init__(self, enabled: bool = True) -> None:
        self.requested = False
        self._enabled = (enabled and threading.current_thread() is threading.main_thread()
                         and signal.getsignal(signal.SIGINT) is signal.default_int_handler)
        self._old: Handler = None

    def _on_interrupt(self, signum: int, frame: FrameType | None) -> None:
        if self.requested:
            raise KeyboardInterrupt
        self.requested = True  # os.write: a print could meet the stderr write this signal interrupted
        os.write(2, b"\nCtrl-C: stopping after this step (or the evaluation under way) and saving latest.pt; Ctrl-C again stops at once\n")

    def __enter__(self) -> StopRequest:
        if self._enabled:
            self._old = signal.signal(signal.SIGINT, self._on_interrupt)
        return self

    def __exit__(self, kind: type[BaseException] | None, value: BaseException | None, tb: TracebackType | None) -> None:
        if self._enabled:
            signal.signal(signal.SIGINT, self._old)


def ignore_ctrl_c(worker_id: int | None = None) -> None:
    """A DataLoader worker's first act: Ctrl-C is the training's to handle (a terminal sends it to every process).
    Not `children_ignore_interrupts` around the workers' start: with the training's other threads (TensorBoard's
    writer, tqdm's monitor) the kernel may hand a press during that window to a thread where it is lost."""
    signal.signal(signal.SIGINT, signal.SIG_IGN)
