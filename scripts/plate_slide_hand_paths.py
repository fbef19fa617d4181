"""Hand position over time: a policy's rollouts against the demos (the plate-slide figure of issue #23).

Runs `--episodes` evaluation episodes of each checkpoint (the evaluation's own seeds, never a demo's variation),
records the hand position (`agent_pos[:3]`, MetaWorld's end-effector) at every step, and draws x, y and z over
time beside every demo of the checkpoints' dataset. A policy that follows the clock instead of the scene moves on
the demos' schedule whatever its hand does; one that reads the scene bends with it.

  python scripts/plate_slide_hand_paths.py --data runs/study-diagnosis/data/metaworld/plate-slide.h5 \\
      --ckpt r06=runs/.../r06-points/seed0/latest.pt r07=runs/.../r07-time/seed0/latest.pt --out hand_paths.png
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from stamp_ms.checkpoint import policy_from_checkpoint  # noqa: E402
from stamp_ms.cli import DefaultsHelpFormatter, input_file, output_file, positive_int, run_main  # noqa: E402
from stamp_ms.data.hdf5_format import demo_group, demo_keys, open_dataset, read_array  # noqa: E402
from train.rollout.evaluation import RolloutEvaluator, rollout_spec  # noqa: E402


def rollout_hand_paths(ckpt: Path, episodes: int, seed: int = 0) -> tuple[list[np.ndarray], list[bool]]:
    """Each episode's hand positions (T, 3) and whether it succeeded; the suite's rules (MetaWorld: ends at success)."""
    policy, ck = policy_from_checkpoint(ckpt)
    with RolloutEvaluator(rollout_spec(ck, str(ckpt)), num_envs=1) as ev:
        res = ev.run(policy, episodes, seed=seed, record=range(episodes), progress=False)
    paths = [np.stack(res.recordings[j].agent_pos)[:, :3] for j in range(episodes)]
    return paths, [e.success for e in res.episodes]


def demo_hand_paths(data: Path) -> list[np.ndarray]:
    with open_dataset(data) as f:
        return [read_array(demo_group(f, k), "obs/agent_pos")[:, :3] for k in demo_keys(f)]


def draw(demos: list[np.ndarray], runs: dict[str, tuple[list[np.ndarray], list[bool]]], out: Path, title: str) -> None:
    fig, axes = plt.subplots(1, 3, figsize=(13, 3.6), sharex=True)
    colours = plt.rcParams["axes.prop_cycle"].by_key()["color"]
    for k, ax in enumerate(axes):
        for j, d in enumerate(demos):
            ax.plot(d[:, k], color="0.6", lw=1, label="demos" if j == 0 else None)
        for c, (name, (paths, ok)) in zip(colours, runs.items()):
            for j, (p, s) in enumerate(zip(paths, ok)):
                ax.plot(p[:, k], color=c, lw=1.4, ls="-" if s else "--", label=f"{name} rollouts (dashed: failed)" if j == 0 else None)
        ax.set_title(f"hand {'xyz'[k]}")
        ax.set_xlabel("step")
    axes[0].set_ylabel("m")
    axes[0].legend(fontsize=8)
    fig.suptitle(title)
    fig.tight_layout()
    out.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(out, dpi=110)
    plt.close(fig)


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="scripts/plate_slide_hand_paths.py", formatter_class=DefaultsHelpFormatter,
                                description=__doc__.split("\n\n")[0])
    p.add_argument("--data", type=input_file, required=True, help="the dataset the checkpoints were trained on (its demos are drawn)")
    p.add_argument("--ckpt", nargs="+", required=True, metavar="NAME=PATH", help="checkpoints to roll out, each with a legend name")
    p.add_argument("--episodes", type=positive_int, default=3, help="evaluation episodes per checkpoint")
    p.add_argument("--out", type=output_file, required=True, help="the figure (.png); its numbers go beside it as .json")
    return p


def main() -> int:
    args = build_parser().parse_args()
    named = dict(c.split("=", 1) for c in args.ckpt)
    runs = {name: rollout_hand_paths(Path(path), args.episodes) for name, path in named.items()}
    draw(demo_hand_paths(args.data), runs, args.out, f"{Path(args.data).stem}: hand position, demos and rollouts")
    args.out.with_suffix(".json").write_text(json.dumps(
        {name: {"checkpoint": named[name], "successes": [bool(s) for s in ok], "lengths": [len(p) for p in paths]}
         for name, (paths, ok) in runs.items()}, indent=2))
    print(f"wrote {args.out}")
    return 0


if __name__ == "__main__":
    run_main(main)
