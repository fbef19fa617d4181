"""Convert demonstration files between other tools' formats and the stamp-ms HDF5 format.

  python datagen/convert.py --from dp3-zarr metaworld_assembly_expert.zarr --out data/assembly.h5 --suite metaworld --task assembly
  python datagen/convert.py --from maniskill demos/PickCube-v1/motionplanning/trajectory.h5 --out data/maniskill/pick.h5
  python datagen/convert.py --to maniskill data/maniskill/PickCube-v1.h5 --out exported/PickCube-v1
  python datagen/convert.py --to lerobot data/metaworld/assembly.h5 --out exported/assembly-lerobot

dp3-zarr: DP3 / FlowPolicy's zarr stores: data/point_cloud (T, N, 3 or 6: xyz[+rgb 0..255]),
data/state (T, D_s), data/action (T, D_a), optional data/full_state, meta/episode_ends (E,).
Converted demos have no simulator states (they cannot be replayed) and zero rewards.

--from maniskill: a trajectory as ManiSkill's RecordEpisode writes it, TRAJ.h5 (traj_K/actions, T+1
traj_K/env_states) with TRAJ.json beside it. Each episode is reset to its seed, set to each stored env
state and observed as our adapter does (observation options as datagen/collect.py's); actions and states
are the trajectory's, so the demos replay (datagen/inspect_dataset.py --replay K). On a GPU,
--device cuda --replay-envs 256 observes 256 episodes at a time in one ManiSkill env (physx_cuda).

--to maniskill: one of our ManiSkill datasets as OUT.h5 + OUT.json in that layout (env states: our states
plus final_state; each step's success, terminated and truncated from stepping ManiSkill from the stored
state), for `python -m mani_skill.trajectory.replay_trajectory --traj-path OUT.h5 --use-env-states`
and ManiSkill's dataset loaders.

--to lerobot: any of our datasets as a LeRobot v3.0 dataset folder OUT (meta/info.json, stats.json,
tasks.parquet, episodes/; data/ parquet files with action, observation.state, observation.point_cloud,
...; no videos), at the suite's control rate (metaworld 80, adroit 100, maniskill 20 fps; --fps to set
it). OUT must not exist. docs/interop.md shows how to read it.
"""

from __future__ import annotations

import argparse
from pathlib import Path
from typing import Iterator

import numpy as np

from datagen.obs_options import add_observation_arguments, add_replay_arguments, obs_config_from_args
from stamp_ms.cli import DefaultsHelpFormatter, fraction, input_path, output_path, positive_int, run_main
from stamp_ms.data.hdf5_format import Episode, say_if_none_held_out, write_dataset
from stamp_ms.errors import DatasetError, StampError
from stamp_ms.provenance import provenance

_REQUIRED = ("data/point_cloud", "data/state", "data/action", "meta/episode_ends")


def read_dp3_zarr(path: Path) -> tuple[dict[str, np.ndarray], np.ndarray]:
    import zarr

    if not path.exists():
        raise DatasetError(f"{path} does not exist")
    if not path.is_dir() and path.suffix != ".zip":  # zarr reads a folder, or a zipped one (its ZipStore)
        raise DatasetError(f"{path} is a file; a DP3 zarr store is a folder (NAME.zarr, holding data/ and meta/) or that "
                           "folder zipped as a .zip file")
    try:
        root = zarr.open(str(path), mode="r")
    except Exception as e:  # zarr raises several types for a non-store path
        raise DatasetError(f"{path} is not a readable zarr store ({e})") from e
    missing = [k for k in _REQUIRED if k not in root]
    if missing:
        raise DatasetError(f"{path} is not a DP3-style zarr store: missing {', '.join(missing)} (needs {', '.join(_REQUIRED)})")
    names = [f"data/{k}" for k in ("point_cloud", "state", "action", "full_state") if f"data/{k}" in root] + ["meta/episode_ends"]
    pickled = [n for n in names if root[n].dtype.kind not in "biuf"]  # object arrays decode through pickle: code could run
    if pickled:
        raise DatasetError(f"{path}: {', '.join(pickled)} hold {root[pickled[0]].dtype} values, not numbers; reading them "
                           "would unpickle Python objects (which can run code), so the store was refused unread")
    arrays = {n.split("/", 1)[1]: np.asarray(root[n]) for n in names[:-1]}
    ends = np.asarray(root["meta/episode_ends"]).astype(np.int64)
    T = len(arrays["action"])
    if len(ends) == 0 or np.any(np.diff(ends) <= 0) or ends[0] <= 0 or ends[-1] != T:
        raise DatasetError(f"{path}: meta/episode_ends {ends.tolist()[:8]}... must rise strictly and end at {T} (the number of steps)")
    for k, a in arrays.items():
        if len(a) != T:
            raise DatasetError(f"{path}: data/{k} has {len(a)} steps but data/action has {T}")
        if not np.all(np.isfinite(a)):
            raise DatasetError(f"{path}: data/{k} holds NaN/inf values; nothing was written")
    pc = arrays["point_cloud"]
    if pc.ndim != 3 or pc.shape[-1] not in (3, 6):
        raise DatasetError(f"{path}: data/point_cloud has shape {pc.shape}; expected (T, N, 3) or (T, N, 6)")
    return arrays, ends


def dp3_episodes(arrays: dict[str, np.ndarray], ends: np.ndarray, source: str) -> Iterator[Episode]:
    starts = np.concatenate([[0], ends[:-1]])
    for i, (s, e) in enumerate(zip(starts, ends)):
        pc = arrays["point_cloud"][s:e]
        obs = {"point_cloud": pc[..., :3].astype(np.float32), "agent_pos": arrays["state"][s:e].astype(np.float32)}
        if pc.shape[-1] == 6:
            obs["point_rgb"] = np.clip(np.rint(pc[..., 3:]), 0, 255).astype(np.uint8)
        if "full_state" in arrays:
            obs["full_state"] = arrays["full_state"][s:e].astype(np.float32)
        n = int(e - s)
        dones = np.zeros(n, dtype=np.uint8)
        dones[-1] = 1
        yield Episode(
            actions=arrays["action"][s:e].astype(np.float32),
            rewards=np.zeros(n, dtype=np.float32),
            dones=dones,
            obs=obs,
            attrs={"source": source, "source_episode": i, "expert": "unknown (converted)"},
        )


# ---- the command --------------------------------------------------------------


DP3, MANISKILL_IN, LEROBOT = "--from dp3-zarr", "--from maniskill", "--to lerobot"  # --to maniskill takes none of them
IMPORTS = (DP3, MANISKILL_IN)
OBSERVED = "how the stored states are observed"
# option (dest) -> the directions it applies to, and what it sets there. Given with another direction it is refused,
# not silently ignored; their parser defaults are None so that given can be told from not given (the real ones are
# set after the check, from the parser's `withheld_defaults`).
APPLIES: dict[str, tuple[tuple[str, ...], str]] = {
    "suite": ((DP3,), "the suite DP3's demos come from, which its zarr files do not record"),
    "task": (IMPORTS, "the task of an import; an export keeps the dataset's own"),
    "valid_fraction": (IMPORTS, "the split an import draws; an export keeps the dataset's own masks"),
    "fps": ((LEROBOT,), "the frame rate the LeRobot dataset records"),
    **{k: ((MANISKILL_IN,), OBSERVED) for k in ("replay_envs", "device", "obs_preset", "camera", "width", "height",
                                                "num_points", "crop_low", "crop_high", "rgb", "images", "remove_outliers")},
}


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="datagen/convert.py", description=__doc__.split("\n\n")[0],
                                formatter_class=DefaultsHelpFormatter, epilog=__doc__.split("\n\n", 1)[1])
    p.add_argument("input", type=input_path, help="input store or file")
    way = p.add_mutually_exclusive_group(required=True)
    way.add_argument("--from", dest="fmt", choices=["dp3-zarr", "maniskill"], help="import from this format")
    way.add_argument("--to", choices=["maniskill", "lerobot"], help="export one of our datasets to this format")
    p.add_argument("--out", type=output_path, required=True,
                   help="output .h5 (must not exist); --to maniskill: OUT.h5 and OUT.json are written (neither may exist); "
                        "--to lerobot: the dataset folder (must not exist)")
    p.add_argument("--suite", default="metaworld", help="--from dp3-zarr: suite the demos come from (for evaluation)")
    p.add_argument("--task", help="--from: task name (dp3-zarr: default from the input's file name; maniskill: default the "
                                  ".json's env_id)")
    p.add_argument("--fps", type=positive_int, help="--to lerobot: frames per second (default: the suite's control rate)")
    p.add_argument("--valid-fraction", type=fraction, default=0.1, help="--from: share of demos listed in mask/valid")
    add_replay_arguments(p.add_argument_group("replay of stored states (--from maniskill)"))
    add_observation_arguments(p.add_argument_group("observation (--from maniskill; defaults as datagen/collect.py --suite maniskill)"))
    withheld = {}
    for a in p._actions:
        if a.dest in APPLIES and a.default not in (None, False):
            withheld[a.dest] = a.default
            a.help = f"{a.help} (default {a.default})"
            a.default = None
    p.set_defaults(withheld_defaults=withheld)
    return p


def direction(args: argparse.Namespace) -> str:
    """The way chosen, as it is written on the command line ("--to lerobot")."""
    return f"--from {args.fmt}" if args.fmt else f"--to {args.to}"


def refuse_options_of_other_directions(parser: argparse.ArgumentParser, args: argparse.Namespace) -> None:
    """An option given with a direction it does not apply to is an error naming both (it would do nothing); then the
    withheld defaults are filled in."""
    way = direction(args)
    for dest, (ways, what) in APPLIES.items():
        if getattr(args, dest) not in (None, False) and way not in ways:
            parser.error(f"--{dest.replace('_', '-')} does not apply to {way}: it sets {what} ({' and '.join(ways)} only)")
    for dest, value in args.withheld_defaults.items():
        if getattr(args, dest) is None:
            setattr(args, dest, value)


def import_dp3_zarr(args: argparse.Namespace) -> int:
    arrays, ends = read_dp3_zarr(args.input)
    task = args.task or args.input.stem
    n_points = int(arrays["point_cloud"].shape[1])
    n = write_dataset(
        args.out,
        dp3_episodes(arrays, ends, str(args.input)),
        suite=args.suite,
        task=task,
        env_args={"env_name": task, "type": args.suite, "env_kwargs": {}},
        config={"source": {"format": args.fmt, "path": str(args.input.resolve())}, "suite": args.suite, "task": task,
                "obs": {"num_points": n_points, "rgb": arrays["point_cloud"].shape[-1] == 6}},
        extra={"num_points": n_points, **provenance()},
        valid_fraction=args.valid_fraction,
    )
    print(f"converted {n} episodes ({ends[-1]} steps, {n_points} points per cloud) from {args.input} into {args.out}")
    say_if_none_held_out(args.out, args.valid_fraction)
    return 0


def main() -> int:
    parser = build_parser()
    args = parser.parse_args()
    refuse_options_of_other_directions(parser, args)
    if args.fmt != "dp3-zarr" and args.input.is_dir():  # h5py's error for a folder is many lines of its internals
        raise StampError(f"{args.input} is a folder; {'--to ' + args.to if args.to else '--from maniskill'} reads a file "
                         f"({'a stamp-ms .h5 dataset' if args.to else 'a ManiSkill trajectory .h5 with its .json beside it'})")
    if args.fmt == "dp3-zarr" or args.to is None:
        if args.out.exists():
            raise StampError(f"{args.out} already exists; it was left untouched. Choose another --out or delete it first.")
        args.out.parent.mkdir(parents=True, exist_ok=True)
    if args.fmt == "dp3-zarr":
        return import_dp3_zarr(args)
    if args.to == "lerobot":
        from datagen.lerobot_export import export_lerobot  # pyarrow: only for this way

        export_lerobot(args.input, args.out, args.fps)
        return 0
    from datagen import maniskill_trajectory  # h5py + the adapter: only for ManiSkill files

    if args.to:
        maniskill_trajectory.export_maniskill(args.input, args.out)
    else:
        maniskill_trajectory.import_maniskill(args.input, args.out, args.task,
                                              lambda task: obs_config_from_args("maniskill", args, task), args.valid_fraction,
                                              args.replay_envs, args.device)
        say_if_none_held_out(args.out, args.valid_fraction)
    return 0


if __name__ == "__main__":
    run_main(main)
