"""Resumable, parallel collection of expert episodes into one HDF5 file.

Every attempt (episode index j, seed from `episode_seed(seed, j)`) is written
as its own small file under `OUT.parts/` (temporary name, then renamed), or
marked failed. The output file is assembled from those only when enough
successes exist, under a temporary name that is renamed into place. So a run
killed at any moment leaves complete files only, and running the same command
again skips every attempt already done. The kept episodes are the first K
successes in attempt order, whatever the number of workers.
"""

from __future__ import annotations

import json
import os
import pickle
import time
from concurrent.futures import FIRST_COMPLETED, Future, ProcessPoolExecutor, wait
from contextlib import ExitStack
from dataclasses import dataclass, field
from multiprocessing import get_context
from pathlib import Path
from typing import Any, Callable

import numpy as np

from envs import PointCloudEnv
from envs.base import ExpertFailed, StepResult
from envs.env_spec import EnvSpec
from envs.seeding import episode_seed
from stamp_ms.atomic_files import write_text_atomic
from stamp_ms.config_diff import config_differences
from stamp_ms.data.hdf5_format import (
    Episode,
    data_attrs,
    demo_attrs,
    demo_group,
    demo_keys,
    open_dataset,
    open_demo_file,
    write_dataset,
    write_demo_file,
)
from stamp_ms.data.parts_folder import PartsFolder
from stamp_ms.errors import DatasetError, StampError
from stamp_ms.output_lock import exclusive_output
from stamp_ms.provenance import package_versions, provenance
from stamp_ms.worker_lifetime import children_ignore_interrupts, die_with_parent, stop_worker_processes


@dataclass(frozen=True)
class CollectConfig(EnvSpec):
    """Everything that decides what an episode looks like: the environment and the seed its episodes' seeds come from;
    stored in the file and checked on resume."""

    seed: int = 0

    def to_dict(self) -> dict[str, Any]:
        d = super().to_dict()
        return {k: d[k] for k in ("suite", "task", "obs", "max_steps", "seed", "env_options")}  # the order files have

    @classmethod
    def from_dict(cls, d: dict[str, Any], **fields: Any) -> "CollectConfig":
        """Also reads configs of files written before a field existed: it takes its default (as they were made)."""
        return super().from_dict(d, seed=int(d["seed"]), **fields)


def migrated(settings: dict[str, Any]) -> dict[str, Any]:
    """A stored config as today's code writes it, so an older file is compared field by field, not refused for its age."""
    try:
        return CollectConfig.from_dict(settings).to_dict()
    except (KeyError, TypeError, ValueError):
        return settings


# ---- one episode ----------------------------------------------------------


@dataclass
class AttemptResult:
    attempt: int
    success: bool
    steps: int
    padded_frames: int
    seconds: float


def run_expert_episode(env: PointCloudEnv, cfg: CollectConfig, attempt: int) -> Episode:
    """Run the suite's expert from the variation of `attempt`: exactly `max_steps` steps for a per-step
    expert, up to the end of its plan (at most `max_steps`) for an episode-level one."""
    seed = episode_seed(cfg.seed, attempt)
    frames: dict[str, list[np.ndarray]] = {}
    actions, rewards, states, padded = [], [], [], []
    success_step = -1
    final_success = False

    def on_step(obs: dict[str, np.ndarray], state: np.ndarray, action: np.ndarray, result: StepResult) -> None:
        nonlocal success_step, final_success
        for k, v in obs.items():
            if k != "num_padded":
                frames.setdefault(k, []).append(v)
        padded.append(int(obs["num_padded"]))
        states.append(state)
        actions.append(action)
        rewards.append(result.reward)
        if result.success and success_step < 0:
            success_step = len(actions) - 1
        final_success = result.success

    try:
        env.run_expert(seed, cfg.max_steps, on_step)
        failure = ""
    except ExpertFailed as e:
        failure = str(e)
    record = env.episode_record()
    if not actions:  # the expert found no plan at all: a failed attempt with nothing to store
        return Episode(np.zeros((0, 1), np.float32), np.zeros(0, np.float32), np.zeros(0, np.uint8), {},
                       attrs={"attempt": attempt, "seed": seed, "success": False, "expert_failure": failure, "padded_frames": 0})
    T = len(actions)
    dones = np.zeros(T, dtype=np.uint8)
    dones[-1] = 1
    padded_arr = np.asarray(padded)
    return Episode(
        actions=np.asarray(actions, dtype=np.float32),
        rewards=np.asarray(rewards, dtype=np.float32),
        dones=dones,
        states=np.asarray(states),
        final_state=env.get_sim_state(),
        obs={k: np.stack(v) for k, v in frames.items()},
        attrs={
            "attempt": attempt,
            "seed": seed,
            "success": success_step >= 0 and not failure,
            "success_step": success_step,
            "final_success": bool(final_success),
            "expert": env.expert_name,
            "episode_record": record,
            "camera": env.camera_pose().to_dict(),
            "env_args": env.env_args(),
            "padded_frames": int((padded_arr > 0).sum()),
            "max_padded_points": int(padded_arr.max()),
        },
    )


# ---- the parts directory --------------------------------------------------


class PartsDir:
    """`OUT.parts/`: settings.json, attempt_XXXXXX.h5 (successes) and attempt_XXXXXX.failed (failures)."""

    def __init__(self, out: Path) -> None:
        self.folder = PartsFolder(out.with_name(out.name + ".parts"), "collection")
        self.root = self.folder.root

    def exists(self) -> bool:
        return self.folder.exists()

    def open(self, settings: dict[str, Any]) -> None:
        self.folder.open(settings, migrate=migrated)

    def success_path(self, attempt: int) -> Path:
        return self.folder.path(f"attempt_{attempt:06d}.h5")

    def failed_path(self, attempt: int) -> Path:
        return self.folder.path(f"attempt_{attempt:06d}.failed")

    def done(self) -> dict[int, bool]:
        """Each finished attempt and whether it succeeded."""
        return {int(p.name.split("_")[1].split(".")[0]): p.suffix == ".h5" for p in self.folder.parts("attempt_*")}

    def save(self, ep: Episode) -> None:
        j = int(ep.attrs["attempt"])
        if ep.attrs["success"]:
            write_demo_file(self.success_path(j), ep)
        else:
            failed = {"attempt": j, "seed": ep.attrs["seed"]}
            if ep.attrs.get("expert_failure"):
                failed["expert_failure"] = ep.attrs["expert_failure"]
            write_text_atomic(self.failed_path(j), json.dumps(failed))

    def remove(self) -> None:
        self.folder.remove()


# ---- workers --------------------------------------------------------------

_worker_env: PointCloudEnv | None = None
_worker_cfg: CollectConfig | None = None
_worker_parts: PartsDir | None = None
_worker_failure: Exception | None = None  # what building the environment raised in a pool worker


def _init_worker(cfg: CollectConfig, out: str, parent_pid: int | None = None) -> None:
    global _worker_env, _worker_cfg, _worker_parts, _worker_failure
    if parent_pid is not None:
        die_with_parent(parent_pid)
    _worker_cfg = cfg
    _worker_parts = PartsDir(Path(out))
    # A bad --camera fails here. In a pool worker (parent_pid given) the first attempt raises it: an initializer's
    # error only breaks the pool (BrokenProcessPool, the cause lost).
    try:
        _worker_env = cfg.make()
    except Exception as e:
        if parent_pid is None:
            raise
        _worker_failure = e if _survives_pickling(e) else StampError(f"building the environment failed: "
                                                                       f"{type(e).__name__}: {e}")


def _survives_pickling(e: Exception) -> bool:
    """Whether `e` reaches the parent as itself: one that does not unpickle there (an __init__ with other arguments
    than its args) breaks the pool again."""
    try:
        pickle.loads(pickle.dumps(e))
    except Exception:
        return False
    return True


def _run_attempt(attempt: int) -> AttemptResult:
    if _worker_failure is not None:
        raise _worker_failure
    assert _worker_env is not None and _worker_cfg is not None and _worker_parts is not None
    t0 = time.perf_counter()
    ep = run_expert_episode(_worker_env, _worker_cfg, attempt)
    _worker_parts.save(ep)
    return AttemptResult(attempt, bool(ep.attrs["success"]), ep.num_samples, int(ep.attrs["padded_frames"]), time.perf_counter() - t0)


def _close_worker() -> None:
    if _worker_env is not None:
        _worker_env.close()


# ---- the whole run --------------------------------------------------------


@dataclass
class CollectSummary:
    out: str
    kept: int
    tried: int
    new_attempts: int
    seconds: float
    steps: int
    padded_frames: int
    attempts_failed: list[int] = field(default_factory=list)
    assembled: bool = False  # the output file was (re)written by this run


def existing_attempts(out: Path, settings: dict[str, Any]) -> dict[int, bool]:
    """Attempts already in a finished output file; refuses a file made with other settings."""
    if not out.exists():
        return {}
    with open_dataset(out) as f:
        attrs = data_attrs(f)
        diffs = config_differences(migrated(attrs["config"]), settings)
        if diffs:
            raise DatasetError(
                f"{out} already exists and was made with other settings:\n  "
                + "\n  ".join(diffs)
                + "\nIt was left untouched. Pass the settings it was made with to extend it (a MetaWorld file "
                "made before the table-free default crop: --obs-preset with-table), choose another --out, "
                "or delete the file to re-collect."
            )
        done = {int(demo_attrs(demo_group(f, k))["attempt"]): True for k in demo_keys(f)}
    for j in attrs.get("attempts_failed", []):
        done[int(j)] = False
    return done


def _kept_attempts(done: dict[int, bool], episodes: int) -> list[int] | None:
    """The first `episodes` successes, if the attempts so far form a prefix that holds them."""
    kept = []
    for j in range(len(done) + 1):
        if j not in done:
            return None
        if done[j]:
            kept.append(j)
            if len(kept) == episodes:
                return kept
    return None


def collect(
    cfg: CollectConfig,
    out: str | os.PathLike,
    episodes: int,
    *,
    workers: int = 1,
    max_attempts: int | None = None,
    valid_fraction: float = 0.1,
    command: str = "",
    progress: Callable[[int, int, int], None] | None = None,
) -> CollectSummary:
    """Collect until `out` holds `episodes` successful demos; resumes whatever was done before.

    One writer per output: a second collection into the same `out` refuses at once, naming this one."""
    with exclusive_output(out, "a collection"), PartsDir(Path(out)).folder.failures_explained(out, "attempts"):
        return _collect(cfg, Path(out), episodes, workers=workers, max_attempts=max_attempts,
                        valid_fraction=valid_fraction, command=command, progress=progress)


class _Attempts:
    """Which attempts are done (and whether each succeeded), which are running, and which to start next: in attempt
    order, while the running ones, even if all succeed, would not complete the first `episodes` successes."""

    def __init__(self, done: dict[int, bool], episodes: int, max_attempts: int) -> None:
        self.done, self.episodes, self.max_attempts = done, episodes, max_attempts
        self.running: set[int] = set()
        self.new = self.steps = self.padded = 0  # what this run added

    def kept(self) -> list[int] | None:
        return _kept_attempts(self.done, self.episodes)

    def start(self) -> int | None:
        """The next attempt to run, or None when none is wanted (enough are done or running, or the limit is reached)."""
        optimistic = {**self.done, **dict.fromkeys(self.running, True)}
        if _kept_attempts(optimistic, self.episodes) is not None or len(self.done) + len(self.running) >= self.max_attempts:
            return None
        j = 0
        while j in self.done or j in self.running:
            j += 1
        self.running.add(j)
        return j

    def finish(self, r: AttemptResult) -> None:
        self.running.discard(r.attempt)
        self.done[r.attempt] = r.success
        self.new += 1
        self.steps += r.steps
        self.padded += r.padded_frames


def _collect(cfg: CollectConfig, out: Path, episodes: int, *, workers: int, max_attempts: int | None,
             valid_fraction: float, command: str, progress: Callable[[int, int, int], None] | None) -> CollectSummary:
    settings = cfg.to_dict()
    in_file = existing_attempts(out, settings)
    parts = PartsDir(out)
    if _kept_attempts(in_file, episodes) is not None and not parts.exists():
        n = sum(in_file.values())
        return CollectSummary(str(out), n, len(in_file), 0, 0.0, 0, 0, [j for j, ok in in_file.items() if not ok])
    parts.open(settings)
    attempts = _Attempts({**in_file, **parts.done()}, episodes, max_attempts or 3 * episodes + 10)
    t0 = time.perf_counter()
    report = (lambda: progress(sum(attempts.done.values()), len(attempts.done), episodes)) if progress else (lambda: None)
    report()
    if workers > 1:
        _run_in_workers(attempts, cfg, out, workers, report)
    else:
        _run_here(attempts, cfg, out, report)
    kept = attempts.kept()
    assert kept is not None
    last = kept[-1]
    failed = sorted(j for j, ok in attempts.done.items() if not ok and j <= last)
    _assemble(out, parts, kept, cfg, failed, valid_fraction, command)
    parts.remove()
    return CollectSummary(str(out), len(kept), last + 1, attempts.new, time.perf_counter() - t0, attempts.steps,
                          attempts.padded, failed, assembled=True)


def _run_here(attempts: _Attempts, cfg: CollectConfig, out: Path, report: Callable[[], None]) -> None:
    """One attempt after another in this process, until the kept ones are done."""
    _init_worker(cfg, str(out))
    try:
        while attempts.kept() is None:
            j = attempts.start()
            if j is None:
                _raise_too_many_failures(attempts.done, attempts.episodes, attempts.max_attempts, cfg)
            attempts.finish(_run_attempt(j))
            report()
    finally:
        _close_worker()


def _run_in_workers(attempts: _Attempts, cfg: CollectConfig, out: Path, workers: int, report: Callable[[], None]) -> None:
    """Up to `workers` attempts at once in spawned processes; on Ctrl-C the finished ones stay saved as parts and the
    ones in progress are dropped."""
    pool = ProcessPoolExecutor(workers, mp_context=get_context("spawn"), initializer=_init_worker,
                               initargs=(cfg, str(out), os.getpid()))
    pending: set[Future] = set()
    try:
        while attempts.kept() is None:
            with children_ignore_interrupts():  # a submit may start a worker
                while len(pending) < workers and (j := attempts.start()) is not None:
                    pending.add(pool.submit(_run_attempt, j))
            if not pending:
                _raise_too_many_failures(attempts.done, attempts.episodes, attempts.max_attempts, cfg)
            finished, pending = wait(pending, return_when=FIRST_COMPLETED)
            for fut in finished:
                attempts.finish(fut.result())
            report()
    except KeyboardInterrupt:
        stop_worker_processes()
        raise
    finally:
        pool.shutdown(wait=True, cancel_futures=True)


def _raise_too_many_failures(done: dict[int, bool], episodes: int, max_attempts: int, cfg: CollectConfig) -> None:
    raise StampError(
        f"only {sum(done.values())} of {len(done)} attempts succeeded, short of {episodes} episodes within "
        f"--max-attempts {max_attempts}; the expert fails too often on {cfg.task} with --max-steps {cfg.max_steps}. "
        "Raise --max-attempts or --max-steps. Finished attempts are kept; rerun the same command to resume."
    )


def _assemble(
    out: Path,
    parts: PartsDir,
    kept: list[int],
    cfg: CollectConfig,
    failed: list[int],
    valid_fraction: float,
    command: str,
) -> None:
    """Write `out` from the kept attempts: those of the file there already, copied from it, and the new parts."""
    with ExitStack() as stack:
        old = stack.enter_context(open_dataset(out)) if out.exists() else None
        by_attempt = {int(demo_attrs(g)["attempt"]): g for g in (demo_group(old, k) for k in demo_keys(old))} if old else {}
        sources = [by_attempt[j] if j in by_attempt else parts.success_path(j) for j in kept]
        with ExitStack() as first_part:
            first = sources[0] if kept[0] in by_attempt else first_part.enter_context(open_demo_file(sources[0]))
            first_attrs = demo_attrs(first)
        write_dataset(
            out,
            sources,
            suite=cfg.suite,
            task=cfg.task,
            env_args=first_attrs["env_args"],
            config=cfg.to_dict(),
            extra={
                "camera": first_attrs["camera"],
                "crop_box": {"low": list(cfg.obs.crop_low), "high": list(cfg.obs.crop_high)},
                "num_points": cfg.obs.num_points,
                "attempts_failed": failed,
                "package_versions": package_versions(),
                **provenance(command),
            },
            valid_fraction=valid_fraction,
            split_seed=cfg.seed,
        )
