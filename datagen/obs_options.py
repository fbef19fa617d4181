"""The observation options that datagen/collect.py, convert.py and recloud.py share (camera, crop, points, ...), and
the replay options of the two that observe stored states."""

from __future__ import annotations

import argparse

from envs import ObsConfig, suite_class
from stamp_ms.cli import Device, finite_float, positive_int
from stamp_ms.errors import StampError


def add_observation_arguments(g: argparse._ActionsContainer) -> None:
    """--obs-preset, then --camera, --width, --height, --num-points, --crop-low/--crop-high, --rgb, --images,
    --remove-outliers over it (defaults: the suite's)."""
    g.add_argument("--obs-preset",
                   help="named observation settings to start from (default: the suite's default), or metaworld's "
                        "with-table (the previous default: 128 x 128, the table top kept); the options below override it")
    g.add_argument("--camera", help="camera name (defaults: metaworld corner2, maniskill workspace, adroit fixed)")
    g.add_argument("--width", type=positive_int, help="depth image width (default 256 metaworld, 128 others)")
    g.add_argument("--height", type=positive_int, help="depth image height (default 256 metaworld, 128 others)")
    g.add_argument("--num-points", type=positive_int, help="points per cloud after farthest-point sampling (default 1024)")
    g.add_argument("--crop-low", type=finite_float, nargs=3, metavar=("X", "Y", "Z"), help="workspace box low corner, world frame (m)")
    g.add_argument("--crop-high", type=finite_float, nargs=3, metavar=("X", "Y", "Z"), help="workspace box high corner, world frame (m)")
    g.add_argument("--rgb", action="store_true", help="also store point colours (obs/point_rgb)")
    g.add_argument("--images", type=camera_list, metavar="CAMERA[,CAMERA]",
                   help="also store each camera's RGB image (width x height, uint8) under obs/images/<camera>, for image "
                        "policies; 'none' stores none (default: none, or the input file's when reclouding)")
    g.add_argument("--remove-outliers", action="store_true",
                   help="drop stray points with Open3D's statistical outlier removal (20 neighbours, 2 std) before sampling")


def add_replay_arguments(g: argparse._ActionsContainer) -> None:
    """--replay-envs, --device: how many stored episodes are observed at once, and where."""
    g.add_argument("--replay-envs", type=positive_int, default=1,
                   help="episodes observed at once, each in its own scene of one ManiSkill env; more than 1 needs "
                        "--device cuda (ManiSkill's GPU simulation). Other suites observe one at a time")
    g.add_argument("--device", type=replay_device, default="cpu",
                   help="cpu, or cuda[:K] for ManiSkill's GPU simulation and rendering")


replay_device = Device(without_cuda="use --device cpu --replay-envs 1")  # cpu or cuda[:K], a CUDA device only where one exists


def camera_list(text: str) -> tuple[str, ...]:
    """`corner,topview` -> ("corner", "topview"); `none` -> ()."""
    names = tuple(c.strip() for c in text.split(","))
    if names == ("none",):
        return ()
    if not all(names) or len(set(names)) != len(names):
        raise argparse.ArgumentTypeError(f"expected distinct camera names separated by commas, got {text!r}")
    return names


def obs_config_from_args(suite: str, args: argparse.Namespace, task: str | None = None,
                         base: ObsConfig | None = None) -> ObsConfig:
    """What the command line set, over --obs-preset's settings when it names one, else over `base` (reclouding:
    the input file's own), else over the suite's default for `task`."""
    presets = suite_class(suite).obs_presets(task)
    preset = args.obs_preset
    if preset is not None and preset not in presets:
        raise StampError(f"--obs-preset {preset!r} is not one of {suite}'s: {', '.join(presets)}")
    d = presets[preset] if preset is not None else base or presets["default"]
    overrides = {
        "camera": args.camera,
        "width": args.width,
        "height": args.height,
        "num_points": args.num_points,
        "crop_low": tuple(args.crop_low) if args.crop_low else None,
        "crop_high": tuple(args.crop_high) if args.crop_high else None,
        "images": getattr(args, "images", None),
    }
    kwargs = {**d.__dict__, **{k: v for k, v in overrides.items() if v is not None}, "rgb": args.rgb or d.rgb,
              "remove_outliers": args.remove_outliers or d.remove_outliers}
    try:
        return ObsConfig(**kwargs)
    except ValueError as e:
        raise StampError(str(e)) from e
