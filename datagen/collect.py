"""Collect expert demonstrations with point clouds into one HDF5 file.

  python datagen/collect.py --suite metaworld --task assembly --episodes 10 --out data/metaworld/assembly.h5
  python datagen/collect.py --suite maniskill --task PickCube-v1 --episodes 100 --workers 2 --out data/maniskill/PickCube-v1.h5
  python datagen/collect.py --suite adroit --task door --episodes 10 --out data/adroit/door.h5

Resumable: a killed run leaves complete files only; the same command again
adds just the missing episodes. An existing file made with other settings is
refused, never overwritten. Format: docs/dataset-format.md.
"""

from __future__ import annotations

import argparse
import os
import shlex
import sys
from pathlib import Path

from tqdm import tqdm

from datagen.collection import CollectConfig, PartsDir, collect
from datagen.obs_options import add_observation_arguments, obs_config_from_args
from envs import SUITES, suite_class
from stamp_ms.cli import DefaultsHelpFormatter, fraction, non_negative_float, output_file, positive_int, run_main, seed
from stamp_ms.data.hdf5_format import demo_keys, open_dataset, read_masks, say_if_none_held_out, split_masks
from stamp_ms.errors import StampError


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="datagen/collect.py",
        description=__doc__.split("\n\n")[0],
        formatter_class=DefaultsHelpFormatter,
        epilog="MetaWorld and Adroit episodes run for exactly --max-steps steps; ManiSkill's motion planners end an episode where "
        "their plan ends (at most --max-steps). Only episodes whose success flag became true are kept. "
        "Suite defaults for camera and crop box: docs/dataset-format.md, docs/maniskill.md and docs/adroit.md.",
    )
    p.add_argument("--suite", choices=SUITES, default="metaworld", help="simulator suite")
    p.add_argument("--task", help="task name, e.g. assembly or assembly-v3 (see --list-tasks)")
    p.add_argument("--episodes", type=positive_int, help="successful episodes to keep")
    p.add_argument("--out", type=output_file, help="output .h5 file (parent folders are created)")
    p.add_argument("--workers", type=positive_int, default=1, help="parallel simulator processes")
    p.add_argument("--max-steps", type=positive_int, default=None,
                   help="steps per episode (metaworld: 200, adroit: 300, relocate 200, DP3's conventions); "
                   "for maniskill the longest plan kept (400)")
    p.add_argument("--seed", type=seed, default=0, help="base seed; episode j uses a variation derived from (seed, j)")
    p.add_argument("--max-attempts", type=positive_int, default=None, help="give up after this many attempts (default 3*episodes+10)")
    p.add_argument("--valid-fraction", type=fraction, default=0.1, help="share of demos listed in mask/valid")
    add_observation_arguments(p.add_argument_group("observation (defaults depend on the suite)"))
    m = p.add_argument_group("maniskill")
    m.add_argument("--control-mode", help="ManiSkill control mode of the stored actions (default pd_joint_pos, what the "
                   "planners output; others, e.g. pd_joint_delta_pos or pd_ee_delta_pose, are converted by ManiSkill's tool)")
    m.add_argument("--sim-backend", help="ManiSkill simulation backend (default physx_cpu)")
    m.add_argument("--robot-uids", help="robot (default: the task's own; panda_wristcam is replaced by panda, whose "
                   "arm is the same, because its hand camera quadruples the CPU render time)")
    a = p.add_argument_group("adroit")
    a.add_argument("--expert-weights", help="the DAPG expert's .npz file, or the folder of <task>-v0_dapg_policy.npz files "
                   "(default: $STAMP_ADROIT_EXPERTS, else ../shared/experts/adroit_dapg/ beside the project; docs/adroit.md)")
    a.add_argument("--expert-noise", type=non_negative_float, metavar="SCALE",
                   help="sample the expert's Gaussian with its std scaled by SCALE, for more diverse demos (default 0: the mean action)")
    p.add_argument("--list-tasks", action="store_true", help="print the suite's task names and exit")
    return p


def check_split(out: Path, valid_fraction: float, split_seed: int) -> None:
    """A complete file is not rewritten; say so when --valid-fraction asks for another split than the one it holds."""
    with open_dataset(out) as f:
        names = demo_keys(f)
        stored = read_masks(f).get("valid", [])
    wanted = split_masks(names, valid_fraction, split_seed)[1]
    if stored != wanted:
        raise StampError(f"{out} already holds these episodes, with {len(stored)} of {len(names)} demos in mask/valid; "
                         f"--valid-fraction {valid_fraction:g} would list {len(wanted)}. Nothing was changed: the split is made "
                         f"when a file is written. Leave --valid-fraction at the file's value, or collect into another --out "
                         f"for another split.")


def check_output_path(out: Path) -> None:
    if out.suffix not in (".h5", ".hdf5"):
        raise StampError(f"--out {out} should end in .h5 or .hdf5")
    if out.is_dir():
        raise StampError(f"--out {out} is a directory; give a file name such as {out / 'demos.h5'}")
    try:
        out.parent.mkdir(parents=True, exist_ok=True)
    except OSError as e:
        raise StampError(f"cannot create the output folder {out.parent}: {e.strerror}. Choose a writable --out.") from e
    if not os.access(out.parent, os.W_OK):
        raise StampError(f"the output folder {out.parent} is not writable. Choose a writable --out.")
    if out.exists() and not os.access(out, os.R_OK):
        raise StampError(f"{out} exists but cannot be read, so it cannot be checked or resumed.")


def main() -> int:
    parser = build_parser()
    args = parser.parse_args()
    cls = suite_class(args.suite)
    if args.list_tasks:
        experts = set(cls.expert_tasks())
        names = cls.task_names()
        if len(experts) == len(names):
            print("\n".join(names))
        else:  # expert tasks first, marked
            print("\n".join(f"{t}{'  (expert)' if t in experts else ''}" for t in names))
        return 0
    for name in ("task", "episodes", "out"):
        if getattr(args, name) is None:
            parser.error(f"--{name} is required (see --help)")
    task = cls.canonical_task(args.task)
    cls.check_expert(task)
    options = {k: getattr(args, k) for k in ("control_mode", "sim_backend", "robot_uids", "expert_weights", "expert_noise")
               if getattr(args, k) is not None}
    cfg = CollectConfig(suite=args.suite, task=task, obs=obs_config_from_args(args.suite, args, task),
                        max_steps=args.max_steps or cls.default_max_steps(task), seed=args.seed,
                        env_options=cls.check_env_options(options))
    check_output_path(args.out)

    bars: list[tqdm] = []  # created on the first report, so a run with nothing to do prints no bar

    def progress(kept: int, tried: int, wanted: int) -> None:
        if not bars:
            bars.append(tqdm(total=wanted, desc=task, unit="ep", dynamic_ncols=True))
        bars[0].n = min(kept, wanted)
        bars[0].set_postfix_str(f"kept {kept} / tried {tried}")

    command = shlex.join([sys.executable, *sys.argv])
    try:
        s = collect(
            cfg, args.out, args.episodes, workers=args.workers, max_attempts=args.max_attempts,
            valid_fraction=args.valid_fraction, command=command, progress=progress,
        )
    except KeyboardInterrupt:
        parts = PartsDir(args.out).root
        print(f"\ninterrupted: finished episodes are kept in {parts}; run the same command again to resume.", file=sys.stderr)
        return 130
    finally:
        for bar in bars:
            bar.close()
    if s.new_attempts == 0 and not s.assembled:
        check_split(args.out, args.valid_fraction, cfg.seed)
        say_if_none_held_out(args.out, args.valid_fraction)
        print(f"{s.out} already holds {s.kept} episodes (>= {args.episodes} requested) with these settings; nothing to do.")
        return 0
    say_if_none_held_out(args.out, args.valid_fraction)
    if s.new_attempts == 0:
        print(f"assembled {s.out} ({s.kept} episodes of {s.tried} tried) from the attempts an interrupted run had finished; "
              "no new episodes were needed.")
        return 0
    rate = s.steps / s.seconds if s.seconds else 0.0
    size_mb = Path(s.out).stat().st_size / 1e6
    print(
        f"kept {s.kept} / tried {s.tried} episodes ({100.0 * s.kept / s.tried:.0f}% expert success) of {args.suite}/{task}; "
        f"{s.new_attempts} new attempts in {s.seconds:.1f} s ({rate:.0f} env steps/s); "
        f"frames with padded clouds: {s.padded_frames}; wrote {s.out} ({size_mb:.1f} MB)"
    )
    return 0


if __name__ == "__main__":
    run_main(main)
