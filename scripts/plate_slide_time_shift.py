"""Does an absolute-time STAMP act on the step index? The plate-slide shortcut check of issue #23.

On plate-slide every demo switches to retreat actions from step 65-70, so the step index alone predicts the
demo actions well (R² 0.64). For held-out windows near step 50 this script predicts the action chunk twice with
the same noise: with the true time indices and with every index shifted by `--shift` (15: into the retreat).
It reports how far the actions move, against three scales: the sampling noise (the same window, other
noise), the scene (the window `--shift` steps later, with the true indices of now) and how far the demo's own
actions move over those steps, and how often the shifted prediction lies closer to the demo's later action
than the unshifted one. A policy that reads the scene moves little; one that reads
the clock moves toward the retreat.

  python scripts/plate_slide_time_shift.py --data runs/study-diagnosis/data/metaworld/plate-slide.h5 \\
      --ckpt runs/study-diagnosis/runs/metaworld/plate-slide/r07-time/seed{0,1}/latest.pt --json out.json
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np
import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from stamp_ms.checkpoint import policy_from_checkpoint  # noqa: E402
from stamp_ms.cli import DefaultsHelpFormatter, input_file, non_negative_int, positive_int, run_main  # noqa: E402
from stamp_ms.data import WindowDataset  # noqa: E402


def batch_of(ds: WindowDataset, demo: int, steps: list[int]) -> dict[str, torch.Tensor]:
    windows = [ds.read_window(demo, t) for t in steps]
    return {k: torch.as_tensor(np.stack([w[k] for w in windows])) for k in windows[0]}


def shift_check(ckpt: Path, data: Path, steps: range, shift: int, seed: int = 0) -> dict:
    policy, ck = policy_from_checkpoint(ckpt)
    ds = WindowDataset(data, policy.cfg.window_config(), split="valid")
    rows = []
    with torch.no_grad():
        for demo in range(len(ds.demos)):
            ts = [t for t in steps if t + shift < ds.lengths[demo]]
            if not ts:  # a held-out demo too short for these steps
                continue
            now, later = batch_of(ds, demo, ts), batch_of(ds, demo, [t + shift for t in ts])
            shifted = {**now, "timesteps": now["timesteps"] + shift}
            noise = lambda s: torch.Generator().manual_seed(s)  # noqa: E731
            base = policy.predict_action(now, generator=noise(seed))[:, 0]
            moved = policy.predict_action(shifted, generator=noise(seed))[:, 0]
            resampled = policy.predict_action(now, generator=noise(seed + 1))[:, 0]
            scene = policy.predict_action({**later, "timesteps": now["timesteps"]}, generator=noise(seed))[:, 0]
            a_now, a_later = now["actions"][:, 0], later["actions"][:, 0]
            rows.append({
                "shift_change": (moved - base).norm(dim=-1),
                "noise_change": (resampled - base).norm(dim=-1),
                "scene_change": (scene - base).norm(dim=-1),
                "demo_change": (a_later - a_now).norm(dim=-1),
                "toward_later": ((moved - a_later).norm(dim=-1) < (base - a_later).norm(dim=-1)).float(),
            })
    if not rows:
        raise SystemExit(f"no held-out demo of {data} is longer than step {steps[0]} + {shift}: choose earlier --first/--last")
    cat = {k: torch.cat([r[k] for r in rows]) for k in rows[0]}
    return {"checkpoint": str(ckpt), "time_index": policy.cfg.time_index if policy.cfg.time_embedding else "none", "windows": int(len(cat["shift_change"])),
            **{k: float(v.mean()) for k, v in cat.items()}}


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="scripts/plate_slide_time_shift.py", formatter_class=DefaultsHelpFormatter,
                                description=__doc__.split("\n\n")[0])
    p.add_argument("--ckpt", type=input_file, nargs="+", required=True,
                   help="checkpoints of STAMP runs (one without a time embedding is the control: its time shift is 0)")
    p.add_argument("--data", type=input_file, required=True, help="the dataset they were trained on (its held-out demos are used)")
    p.add_argument("--first", type=non_negative_int, default=40, help="first step of the windows")
    p.add_argument("--last", type=non_negative_int, default=60, help="last step of the windows")
    p.add_argument("--shift", type=positive_int, default=15, help="added to every time index of a window")
    p.add_argument("--json", type=Path, help="write the rows here")
    return p


def main() -> int:
    args = build_parser().parse_args()
    rows = [shift_check(c, args.data, range(args.first, args.last + 1), args.shift) for c in args.ckpt]
    print(f"time index + {args.shift} on held-out windows of steps {args.first}-{args.last}: first action's change (L2, action units)")
    print("| checkpoint | time index | windows | time shifted | scene shifted | other noise | demo over those steps | closer to the later demo action |")
    print("| --- | --- | --- | --- | --- | --- | --- | --- |")
    for r in rows:
        print(f"| {r['checkpoint']} | {r['time_index']} | {r['windows']} | {r['shift_change']:.3f} | {r['scene_change']:.3f} | {r['noise_change']:.3f} | "
              f"{r['demo_change']:.3f} | {100 * r['toward_later']:.0f} % |")
    if args.json:
        args.json.write_text(json.dumps({"shift": args.shift, "steps": [args.first, args.last], "rows": rows}, indent=2))
    return 0


if __name__ == "__main__":
    run_main(main)
