"""Command-line plumbing shared by every entry point: argument types, and clear errors instead of tracebacks."""

from __future__ import annotations

import argparse
import sys
from typing import Callable

from stamp_ms.errors import StampError


def positive_int(text: str) -> int:
    try:
        v = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a whole number, got {text!r}")
    if v < 1:
        raise argparse.ArgumentTypeError(f"must be at least 1, got {v}")
    return v


def fraction(text: str) -> float:
    v = float(text)
    if not 0.0 <= v < 1.0:
        raise argparse.ArgumentTypeError(f"must be in [0, 1), got {v}")
    return v


def probability(text: str) -> float:
    try:
        v = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a number in [0, 1], got {text!r}")
    if not 0.0 <= v <= 1.0:
        raise argparse.ArgumentTypeError(f"must be in [0, 1], got {v}")
    return v


def require_device(device: str) -> None:
    """Fail early, with what to do, when --device cuda meets a machine without CUDA."""
    if device.startswith("cuda"):
        import torch

        if not torch.cuda.is_available():
            raise StampError(f"--device {device} was asked for but no CUDA device is visible; use --device cpu")


def run_main(main: Callable[[], int]) -> None:
    """Run a CLI main: StampError -> message and exit 2; Ctrl-C -> exit 130."""
    try:
        sys.exit(main())
    except StampError as e:
        print(f"error: {e}", file=sys.stderr)
        sys.exit(2)
    except KeyboardInterrupt:
        print("\ninterrupted", file=sys.stderr)
        sys.exit(130)
