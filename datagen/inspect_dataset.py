"""Inspect a demonstration file: episodes, lengths, success, shapes, value ranges; draw clouds; replay.

  python datagen/inspect_dataset.py data/metaworld/assembly.h5
  python datagen/inspect_dataset.py data/metaworld/assembly.h5 --render clouds.png --demo 0
  python datagen/inspect_dataset.py data/metaworld/assembly.h5 --replay 0
  python datagen/inspect_dataset.py data/maniskill/PullCube-v1.h5 --replay 1 --by-states
"""

import argparse
import dataclasses
import json
import sys
from pathlib import Path

import numpy as np

from stamp_ms.cli import DefaultsHelpFormatter, OutputPath, input_file, non_negative_int, positive_int, run_main
from stamp_ms.data.hdf5_format import (
    data_attrs,
    demo_at,
    demo_attrs,
    demo_group,
    demo_keys,
    has_array,
    num_samples,
    obs_keys,
    open_dataset,
    read_array,
    read_masks,
)

RENDER_DEFAULTS = {"demo": 0, "frames": 4}  # the parser's are None, so that main can tell them given without --render


class FigureFile(OutputPath):
    """--render's file: OutputPath's checks, and a suffix matplotlib can write, refused while parsing rather than by a
    traceback after the summary. A name without one gets .png (matplotlib's own choice), so what is printed is what
    was written."""

    role = "figure"

    def __init__(self) -> None:
        super().__init__("file")

    def __call__(self, text: str) -> Path:
        from matplotlib.backend_bases import FigureCanvasBase  # only when --render is given

        p = Path(text)
        formats = FigureCanvasBase.get_supported_filetypes()
        if text and not p.suffix and not p.is_dir():
            text = str(p.with_name(p.name + ".png"))
        elif p.suffix and p.suffix[1:].lower() not in formats:
            raise argparse.ArgumentTypeError(f"matplotlib cannot write {p.suffix} files ({text}); give a .png name, or one "
                                             f"with another suffix it writes: {', '.join(sorted(formats))}")
        return super().__call__(text)

    def bad_values(self, tmp: Path) -> list[str]:
        return super().bad_values(tmp) + [str(tmp / "clouds.h5")]


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(formatter_class=DefaultsHelpFormatter, prog="datagen/inspect_dataset.py", description=__doc__.split("\n\n")[0])
    p.add_argument("file", type=input_file, help="a stamp-ms .h5 dataset")
    p.add_argument("--render", type=FigureFile(), metavar="OUT.png",
                   help="draw point-cloud frames of --demo into a PNG (or another format matplotlib writes: .pdf, .svg, ...; "
                        ".png is added to a name without a suffix)")
    p.add_argument("--demo", type=non_negative_int, help=f"demo index for --render (default {RENDER_DEFAULTS['demo']})")
    p.add_argument("--frames", type=positive_int,
                   help=f"frames to draw with --render, evenly spaced (default {RENDER_DEFAULTS['frames']})")
    p.add_argument("--replay", type=non_negative_int, metavar="K",
                   help="replay demo K's actions from its initial state; report success, state drift and cloud drift "
                        "(exit 1 on a mismatch)")
    p.add_argument("--by-states", action="store_true",
                   help="with --replay: set each stored state and render it instead of stepping (ManiSkill demos whose "
                        "action replay drifts at contacts, as ManiSkill's replay_trajectory --use-env-states)")
    p.add_argument("--json", action="store_true",
                   help="print the summary as one JSON object, with --render's file and --replay's result in it; the "
                        "lines that say them go to stderr, so stdout stays JSON")
    return p


def summarize(path: Path) -> dict:
    with open_dataset(path) as f:
        keys = demo_keys(f)
        meta = data_attrs(f)
        demos = []
        ranges: dict[str, list] = {}
        shapes: dict[str, tuple] = {}
        for k in keys:
            g = demo_group(f, k)
            a = demo_attrs(g)
            demos.append({
                "demo": k,
                "length": int(a["num_samples"]),
                "success": bool(a["success"]) if "success" in a else None,
                "success_step": int(a.get("success_step", -1)),
                "padded_frames": int(a.get("padded_frames", 0)),
            })
            names = ["actions", "rewards", *(f"obs/{o}" for o in obs_keys(g))] + (["states"] if has_array(g, "states") else [])
            for name in names:
                a = read_array(g, name, finite=True)  # a missing, unreadable or NaN array: named, with what to do
                shapes[name] = (shapes.get(name, (0,))[0] + a.shape[0], *a.shape[1:])
                lo, hi = float(a.min()), float(a.max())
                old = ranges.get(name, [lo, hi])
                ranges[name] = [min(old[0], lo), max(old[1], hi)]
        masks = {m: len(names) for m, names in read_masks(f).items()}
    return {
        "file": str(path),
        "format": meta.get("stamp_ms_format"),
        "suite": meta.get("suite"),
        "task": meta.get("task"),
        "episodes": len(keys),
        "total_steps": int(meta.get("total", 0)),
        "masks": masks,
        "config": meta.get("config"),
        "command": meta.get("command"),
        "demos": demos,
        "arrays": {n: {"shape": list(shapes[n]), "min": ranges[n][0], "max": ranges[n][1]} for n in shapes},
    }


def print_summary(s: dict) -> None:
    print(f"{s['file']}  (stamp-ms format {s['format']})")
    print(f"  {s['suite']}/{s['task']}: {s['episodes']} episodes, {s['total_steps']} steps; masks {s['masks']}")
    if s["config"] and "source" in s["config"]:
        print(f"  converted from {s['config']['source']['format']}: {s['config']['source']['path']}")
    elif s["config"]:
        o = s["config"]["obs"]
        print(f"  camera {o['camera']} {o['width']}x{o['height']}, N={o['num_points']}, crop {o['crop_low']}..{o['crop_high']}, "
              f"max_steps {s['config']['max_steps']}, seed {s['config']['seed']}")
    if s["command"]:
        print(f"  made by: {s['command']}")
    print(f"\n  {'demo':<10}{'length':>8}{'success':>9}{'at step':>9}{'padded':>8}")
    for d in s["demos"]:
        print(f"  {d['demo']:<10}{d['length']:>8}{str(d['success']):>9}{d['success_step']:>9}{d['padded_frames']:>8}")
    print(f"\n  {'array':<24}{'shape (all demos)':<22}{'min':>12}{'max':>12}")
    for name, a in s["arrays"].items():
        print(f"  {name:<24}{str(tuple(a['shape'])):<22}{a['min']:>12.4g}{a['max']:>12.4g}")


def render(path: Path, demo: int, n_frames: int, out: Path) -> None:
    from stamp_ms.pointcloud.figures import plot_clouds

    with open_dataset(path) as f:
        name, g = demo_at(f, demo)
        T = num_samples(g)
        ts = np.unique(np.linspace(0, T - 1, max(1, n_frames)).round().astype(int))
        clouds = [read_array(g, "obs/point_cloud", t) for t in ts]
        colors = [read_array(g, "obs/point_rgb", t) for t in ts] if has_array(g, "obs/point_rgb") else None
        task = data_attrs(f).get("task", "")
    out.parent.mkdir(parents=True, exist_ok=True)
    plot_clouds(clouds, [f"t = {t}" for t in ts], out, colors=colors, suptitle=f"{task} {name} ({len(clouds[0])} points)")


def main() -> int:
    parser = build_parser()
    args = parser.parse_args()
    for given, partner, why in (  # an option that only qualifies another is refused alone, not silently ignored
        (args.demo is not None, args.render, "--demo goes with --render OUT.png (it says which demo is drawn; "
                                             "--replay K names its own demo, and the summary lists every demo)"),
        (args.frames is not None, args.render, "--frames goes with --render OUT.png (it says how many frames are drawn)"),
        (args.by_states, args.replay is not None, "--by-states goes with --replay K (it says how demo K is replayed)"),
    ):
        if given and not partner:
            parser.error(why)
    for k, v in RENDER_DEFAULTS.items():
        if getattr(args, k) is None:
            setattr(args, k, v)
    s = summarize(args.file)
    say = sys.stderr if args.json else sys.stdout  # with --json, stdout holds the JSON object alone
    if not args.json:
        print_summary(s)
    code = 0
    if args.render:
        render(args.file, args.demo, args.frames, args.render)
        s["render"] = str(args.render)
        print(f"wrote {args.render}", file=say)
    if args.replay is not None:
        from datagen.replay import CLOUD_TOLERANCE_M, replay_demo

        r = replay_demo(str(args.file), args.replay, by_states=args.by_states)
        how = "stored states rendered again" if r.by_states else (f"success stored {r.success_stored} / replayed {r.success_replayed}, "
                                                                  f"max state drift {r.max_state_drift:.3g}, final {r.final_state_drift:.3g}")
        print(f"replay {r.demo}: {r.steps} steps, {how}, clouds identical in {r.identical_clouds}/{r.steps} frames, "
              f"max cloud drift {r.max_cloud_drift:.3g} m (tolerance {CLOUD_TOLERANCE_M} m)  [{'OK' if r.ok() else 'MISMATCH'}]", file=say)
        if not r.ok() and not r.by_states and r.max_state_drift >= 1e-6 and s["suite"] == "maniskill":
            print("  ManiSkill's CPU physics started from a stored state can drift at contacts (its solver history is not in the "
                  "state). Check the clouds against the states with --by-states, as ManiSkill's own replay uses --use-env-states.", file=say)
        s["replay"] = {k: v.item() if isinstance(v, np.generic) else v for k, v in dataclasses.asdict(r).items()}
        s["replay"].update(ok=r.ok(), cloud_tolerance_m=CLOUD_TOLERANCE_M)
        code = 0 if r.ok() else 1
    if args.json:
        print(json.dumps(s, indent=2))
    return code


if __name__ == "__main__":
    run_main(main)
