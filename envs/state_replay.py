"""Stored simulator states observed again: each demo's clouds (and the rest of its observation) from its states.

Recloud (`datagen/recloud.py`) and the ManiSkill trajectory import (`convert.py --from maniskill`) both need
this and nothing else of an env: no expert, no physics step. `AdapterStateReplay` does it with one adapter, a
demo at a time, for every suite whose states re-render (`PointCloudEnv.observe_state`). A suite that can observe
many scenes at once names its own replay in the registry's `BATCHED_REPLAY` (ManiSkill: E scenes of one env,
`physx_cuda` on a GPU); `make_state_replay` picks it, so the callers name no suite.
"""

from __future__ import annotations

import abc
from dataclasses import dataclass
from typing import Any, Iterator, Sequence

import numpy as np

from envs.env_spec import EnvSpec
from envs.registry import batched_replay_class
from stamp_ms.devices import device_kind
from stamp_ms.errors import StampError
from stamp_ms.pointcloud import CameraPose


@dataclass(frozen=True)
class StoredDemo:
    record: dict[str, Any]  # the demo's episode_record: the variation to reset to (its seed)
    states: np.ndarray  # (T, D) flat simulator states, one per observation


def stack_frames(frames: Sequence[dict[str, np.ndarray]]) -> dict[str, np.ndarray]:
    """Per-step observation dicts as one dict of (T, ...) arrays."""
    return {k: np.stack([f[k] for f in frames]) for k in frames[0]}


def waves(demos: Sequence[StoredDemo], num_envs: int) -> Iterator[list[StoredDemo]]:
    """The demos in order, `num_envs` at a time (the last wave may hold fewer)."""
    for start in range(0, len(demos), num_envs):
        yield list(demos[start:start + num_envs])


def states_at(wave: Sequence[StoredDemo], t: int, num_envs: int) -> np.ndarray:
    """(num_envs, D): each scene's state at step t. A demo that has ended holds its last state, and scenes beyond the
    wave repeat its last demo, so every scene has a valid state; their observations are not used."""
    rows = [d.states[min(t, len(d.states) - 1)] for d in wave]
    return np.stack(rows + [rows[-1]] * (num_envs - len(rows)))


class StateReplay(abc.ABC):
    """What recloud and the import call: demos' stored states in, their observations out."""

    description: str  # for the run's summary: where and how many scenes at a time

    @classmethod
    @abc.abstractmethod
    def check(cls, num_envs: int, device: str) -> None:
        """Refuses, with what to do, a number of scenes or a device this replay cannot use (before anything is built)."""

    @abc.abstractmethod
    def observe(self, demos: Sequence[StoredDemo]) -> Iterator[dict[str, np.ndarray]]:
        """Each demo's observation of every stored state (dict of (T, ...) arrays, as the adapter observes), in order."""

    @abc.abstractmethod
    def camera_pose(self) -> CameraPose: ...

    @abc.abstractmethod
    def close(self) -> None: ...

    def __enter__(self) -> "StateReplay":
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


class AdapterStateReplay(StateReplay):
    """One adapter env of `spec`, one demo at a time on the CPU."""

    def __init__(self, spec: EnvSpec, num_envs: int = 1, device: str = "cpu") -> None:
        self.env = spec.make()
        self.description = f"the {spec.suite} adapter, one demo at a time"

    @classmethod
    def check(cls, num_envs: int, device: str) -> None:
        if num_envs != 1 or device_kind(device) != "cpu":
            raise StampError("this suite replays stored states one demo at a time on the CPU (only ManiSkill observes many "
                             "scenes at once); leave --replay-envs at 1 and --device at cpu")

    def observe(self, demos: Sequence[StoredDemo]) -> Iterator[dict[str, np.ndarray]]:
        for demo in demos:
            self.env.reset_to(demo.record, demo.states[0])
            yield stack_frames([self.env.observe_state(s) for s in demo.states])

    def camera_pose(self) -> CameraPose:
        return self.env.camera_pose()

    def close(self) -> None:
        self.env.close()


def replay_class(suite: str) -> type[StateReplay]:
    """The suite's batched replay if it has one, else `AdapterStateReplay`."""
    return batched_replay_class(suite) or AdapterStateReplay


def make_state_replay(spec: EnvSpec, num_envs: int = 1, device: str = "cpu") -> StateReplay:
    """The replay of `spec`'s suite, `num_envs` scenes at a time on `device` (refused where it cannot): the one
    constructor, so every replay is checked."""
    cls = replay_class(spec.suite)
    cls.check(num_envs, device)
    return cls(spec, num_envs, device)
