"""The policy's threads beside simulator worker processes."""

import os

import torch

from train.rollout.thread_placement import threads_beside


def test_the_policy_leaves_the_workers_their_cores_and_gets_its_threads_back():
    cores = len(os.sched_getaffinity(0))
    before = torch.get_num_threads()
    try:
        torch.set_num_threads(cores)
        with threads_beside(1):
            assert torch.get_num_threads() == max(1, cores - 1)
        assert torch.get_num_threads() == cores
        with threads_beside(cores + 3):  # more workers than cores: one thread still
            assert torch.get_num_threads() == 1
        with threads_beside(0):  # nothing beside it (a GPU simulator): untouched
            assert torch.get_num_threads() == cores
    finally:
        torch.set_num_threads(before)
