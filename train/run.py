"""Train STAMP, FlowPolicy or DP3 on a stamp-ms HDF5 dataset.

  python train/run.py --data data/metaworld/assembly.h5 --policy stamp --preset small --epochs 100 --out runs/assembly
  torchrun --nproc-per-node 4 train/run.py --data ... --device cuda        # DistributedDataParallel

Writes to --out: latest.pt and best.pt (weights, EMA weights, optimiser and
scheduler state, normalisers, both configs, the dataset's metadata),
metrics.jsonl and TensorBoard logs under tb/. --resume continues latest.pt
exactly where it stopped.
"""

from __future__ import annotations

import os
import sys

if sys.path and os.path.abspath(sys.path[0]) == os.path.dirname(os.path.abspath(__file__)):
    sys.path.pop(0)  # keep train/ from shadowing installed packages

import argparse  # noqa: E402
import json  # noqa: E402
from pathlib import Path  # noqa: E402

from stamp_ms.cli import positive_int, run_main  # noqa: E402
from stamp_ms.errors import StampError  # noqa: E402
from stamp_ms.models import POLICIES, UNET_PRESETS, make_config  # noqa: E402
from train.trainer import TrainConfig, Trainer  # noqa: E402


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="train/run.py", description=__doc__.split("\n\n")[0],
                                formatter_class=argparse.ArgumentDefaultsHelpFormatter)
    p.add_argument("--data", type=Path, required=True, help="stamp-ms .h5 dataset (trains on mask/train, evaluates on mask/valid)")
    p.add_argument("--policy", choices=POLICIES, default="stamp")
    p.add_argument("--preset", choices=list(UNET_PRESETS), default="paper", help="U-Net size: paper 512/1024/2048, small 128/256/384, tiny 32/64/128")
    p.add_argument("--epochs", type=positive_int, default=3000, help="passes over the training windows")
    p.add_argument("--steps", type=positive_int, help="optimiser steps (overrides --epochs)")
    p.add_argument("--batch-size", type=positive_int, default=128, help="windows per global batch (split over torchrun processes)")
    p.add_argument("--stretch", type=positive_int, default=16, help="consecutive windows per stretch; their frames are encoded once")
    p.add_argument("--lr", type=float, default=1e-4)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--out", type=Path, default=Path("runs/train"))
    p.add_argument("--resume", action="store_true", help="continue from OUT/latest.pt")
    p.add_argument("--device", default="cpu", help="cpu or cuda")
    p.add_argument("--workers", type=int, default=0, help="DataLoader worker processes")
    p.add_argument("--save-every", type=positive_int, default=1000, help="steps between latest.pt writes")
    p.add_argument("--eval-every", type=int, default=200, help="epochs between evaluations (0: only at the end)")
    a = p.add_argument_group("model and ablations (paper Tables III, IV)")
    a.add_argument("--history", type=int, default=7, help="L_0 history frames (3, 5 or 7); stamp only")
    a.add_argument("--no-pyramid", action="store_true", help="no memory pyramid: only the newest history token")
    a.add_argument("--no-gating", action="store_true", help="fuse read-outs without the gate (f = r)")
    a.add_argument("--no-action-prior", action="store_true", help="no GRU over past actions")
    a.add_argument("--pyramid-variant", choices=["algorithm1", "window3"], default="algorithm1")
    a.add_argument("--teacher", choices=["ema", "stopgrad", "online"], default="ema", help="consistency-FM teacher weights")
    a.add_argument("--inference-steps", type=positive_int, help="NFE for flow policies (default 1), DDIM steps for dp3 (default 10)")
    return p


def main() -> int:
    args = build_parser().parse_args()
    if args.device.startswith("cuda"):
        import torch

        if not torch.cuda.is_available():
            raise StampError("--device cuda was asked for but no CUDA device is visible; use --device cpu")
    overrides = {}
    if args.policy == "stamp":
        overrides.update(obs_horizon=args.history + 1, use_pyramid=not args.no_pyramid, use_gating=not args.no_gating,
                         use_action_prior=not args.no_action_prior, pyramid_variant=args.pyramid_variant)
    elif args.history != 7 or args.no_pyramid or args.no_gating or args.no_action_prior:
        raise StampError(f"--history/--no-pyramid/--no-gating/--no-action-prior are STAMP ablations; {args.policy} has no memory")
    overrides["teacher"] = args.teacher
    if args.inference_steps:
        overrides["inference_steps"] = args.inference_steps
    pcfg = make_config(args.policy, args.preset, **overrides)
    tcfg = TrainConfig(data=str(args.data), out=str(args.out), epochs=args.epochs, steps=args.steps, batch_size=args.batch_size,
                       stretch=args.stretch, lr=args.lr, seed=args.seed, device=args.device, num_workers=args.workers,
                       save_every=args.save_every, eval_every=args.eval_every)
    latest = args.out / "latest.pt"
    if latest.exists() and not args.resume:
        raise StampError(f"{latest} exists; pass --resume to continue it, or choose another --out (nothing was overwritten)")
    trainer = Trainer(tcfg, pcfg)
    if args.resume:
        if not latest.exists():
            raise StampError(f"--resume: {latest} does not exist")
        trainer.load(latest)
    state = trainer.train()
    if trainer.rank == 0:
        last = state.history[-1] if state.history else {}
        print(f"trained {trainer.pcfg.policy}/{trainer.pcfg.preset} for {state.step} steps ({state.epoch} epochs); "
              f"last evaluation {json.dumps(last)}; checkpoints in {args.out}")
    return 0


if __name__ == "__main__":
    run_main(main)
