"""ManiSkill's trajectory format (RecordEpisode's TRAJ.h5 + TRAJ.json), both ways.

Import: each episode is reset to its seed, set to each stored env state and observed as our adapter
observes (`envs/maniskill_state_replay.py`: E episodes at a time in one env on a GPU, one on the CPU), so
its actions and states are the trajectory's and the demos replay exactly; the robot is the one the
trajectory was recorded with. Export: our states plus `final_state` as ManiSkill's
T+1 env states, with each step's success / terminated / truncated from stepping ManiSkill from the
stored state, for `python -m mani_skill.trajectory.replay_trajectory --use-env-states`.
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any, Callable, Iterator

import h5py
import numpy as np

from datagen.collection import CollectConfig
from envs import ObsConfig, suite_class
from envs.state_replay import StoredDemo, make_state_replay, replay_class
from stamp_ms.atomic_files import atomic_path, write_json_atomic
from stamp_ms.data.hdf5_format import (
    Episode,
    data_attrs,
    demo_attrs,
    demo_group,
    demo_keys,
    has_states,
    open_dataset,
    read_array,
    write_dataset,
)
from stamp_ms.errors import DatasetError, StampError
from stamp_ms.provenance import package_versions, provenance

if TYPE_CHECKING:
    import gymnasium as gym  # imported where ManiSkill is used

    from envs.maniskill_state_replay import ManiSkillStateReplay

# env_kwargs that leave the task and its physics as ManiSkill's defaults (what the adapter builds):
# observations, rendering, rewards and the settings the adapter takes itself. Others are refused on import.
_UNCHANGED_TASK_KWARGS = {"num_envs", "obs_mode", "reward_mode", "control_mode", "render_mode", "shader_dir", "enable_shadow",
                          "sensor_configs", "human_render_camera_configs", "viewer_camera_configs", "robot_uids",
                          "sim_backend", "render_backend"}


def read_maniskill_json(path: Path) -> dict[str, Any]:
    """The metadata ManiSkill writes beside a trajectory file (env id and kwargs, each episode's seed)."""
    if not path.exists():
        raise DatasetError(f"{path} does not exist")
    meta_path = path.with_suffix(".json")
    if not meta_path.exists():
        raise DatasetError(f"{meta_path} is missing: ManiSkill writes a trajectory as {path.name} plus {meta_path.name} "
                           "(env id, env kwargs, episode seeds); put the .json that came with it beside it")
    try:
        meta = json.loads(meta_path.read_bytes())
    except ValueError as e:  # also bytes that are not UTF-8
        raise DatasetError(f"{meta_path} is not valid JSON ({e}); restore it from the trajectory's source") from e
    except OSError as e:
        raise DatasetError(f"{meta_path} cannot be read ({e.strerror or e})") from e
    restore = "; it does not describe a ManiSkill trajectory file (restore the .json that came with it)"
    if not isinstance(meta, dict):
        raise DatasetError(f"{meta_path} holds {_json_kind(meta)}, not the object ManiSkill writes (env_info, episodes){restore}")
    if not meta.get("episodes"):
        raise DatasetError(f"{meta_path} lists no episodes{restore}")
    episodes = meta["episodes"]
    if not isinstance(episodes, list) or not all(isinstance(e, dict) and _is_int(e.get("episode_id")) for e in episodes):
        raise DatasetError(f"{meta_path}: episodes is not an array of objects each with a whole-number episode_id{restore}")
    env_info = meta.get("env_info") or {}
    for name, value in (("env_info", env_info), ("env_info.env_kwargs", isinstance(env_info, dict) and env_info.get("env_kwargs"))):
        if not isinstance(value or {}, dict):
            raise DatasetError(f"{meta_path}: {name} is {_json_kind(value)}, not an object{restore}")
    return meta


def _is_int(v: Any) -> bool:
    return isinstance(v, int) and not isinstance(v, bool)  # JSON's true is no episode id


def _json_kind(v: Any) -> str:
    """What a JSON value is, as JSON names it."""
    if isinstance(v, bool) or v is None:
        return json.dumps(v)
    return {dict: "an object", list: "an array", str: "a string"}.get(type(v), "a number")


def _trajectory(f: h5py.File, episode: dict[str, Any]) -> h5py.Group:
    name = f"traj_{episode['episode_id']}"
    if name not in f:
        raise DatasetError(f"{f.filename} has no {name}, which its .json lists; the .h5 and the .json do not belong together")
    if "env_states" not in f[name]:
        raise DatasetError(
            f"{f.filename} {name} has no env_states, and an import sets each stored state to render its cloud. Record with "
            "ManiSkill's RecordEpisode (it stores env states unless record_env_state=False), or let ManiSkill replay this "
            f"file's actions and record them: `python -m mani_skill.trajectory.replay_trajectory --traj-path {f.filename} "
            "--save-traj`, then convert the file it writes (replays of files with states take --use-env-states)")
    return f[name]


def _episode_seed(episode: dict[str, Any]) -> int:
    reset_kwargs = episode.get("reset_kwargs")
    seed = (reset_kwargs if isinstance(reset_kwargs, dict) else {}).get("seed", episode.get("episode_seed"))
    if isinstance(seed, list) and len(seed) == 1:
        seed = seed[0]
    if not isinstance(seed, int):
        raise DatasetError(f"episode {episode.get('episode_id')} has no single seed in reset_kwargs or episode_seed "
                           f"(got {seed!r}); without it the task's variation cannot be rebuilt")
    return seed


def _flat_states(traj: h5py.Group, layout: list[tuple[str, int]], task: str) -> np.ndarray:
    """The trajectory's env_states dict as flat `get_state()` vectors (T+1, D), block by block in the adapter's order."""
    blocks: dict[str, h5py.Dataset] = {}

    def collect(name: str, obj: h5py.HLObject) -> None:  # visititems stops at the first callback that returns a value
        if isinstance(obj, h5py.Dataset):
            blocks[name] = obj

    traj["env_states"].visititems(collect)
    theirs, ours = {n: int(b.shape[-1]) for n, b in blocks.items()}, dict(layout)
    if theirs != ours:
        raise DatasetError(
            f"{traj.file.filename} {traj.name}: env_states hold {theirs} (name: width) but {task} as built here holds {ours}; "
            "the trajectory comes from another robot, task version or ManiSkill version. Convert it with the ManiSkill "
            "version that recorded it, or record the task again")
    return np.concatenate([blocks[name][()] for name, _ in layout], axis=1).astype(np.float64)


@dataclass(frozen=True)
class _StoredTrajectory:
    source: h5py.Group
    episode_id: int
    seed: int
    actions: np.ndarray  # (T, A)
    states: np.ndarray  # (T + 1, D): ManiSkill's, the last after the last action


def _read_trajectory(traj: h5py.Group, episode: dict[str, Any], layout: list[tuple[str, int]], task: str) -> _StoredTrajectory:
    actions = traj["actions"][()].astype(np.float32)
    states = _flat_states(traj, layout, task)
    if len(actions) == 0 or len(states) != len(actions) + 1:
        raise DatasetError(f"{traj.file.filename} {traj.name} has {len(actions)} actions and {len(states)} env states; "
                           "ManiSkill stores one state more than actions (the last is the state after the last action)")
    return _StoredTrajectory(traj, int(episode["episode_id"]), _episode_seed(episode), actions, states)


def maniskill_episodes(replay: ManiSkillStateReplay, trajs: list[tuple[h5py.Group, dict[str, Any]]], expert: str) -> Iterator[Episode]:
    """Each trajectory's stored actions and states, with our observation of every state; every trajectory is read and
    checked before the first is rendered."""
    stored = [_read_trajectory(traj, episode, replay.state_layout, replay.spec.task) for traj, episode in trajs]
    demos = [StoredDemo({"episode_seed": s.seed, "reset_kwargs": {"seed": s.seed}}, s.states[:-1]) for s in stored]
    camera, env_args = replay.camera_pose().to_dict(), replay.env_args()
    for s, demo, obs in zip(stored, demos, replay.observe(demos)):
        T, traj = len(s.actions), s.source
        padded = obs.pop("num_padded")
        success = traj["success"][()].astype(bool) if "success" in traj else np.zeros(T, dtype=bool)
        dones = np.zeros(T, dtype=np.uint8)
        dones[-1] = 1
        yield Episode(
            actions=s.actions,
            rewards=traj["rewards"][()] if "rewards" in traj else np.zeros(T, dtype=np.float32),
            dones=dones,
            obs=obs,
            states=s.states[:-1],
            final_state=s.states[-1],
            attrs={
                "seed": s.seed,
                "episode_record": demo.record,
                "success": bool(success.any()),
                "success_step": int(np.argmax(success)) if success.any() else -1,
                "final_success": bool(success[-1]),
                "expert": expert,
                "camera": camera,
                "env_args": env_args,
                "padded_frames": int(np.count_nonzero(padded)),
                "max_padded_points": int(padded.max()),
                "source": str(traj.file.filename),
                "source_episode": s.episode_id,
            },
        )


def import_maniskill(src: Path, out: Path, task: str | None, obs_for_task: Callable[[str], ObsConfig],
                     valid_fraction: float = 0.1, replay_envs: int = 1, device: str = "cpu") -> int:
    """Our dataset at `out` from the trajectory `src` (+ its .json); `obs_for_task` makes the observation config.
    The stored states are observed `replay_envs` scenes at a time on `device` (several need a CUDA device)."""
    meta = read_maniskill_json(src)
    env_info = meta.get("env_info") or {}
    if not (task or env_info.get("env_id")):
        raise DatasetError(f"{src.with_suffix('.json')} names no env_id; pass the ManiSkill task with --task")
    env_kwargs = env_info.get("env_kwargs") or {}
    changed = sorted(set(env_kwargs) - _UNCHANGED_TASK_KWARGS)
    if changed:
        raise DatasetError(f"{src} was recorded with env_kwargs {changed}, which change the task or its physics; the "
                           "maniskill adapter builds tasks with ManiSkill's defaults, so its replays would differ. "
                           "Record the demos without them")
    modes = sorted({str(ep.get("control_mode", env_kwargs.get("control_mode"))) for ep in meta["episodes"]})
    if len(modes) != 1 or modes[0] == "None":
        raise DatasetError(f"{src}'s episodes have control modes {modes}; a dataset holds one. Convert the episodes "
                           "of each mode into their own file (mani_skill.trajectory.replay_trajectory -c MODE converts modes)")
    try:
        f = h5py.File(src, "r")
    except OSError as e:
        raise DatasetError(f"{src} is not a readable HDF5 file ({e}); it may be truncated. Restore it from its source") from e
    with f:
        trajs = [(_trajectory(f, ep), ep) for ep in meta["episodes"]]
        longest = max(len(traj["actions"]) for traj, _ in trajs)
        cls = suite_class("maniskill")  # loads ManiSkill: after the checks above, which need only the files
        replay_class("maniskill").check(replay_envs, device)
        task = cls.canonical_task(task or env_info["env_id"])
        options = {"control_mode": modes[0], "sim_backend": env_kwargs.get("sim_backend", "physx_cpu"),
                   "robot_uids": env_kwargs.get("robot_uids") or cls.task_robot(task)}
        cfg = CollectConfig(suite="maniskill", task=task, obs=obs_for_task(task),
                            max_steps=max(cls.default_max_steps(task), longest), env_options=cls.check_env_options(options))
        expert = f"maniskill-trajectory ({meta.get('source_type', 'unknown source')})"
        with make_state_replay(cfg, replay_envs, device) as replay:
            n = write_dataset(
                out,
                maniskill_episodes(replay, trajs, expert),
                suite=cfg.suite,
                task=task,
                env_args=replay.env_args(),
                config={**cfg.to_dict(), "source": {"format": "maniskill", "path": str(src.resolve()),
                                                    "replayed_with": replay.description}},
                extra={"camera": replay.camera_pose().to_dict(),
                       "crop_box": {"low": list(cfg.obs.crop_low), "high": list(cfg.obs.crop_high)},
                       "num_points": cfg.obs.num_points, "package_versions": package_versions(), **provenance()},
                valid_fraction=valid_fraction,
            )
            description = replay.description
        unsolved = sum(not traj["success"][()].any() for traj, _ in trajs if "success" in traj)
    print(f"converted {n} episodes of {task} ({unsolved} without success) from {src} into {out} (observed on {description})")
    return n


def _step_flags(sim: gym.Env, seed: int, states: np.ndarray, actions: np.ndarray) -> dict[str, np.ndarray]:
    """Each step's terminated, truncated, success (and fail, where the task has one), from stepping ManiSkill from the
    stored state as its replay with --use-env-states does: our datasets keep only the first success."""
    import torch

    sim.reset(seed=seed)
    flags: dict[str, list[bool]] = {}
    for state, action in zip(states, actions):
        sim.unwrapped.set_state(torch.as_tensor(state[None]))
        _, _, terminated, truncated, info = sim.step(action)
        for k, v in {"terminated": terminated, "truncated": truncated, "success": info.get("success"), "fail": info.get("fail")}.items():
            if v is not None:
                flags.setdefault(k, []).append(bool(v))
    return {k: np.array(v) for k, v in flags.items()}


def _write_trajectory(group: h5py.Group, episode_id: int, demo: h5py.Group, layout: list[tuple[str, int]], sim: gym.Env) -> dict[str, Any]:
    """One demo as RecordEpisode's traj_K with obs_mode "none" (a replay with -o MODE renders observations); returns
    its entry of the .json's episodes."""
    record = demo_attrs(demo)["episode_record"]
    states = np.vstack([read_array(demo, "states"), read_array(demo, "final_state")[None]]).astype(np.float32)  # T+1, as ManiSkill's
    actions = read_array(demo, "actions")
    flags = _step_flags(sim, record["episode_seed"], states, actions)
    group.create_group("obs")
    group.create_dataset("actions", data=actions, dtype=np.float32)
    for k, v in flags.items():
        group.create_dataset(k, data=v, dtype=bool)
    group.create_dataset("rewards", data=read_array(demo, "rewards"), dtype=np.float32)
    env_states = group.create_group("env_states", track_order=True)
    for kind in dict.fromkeys(name.split("/", 1)[0] for name, _ in layout):
        env_states.create_group(kind, track_order=True)
    start = 0
    for name, width in layout:
        env_states.create_dataset(name, data=states[:, start:start + width])
        start += width
    return {"episode_id": episode_id, "episode_seed": record["episode_seed"], "reset_kwargs": record["reset_kwargs"],
            "control_mode": sim.unwrapped.control_mode, "elapsed_steps": len(actions),
            **{k: bool(flags[k][-1]) for k in ("success", "fail") if k in flags}}


def _exportable(f: h5py.File, src: Path) -> tuple[dict[str, Any], list[h5py.Group]]:
    """The file's attributes and demos, refused unless it is a ManiSkill dataset whose demos all have states."""
    attrs = data_attrs(f)
    if attrs["suite"] != "maniskill":
        raise DatasetError(f"{src} is a {attrs['suite']} dataset; only ManiSkill datasets (datagen/collect.py --suite "
                           "maniskill, or convert.py --from maniskill) convert to ManiSkill's trajectory format")
    demos = [demo_group(f, k) for k in demo_keys(f)]
    unfit = [g.name for g in demos if not has_states(g, with_final=True)]
    if not demos or unfit or "state_layout" not in attrs["env_args"]:
        raise DatasetError(f"{src} has no demos with simulator states ({', '.join(unfit) or 'no state_layout'}), which "
                           "ManiSkill trajectories hold. Collect the demos with datagen/collect.py --suite maniskill")
    return attrs, demos


def _state_only_env(task: str, env_kwargs: dict[str, Any]) -> gym.Env:
    """ManiSkill's own env of a dataset; with obs_mode "none" it renders nothing, so stepping it is cheap."""
    import gymnasium as gym

    suite_class("maniskill")  # imports the adapter, which registers ManiSkill's task ids
    return gym.make(task, **env_kwargs)


def export_maniskill(src: Path, out: Path) -> int:
    stem = out.with_suffix("") if out.suffix == ".h5" else out
    h5_path, json_path = stem.with_name(stem.name + ".h5"), stem.with_name(stem.name + ".json")
    existing = [str(p) for p in (h5_path, json_path) if p.exists()]
    if existing:
        raise StampError(f"--out {stem} would overwrite {' and '.join(existing)}; left untouched. Choose another --out "
                         "or delete them first.")
    with open_dataset(src) as f:
        attrs, demos = _exportable(f, src)
        task, env_args = attrs["task"], attrs["env_args"]
        env_kwargs = {**env_args["env_kwargs"], "obs_mode": "none"}  # the file holds no observations, as ManiSkill's demos
        stem.parent.mkdir(parents=True, exist_ok=True)
        sim = _state_only_env(task, env_kwargs)
        try:
            with atomic_path(h5_path) as tmp, h5py.File(tmp, "w") as h5:
                episodes = [_write_trajectory(h5.create_group(f"traj_{k}", track_order=True), k, demo, env_args["state_layout"], sim)
                            for k, demo in enumerate(demos)]
            from mani_skill.utils import gym_utils  # importable now: the env above loaded ManiSkill

            max_steps = gym_utils.find_max_episode_steps_value(sim)
        finally:
            sim.close()
        expert = demo_attrs(demos[0]).get("expert", "unknown")
    write_json_atomic(json_path, {
        "env_info": {"env_id": task, "env_kwargs": env_kwargs, "max_episode_steps": max_steps},
        "commit_info": None,
        "episodes": episodes,
        "source_type": "stamp-ms",
        "source_desc": f"datagen/convert.py --to maniskill from {src.resolve()} (expert: {expert})",
    })
    solved = sum(ep.get("success", False) for ep in episodes)
    print(f"wrote {len(episodes)} episodes of {task} ({solved} successful at their last step) to {h5_path} and {json_path}")
    return len(episodes)
