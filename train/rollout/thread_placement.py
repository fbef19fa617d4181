"""How many torch threads the policy gets while simulator worker processes share the machine's cores."""

from __future__ import annotations

import contextlib
import os
from typing import Iterator

import torch


@contextlib.contextmanager
def threads_beside(workers: int) -> Iterator[None]:
    """The policy's torch threads while `workers` simulator processes share the cores: the cores they leave, at
    least one (restored after). Threads that outnumber the cores spin against the workers' (see
    `envs.worker_pool.single_threaded_children`); the actions change by float rounding only."""
    before = torch.get_num_threads()
    if workers:
        torch.set_num_threads(max(1, min(before, len(os.sched_getaffinity(0)) - workers)))
    try:
        yield
    finally:
        torch.set_num_threads(before)
