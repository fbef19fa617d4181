"""Optional Weights & Biases mirror of the training scalars (`train/run.py --wandb`).

wandb is imported only when a run asks for it, so a run without the flag never loads it or touches the
network. The run id is kept in OUT/wandb_run_id: a resumed training continues the same W&B run. Set
WANDB_MODE=offline to log without an account (`wandb sync OUT/wandb/offline-run-*` uploads later).
"""

from __future__ import annotations

import secrets
from pathlib import Path
from typing import Any

from stamp_ms.atomic_files import write_text_atomic
from stamp_ms.errors import StampError


class WandbRun:
    def __init__(self, project: str, out: Path, config: dict[str, Any]) -> None:
        try:
            import wandb
        except ImportError as e:
            raise StampError("--wandb needs the wandb package: pip install 'stamp-ms[wandb]' (or run without --wandb; "
                             "TensorBoard logs are always written)") from e
        id_file = out / "wandb_run_id"
        run_id = id_file.read_text().strip() if id_file.exists() else secrets.token_hex(4)
        write_text_atomic(id_file, run_id + "\n")
        try:
            self.run = wandb.init(project=project, id=run_id, resume="allow", dir=str(out), name=out.name, config=config)
        except Exception as e:  # wandb raises its own error types for login and network failures
            raise StampError(f"W&B could not start a run ({e}). Log in with `wandb login`, or set WANDB_MODE=offline "
                             "to log locally and `wandb sync` later.") from e

    def log(self, scalars: dict[str, float], step: int) -> None:
        self.run.log(scalars, step=step)

    def close(self) -> None:
        self.run.finish()
