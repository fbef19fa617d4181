"""New point clouds for a stored dataset: restore each stored simulator state and render it, without an expert or physics.

  python datagen/recloud.py data/metaworld/assembly.h5 --out data/metaworld/assembly_n512.h5 --num-points 512
  python datagen/recloud.py IN.h5 --out OUT.h5 --camera corner3 --width 128 --height 128 --rgb

Observation options not given keep the input file's own values (--obs-preset starts from a suite preset
instead). Everything but obs/point_cloud (and obs/point_rgb, obs/images/*) is copied; agent_pos and full_state are
recomputed from each restored state and must equal the stored ones (ManiSkill's: within 1e-5, as its
restore places links by kinematics), else the file is refused. MetaWorld and ManiSkill files recloud;
Adroit's cannot (its step observes what its stored states do not hold). Writing is
resumable (finished demos are kept in OUT.recloud-parts/) and atomic; IN is only read. Format:
docs/dataset-format.md, "New clouds from stored states".
"""

from __future__ import annotations

import argparse
import dataclasses
import hashlib
import shlex
import sys
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Callable

import numpy as np
from tqdm import tqdm

from datagen.collect import check_output_path
from datagen.collection import CollectConfig
from datagen.obs_options import add_observation_arguments, add_replay_arguments, obs_config_from_args
from envs import ObsConfig, suite_class
from envs.env_spec import obs_to_dict
from envs.state_replay import StoredDemo, make_state_replay, replay_class
from stamp_ms.cli import DefaultsHelpFormatter, input_file, output_file, run_main
from stamp_ms.config_diff import config_differences
from stamp_ms.data.hdf5_format import (
    data_attrs,
    demo_attrs,
    demo_group,
    demo_keys,
    has_states,
    num_samples,
    obs_keys,
    open_dataset,
    open_demo_file,
    read_array,
    read_masks,
    write_dataset,
    write_demo_copy,
)
from stamp_ms.data.parts_folder import PartsFolder
from stamp_ms.devices import device_kind
from stamp_ms.errors import DatasetError, StampError
from stamp_ms.output_lock import exclusive_output
from stamp_ms.provenance import package_versions, provenance

NEW_OBS_KEYS = ("point_cloud", "point_rgb")  # what a recloud writes anew, with images/<camera>; every other array is copied


def rendered(key: str) -> bool:
    """Whether obs/`key` is rendered from the state (a cloud, its colours, a camera image), so a recloud makes it anew."""
    return key in NEW_OBS_KEYS or key.startswith("images/")
CHECKED_OBS_KEYS = ("agent_pos", "full_state")  # recomputed from the restored state and compared with the stored


# ---- the source -------------------------------------------------------------


def sha256_of(path: Path) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as fh:
        for block in iter(lambda: fh.read(1 << 20), b""):
            h.update(block)
    return h.hexdigest()


@dataclass
class Source:
    path: Path
    sha256: str
    cfg: CollectConfig
    attrs: dict[str, Any]  # the data group's attributes, decoded
    demos: list[str]
    steps: int
    atol: float = 0.0  # how far a restored state's agent_pos and full_state may lie from the stored (the suite's)


def read_source(path: Path) -> Source:
    """The input file, refused with what to do when it cannot be reclouded."""
    with open_dataset(path) as f:
        attrs = data_attrs(f)
        demos = demo_keys(f)
        if not demos:
            raise DatasetError(f"{path} holds no demos; there is nothing to recloud")
        stateless = [k for k in demos if not has_states(demo_group(f, k))]
        if stateless:
            origin = attrs.get("config", {}).get("source") if isinstance(attrs.get("config"), dict) else None
            made = f" (it was converted from {origin})" if origin else ""
            raise DatasetError(
                f"{path} cannot be reclouded: it stores no simulator states{made} ({stateless[0]} has no states or "
                "episode_record). Only files made by datagen/collect.py (or convert.py --from maniskill) store them; "
                "collect the task again with the new observation options instead."
            )
        steps = sum(num_samples(demo_group(f, k)) for k in demos)
    try:
        cfg = CollectConfig.from_dict(attrs["config"])
    except (KeyError, TypeError, ValueError) as e:
        raise DatasetError(f"{path} has no readable collection config ({type(e).__name__}: {e}); it cannot be "
                           "reclouded. Re-collect it with datagen/collect.py.") from e
    adapter = suite_class(cfg.suite)  # an unknown suite says so here, too
    reason = adapter.cannot_reobserve
    if reason:
        raise StampError(f"{path} cannot be reclouded: in {cfg.suite}, {reason}, so restored states would not give the "
                         "observations the demos were recorded with. Collect the dataset again with the new "
                         "observation options (datagen/collect.py).")
    check_copied_values(path, demos)
    return Source(path, sha256_of(path), cfg, attrs, demos, steps, adapter.reobserve_atol)


def check_copied_values(path: Path, demos: list[str]) -> None:
    """Refuses NaN/inf in what a recloud copies unchanged (actions, rewards, states, the observations not rendered
    anew), naming the input, the demo and what to do, as inspect_dataset.py and training would refuse the output."""
    with open_dataset(path) as f:
        for name in demos:
            g = demo_group(f, name)
            for key in ("actions", "rewards", "states", *(f"obs/{k}" for k in obs_keys(g) if not rendered(k))):
                if key not in g or g[key].dtype.kind in "fc":  # integers (images, masks) hold no NaN: not read twice
                    read_array(g, key, finite=True)


def recloud_settings(src: Source, obs: ObsConfig, device: str = "cpu") -> dict[str, Any]:
    """What decides the output: the source's bytes, the new observation config and whether the GPU renders (its clouds
    equal the CPU's only up to float32 ties, so one output is not made of both); checked on resume."""
    return {"recloud_of": src.sha256, "obs": obs_to_dict(obs), "device": device_kind(device)}  # which GPU does not matter


def migrated_settings(settings: dict[str, Any]) -> dict[str, Any]:
    """Stored recloud settings as today's code writes them (an observation field added since takes its default), so
    an older output or parts folder is compared field by field."""
    try:
        return {"device": "cpu", **settings, "obs": obs_to_dict(ObsConfig(**settings["obs"]))}  # earlier ones rendered on the CPU
    except (KeyError, TypeError, ValueError):
        return settings


# ---- the parts directory ----------------------------------------------------


class RecloudParts:
    """`OUT.recloud-parts/`: settings.json and demo_XXXXXX.h5, one per finished demo of the input."""

    def __init__(self, out: Path) -> None:
        self.folder = PartsFolder(out.with_name(out.name + ".recloud-parts"), "recloud")
        self.root = self.folder.root

    def exists(self) -> bool:
        return self.folder.exists()

    def open(self, settings: dict[str, Any]) -> None:
        self.folder.open(settings, migrate=migrated_settings)

    def demo_path(self, index: int) -> Path:
        return self.folder.path(f"demo_{index:06d}.h5")

    def done(self) -> set[int]:
        """The indices of the input's demos that are finished."""
        return {int(p.stem.split("_")[1]) for p in self.folder.parts("demo_*.h5")}

    def remove(self) -> None:
        self.folder.remove()


# ---- one demo ---------------------------------------------------------------


def _mismatch(path: Path, demo: str, key: str, t: int, new: np.ndarray, old: np.ndarray) -> DatasetError:
    diff = float(np.abs(np.asarray(new, np.float64) - np.asarray(old, np.float64)).max()) if new.shape == old.shape else float("nan")
    return DatasetError(
        f"{path}: restoring {demo}/states[{t}] does not give the stored obs/{key} (max difference {diff:.3g}), so the "
        "stored states do not describe these observations here (other simulator or package versions than the "
        "file's package_versions?). Nothing was written for this demo; recloud with the packages that made the "
        "file, or re-collect it."
    )


def stored_demo(src: Source, index: int) -> StoredDemo:
    """Demo `index` of the source as the replay takes it: its episode record and states."""
    with open_dataset(src.path) as f:
        g = demo_group(f, src.demos[index])
        return StoredDemo(demo_attrs(g)["episode_record"], read_array(g, "states"))


def write_reclouded_demo(src: Source, index: int, obs: dict[str, np.ndarray], camera: dict[str, Any],
                         parts: RecloudParts) -> tuple[int, int]:
    """Demo `index` of the source with its new observations `obs` (T, ...) into its part file, once the state part of
    them equals the stored; returns (steps, padded frames)."""
    name = src.demos[index]
    with open_dataset(src.path) as f:
        g = demo_group(f, name)
        for key in CHECKED_OBS_KEYS:
            if key in obs_keys(g):
                _check_restored(src, name, key, obs[key], read_array(g, f"obs/{key}"))
        p = np.asarray(obs["num_padded"])
        write_demo_copy(parts.demo_path(index), g, {k: v for k, v in obs.items() if rendered(k)},
                        {"camera": camera, "padded_frames": int((p > 0).sum()), "max_padded_points": int(p.max())},
                        drop=[k for k in obs_keys(g) if rendered(k)])  # stored rgb or images not asked for: dropped
    return len(p), int((p > 0).sum())


def _check_restored(src: Source, demo: str, key: str, new: np.ndarray, old: np.ndarray) -> None:
    """Refuses the demo at the first step whose restored obs/`key` is not the stored one (within the suite's atol)."""
    for t, (a, b) in enumerate(zip(new, old)):
        if a.shape != b.shape or not (np.array_equal(a, b) or (src.atol and np.allclose(a, b, rtol=0, atol=src.atol))):
            raise _mismatch(src.path, demo, key, t, a, b)
    if len(new) != len(old):
        raise _mismatch(src.path, demo, key, min(len(new), len(old)), new, old)


# ---- the whole run ----------------------------------------------------------


@dataclass
class RecloudSummary:
    out: str
    demos: int
    new_demos: int
    steps: int
    seconds: float
    padded_frames: int
    assembled: bool


def existing_output(out: Path, settings: dict[str, Any], src: Source) -> bool:
    """True if `out` already is this recloud; refuses any other file there."""
    if not out.exists():
        return False
    with open_dataset(out) as f:
        a = data_attrs(f)
    made = a.get("recloud", {}) if isinstance(a.get("recloud"), dict) else {}
    if not made:
        raise DatasetError(f"{out} already exists and is not a recloud of {src.path}; it was left untouched. "
                           "Choose another --out, or delete the file.")
    old = migrated_settings({"recloud_of": made.get("source_sha256"), "obs": a.get("config", {}).get("obs"),
                             **({"device": made["device"]} if "device" in made else {})})
    diffs = config_differences(old, settings)
    if diffs:
        raise DatasetError(
            f"{out} already exists and was made with other settings:\n  " + "\n  ".join(diffs)
            + "\nIt was left untouched (recloud_of is the sha256 of the file it was made from). Choose another "
            "--out, or delete the file to recloud into it."
        )
    return True


def recloud(src: Source, obs: ObsConfig, out: Path, *, command: str = "", replay_envs: int = 1, device: str = "cpu",
            progress: Callable[[int, int], None] | None = None) -> RecloudSummary:
    """Write `out`: the source with new clouds, its states observed `replay_envs` demos at a time on `device` (several
    only where the suite has a batched replay: ManiSkill on a GPU). Resumes the demos a killed run finished; one
    writer per output."""
    if out.resolve() == src.path.resolve():
        raise StampError(f"--out {out} is the input file; the input is never modified. Choose another --out.")
    replay_class(src.cfg.suite).check(replay_envs, device)  # before the parts folder exists
    with exclusive_output(out, "a recloud"), RecloudParts(out).folder.failures_explained(out, "demos"):
        return _recloud(src, obs, out, command, replay_envs, device, progress)


def _recloud(src: Source, obs: ObsConfig, out: Path, command: str, replay_envs: int, device: str,
             progress: Callable[[int, int], None] | None) -> RecloudSummary:
    settings = recloud_settings(src, obs, device)
    parts = RecloudParts(out)
    if existing_output(out, settings, src) and not parts.exists():
        return RecloudSummary(str(out), len(src.demos), 0, 0, 0.0, 0, assembled=False)
    parts.open(settings)
    done = parts.done()
    todo = [i for i in range(len(src.demos)) if i not in done]
    t0 = time.perf_counter()
    steps = padded = 0
    if progress:
        progress(len(done), len(src.demos))
    if todo:
        with make_state_replay(dataclasses.replace(src.cfg, obs=obs), replay_envs, device) as replay:
            for i, new in zip(todo, replay.observe([stored_demo(src, i) for i in todo])):
                n, p = write_reclouded_demo(src, i, new, replay.camera_pose().to_dict(), parts)
                steps += n
                padded += p
                done.add(i)
                if progress:
                    progress(len(done), len(src.demos))
    seconds = time.perf_counter() - t0
    _assemble(src, obs, out, parts, command, settings["device"])
    parts.remove()
    return RecloudSummary(str(out), len(src.demos), len(todo), steps, seconds, padded, assembled=True)


def _assemble(src: Source, obs: ObsConfig, out: Path, parts: RecloudParts, command: str, device: str) -> None:
    """Write `out` from the parts: the source's demos with their new clouds, its own split, its settings with the new
    observation options, and where it came from."""
    with open_dataset(src.path) as f:
        masks = read_masks(f)
    cfg = {**src.attrs["config"], **dataclasses.replace(src.cfg, obs=obs).to_dict()}  # keys the source added (a converted file's source) stay
    a = src.attrs
    made = {
        "source": str(src.path.resolve()),
        "source_sha256": src.sha256,
        "source_command": a.get("command", ""),
        "source_created": a.get("created", ""),
        "source_obs": a["config"].get("obs"),
        "source_package_versions": a.get("package_versions", {}),
        "device": device,
    }
    carried = {k: v for k, v in a.items() if k not in {"total", "env_args", "stamp_ms_format", "suite", "task", "config",
                                                        "camera", "crop_box", "num_points", "package_versions",
                                                        "command", "created", "recloud"}}
    paths = [parts.demo_path(i) for i in range(len(src.demos))]
    with open_demo_file(paths[0]) as first:
        camera = demo_attrs(first)["camera"]
    write_dataset(  # OUT appears only complete, with the source's own split
        out,
        paths,
        suite=a["suite"],
        task=a["task"],
        env_args=a["env_args"],
        config=cfg,
        extra={
            **carried,  # attempts_failed and whatever else the source recorded
            "camera": camera,
            "crop_box": {"low": list(obs.crop_low), "high": list(obs.crop_high)},
            "num_points": obs.num_points,
            "package_versions": package_versions(),
            "recloud": made,
            **provenance(command),
        },
        masks=masks or None,  # a source without a split gets a fresh one
    )


# ---- command line -----------------------------------------------------------


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="datagen/recloud.py", description=__doc__.split("\n\n")[0],
                                formatter_class=DefaultsHelpFormatter)
    p.add_argument("input", type=input_file, metavar="IN.h5", help="a dataset made by datagen/collect.py (read only)")
    p.add_argument("--out", type=output_file, required=True, help="the new .h5 file")
    add_observation_arguments(p.add_argument_group("observation (defaults: the input file's own)"))
    add_replay_arguments(p.add_argument_group("replay of stored states"))
    return p


def main() -> int:
    args = build_parser().parse_args()
    src = read_source(args.input)
    obs = obs_config_from_args(src.cfg.suite, args, src.cfg.task, base=src.cfg.obs)
    check_output_path(args.out)
    bars: list[tqdm] = []

    def progress(done: int, total: int) -> None:
        if not bars:
            bars.append(tqdm(total=total, desc=f"recloud {src.cfg.task}", unit="demo", dynamic_ncols=True))
        bars[0].n = done
        bars[0].refresh()

    try:
        s = recloud(src, obs, args.out, command=shlex.join([sys.executable, *sys.argv]), replay_envs=args.replay_envs,
                    device=args.device, progress=progress)
    except KeyboardInterrupt:
        print(f"\ninterrupted: finished demos are kept in {RecloudParts(args.out).root}; run the same command again "
              "to resume.", file=sys.stderr)
        return 130
    finally:
        for bar in bars:
            bar.close()
    if not s.assembled:
        print(f"{s.out} already is this recloud of {args.input} ({s.demos} demos); nothing to do.")
        return 0
    rate = s.steps / s.seconds if s.seconds else 0.0
    print(f"reclouded {s.new_demos} of {s.demos} demos ({s.steps} steps in {s.seconds:.1f} s, {rate:.0f} steps/s) of "
          f"{src.cfg.suite}/{src.cfg.task} with {obs.camera} {obs.width}x{obs.height}, N = {obs.num_points}; "
          f"frames with padded clouds: {s.padded_frames}; wrote {s.out} ({Path(s.out).stat().st_size / 1e6:.1f} MB)")
    return 0


if __name__ == "__main__":
    run_main(main)
