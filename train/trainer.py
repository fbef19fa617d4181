"""The training loop: AdamW + cosine warm-up, the consistency teacher (online by default, or an EMA), frame-shared batches, checkpoints, logs, DDP.

A run is a pure function of its seed: the batch order comes from (seed, epoch)
and the noise of each global batch from (seed, step), drawn in full on every
process and sliced per rank. So `--resume` continues exactly, and DDP over W
processes trains like one process on the same global batch. As DP3 and
FlowPolicy train: fp32 and no gradient clipping unless asked for (spec §8).

The checkpoint file itself (format, migration, loading) is stamp_ms/checkpoint.py.
"""

from __future__ import annotations

import json
import math
import os
import sys
import time
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path
from typing import Any, Callable

import numpy as np
import torch
import torch.distributed as dist
from torch.nn.parallel import DistributedDataParallel
from torch.utils.data import DataLoader
from tqdm import tqdm

from stamp_ms.atomic_files import write_failure, write_text_atomic
from stamp_ms.checkpoint import CKPT_FORMAT, checkpoint_dataset, dataset_identity, load_checkpoint, write_checkpoint
from stamp_ms.config_diff import config_differences
from stamp_ms.data import MinMaxNormalizer, WindowDataset, read_info
from stamp_ms.data.stretch_batches import EpochBatches, StretchDataset, collate_stretches
from stamp_ms.errors import StampError
from stamp_ms.learning_curve import plot_learning_curve
from stamp_ms.models import EMA, Policy, PolicyConfig, make_policy
from stamp_ms.models.config import STAMP_DEFAULTS_BEFORE_ISSUE23
from stamp_ms.models.consistency_fm import FlowNoise
from train.stop_request import StopRequest, ignore_ctrl_c

# The training options that decide the batches and the optimiser's steps: a resume that changed one would not
# continue the run (the step count and where logs and checkpoints go may change).
RESUME_FIELDS = ("batch_size", "stretch", "seed", "lr", "betas", "weight_decay", "warmup_steps", "grad_clip", "bf16")


@dataclass(frozen=True)
class TrainConfig:
    data: str
    out: str
    epochs: int = 3000
    steps: int | None = None  # overrides epochs
    batch_size: int = 128  # windows per global batch
    # Consecutive windows per stretch (frame sharing). 4: the longest that learned as well as independent
    # windows at the same steps in docs/stretch-study.md; 16 learned less.
    stretch: int = 4
    lr: float = 1e-4
    betas: tuple[float, float] = (0.95, 0.999)
    weight_decay: float = 1e-6
    warmup_steps: int = 500
    grad_clip: float | None = None  # max gradient norm; None: no clipping, as DP3 and FlowPolicy
    bf16: bool = False  # bf16 autocast; the consistency loss stays fp32 either way
    seed: int = 0
    device: str = "cpu"
    num_workers: int = 0
    # latest.pt: every save_every steps, at every evaluation, at the end, and at the first epoch end once save_minutes
    # have passed since the last write (0: every epoch end). Not at every epoch end by default: a paper-size checkpoint
    # is ~4 GB (255M parameters x 4 copies x 4 B), a tiny one 40-70 MB, and an epoch of a small dataset a few steps.
    # A resume is exact from any step, an epoch's middle included.
    save_every: int = 1000
    save_minutes: float = 10.0
    eval_every: int = 200  # epochs between evaluations
    log_every: int = 10  # steps between scalar logs
    wandb_project: str | None = None  # mirror the scalars to this W&B project; None: no W&B (never imported)

    def to_dict(self) -> dict[str, Any]:
        return asdict(self)


@dataclass
class TrainState:
    step: int = 0
    epoch: int = 0
    batch_in_epoch: int = 0
    best_metric: float = math.inf
    history: list[dict[str, Any]] = field(default_factory=list)


def _dist_info() -> tuple[int, int]:
    if dist.is_available() and dist.is_initialized():
        return dist.get_rank(), dist.get_world_size()
    return 0, 1


def init_distributed(device: str) -> tuple[int, int]:
    """Join the process group that torchrun describes in the environment (a no-op without torchrun)."""
    if int(os.environ.get("WORLD_SIZE", "1")) > 1 and not dist.is_initialized():
        dist.init_process_group("nccl" if device.startswith("cuda") else "gloo")
    return _dist_info()


def old_stamp_defaults_hint(stored: dict[str, Any], cfg: PolicyConfig) -> str:
    """The options that resume a STAMP run begun at its defaults before issue #23, as a hint ('' if it is not one)."""
    now, old = cfg.to_dict(), STAMP_DEFAULTS_BEFORE_ISSUE23
    differs = {k for k in set(stored) | set(now) if stored.get(k) != now.get(k)}
    if cfg.policy != "stamp" or not differs or not differs <= set(old) or any(stored[k] != old[k][0] for k in differs):
        return ""
    options = " ".join(f"{old[k][1]} {stored[k]}" for k in sorted(differs))
    return f" (a STAMP run from before its defaults changed in issue #23 needs {options})"


def held_out_action_error(policy: Policy, data: str, cfg: PolicyConfig, max_windows: int = 512, seed: int = 0) -> dict[str, float]:
    """Mean squared error (data units) of the executed actions a_t .. a_{t+n_act-1} of one-shot predictions on mask/valid
    windows: the same actions for every policy, whatever its horizon covers."""
    ds = WindowDataset(data, cfg.window_config(), split="valid")
    if len(ds) == 0:
        return {}
    idx = np.random.default_rng(seed).permutation(len(ds))[:max_windows]
    loader = DataLoader(torch.utils.data.Subset(ds, idx.tolist()), batch_size=64)
    device = next(policy.parameters()).device
    g = torch.Generator(device=device).manual_seed(seed)
    se, n = 0.0, 0
    for batch in loader:
        batch = {k: v.to(device) for k, v in batch.items()}
        n_act, past = cfg.n_action_steps, cfg.horizon_past
        pred = policy.predict_action(batch, generator=g)[:, :n_act]
        se += ((pred - batch["actions"][:, past:past + n_act]) ** 2).mean(dim=(1, 2)).sum().item()
        n += len(pred)
    return {"val_action_mse": se / n}


EvalHook = Callable[[Policy, int], dict[str, float]]


class Trainer:
    def __init__(self, tcfg: TrainConfig, pcfg: PolicyConfig, eval_hook: EvalHook | None = None,
                 rollout_hook: EvalHook | None = None) -> None:
        """`eval_hook` replaces the held-out action error; `rollout_hook`'s metrics (success_rate, ...) join it."""
        if tcfg.batch_size % tcfg.stretch:
            raise StampError(f"--batch-size {tcfg.batch_size} must be a multiple of --stretch {tcfg.stretch}")
        self.tcfg, self.rank, self.world = tcfg, *init_distributed(tcfg.device)
        self.device = torch.device(tcfg.device if not tcfg.device.startswith("cuda") else f"cuda:{int(os.environ.get('LOCAL_RANK', 0))}")
        self.info = read_info(tcfg.data)
        stored = WindowDataset(tcfg.data, replace(pcfg.window_config(), num_points=None), split="train")
        if len(stored.demos) == 0:
            raise StampError(f"{tcfg.data} has no demos in mask/train")
        WindowDataset(tcfg.data, stored.cfg, split=None).check_values()  # NaN, missing or unreadable arrays: now, not hours in
        pcfg = replace(pcfg, num_points=self._num_points(pcfg, stored.obs_shape("point_cloud")[0]))
        self.dataset = StretchDataset(tcfg.data, pcfg.window_config(), split="train", stretch=tcfg.stretch)
        actions, states = self.dataset.all_actions(), self.dataset.all_obs("agent_pos")
        pcfg = PolicyConfig.from_dict({**pcfg.to_dict(), "action_dim": actions.shape[1], "state_dim": states.shape[1]})
        self.pcfg = pcfg
        norms = [MinMaxNormalizer.fit(x) for x in (actions, states, self.dataset.obs_limits("point_cloud"))]
        torch.manual_seed(tcfg.seed)  # initial weights
        self.policy = make_policy(pcfg, *norms).to(self.device)
        self.ema = EMA(self.policy, pcfg.ema_power, pcfg.ema_max_decay)
        # teacher "ema": the consistency teacher's own EMA, apart from the evaluation weights
        self.teacher_ema = EMA(self.policy, decay=pcfg.teacher_decay) if pcfg.teacher == "ema" and pcfg.generator == "cfm" else None
        self.model = DistributedDataParallel(self.policy) if self.world > 1 else self.policy
        self.opt = torch.optim.AdamW(self.policy.parameters(), lr=tcfg.lr, betas=tcfg.betas, weight_decay=tcfg.weight_decay)
        self.batches = EpochBatches(len(self.dataset), tcfg.batch_size // tcfg.stretch, tcfg.seed, self.rank, self.world)
        self.steps_per_epoch = len(self.batches)
        self.total_steps = tcfg.steps if tcfg.steps else tcfg.epochs * self.steps_per_epoch
        self.sched = torch.optim.lr_scheduler.LambdaLR(self.opt, self._lr_factor)
        self.state = TrainState()
        self.eval_hook = eval_hook or (lambda policy, epoch: held_out_action_error(policy, tcfg.data, pcfg, seed=tcfg.seed))
        if eval_hook is None and self.rank == 0 and not len(WindowDataset(tcfg.data, stored.cfg, split="valid").demos):
            print(f"note: {tcfg.data} holds no demos in mask/valid, so training measures no held-out action error"
                  + ("" if rollout_hook else " and writes no best.pt") + "; collect with a --valid-fraction that holds one out "
                  "(datagen/collect.py prints how many episodes that takes).", file=sys.stderr)
        self.rollout_hook = rollout_hook
        self.out = Path(tcfg.out)
        self._writer = None
        self._wandb = None  # train.wandb_run.WandbRun, opened at the first log line when tcfg.wandb_project is set
        self._held: dict[str, tuple[int, int, int, int]] = {}  # checkpoint name -> (step, epoch, batch in epoch, evaluations) on disk
        self._last_save = time.monotonic()  # of latest.pt, for save_minutes
        self._purge_step: int | None = None  # set on resume: TensorBoard hides events from there on

    def _num_points(self, pcfg: PolicyConfig, stored: int) -> int:
        """The policy's points per cloud: its preset's (FPS-subsampled from the stored ones), or all a smaller file has."""
        if stored < pcfg.num_points and self.rank == 0:
            print(f"note: {self.tcfg.data} stores {stored} points per cloud, fewer than {pcfg.policy}'s {pcfg.num_points}; "
                  f"training on {stored}", file=sys.stderr)
        return min(stored, pcfg.num_points)

    def _lr_factor(self, step: int) -> float:
        w = self.tcfg.warmup_steps
        if step < w:
            return (step + 1) / w
        progress = (step - w) / max(1, self.total_steps - w)
        return 0.5 * (1.0 + math.cos(math.pi * min(1.0, progress)))

    # ---- checkpoints ----------------------------------------------------
    def checkpoint_dataset(self) -> dict[str, Any]:
        return checkpoint_dataset(self.info)

    def checkpoint(self) -> dict[str, Any]:
        return {
            "format": CKPT_FORMAT,
            "policy_config": self.pcfg.to_dict(),
            "train_config": self.tcfg.to_dict(),
            "dataset": self.checkpoint_dataset(),
            "model": self.policy.state_dict(),
            "ema": self.ema.state_dict(),
            **({"teacher_ema": self.teacher_ema.state_dict()} if self.teacher_ema is not None else {}),
            "optimizer": self.opt.state_dict(),
            "scheduler": self.sched.state_dict(),
            "state": asdict(self.state),
        }

    def save(self, name: str) -> Path:
        """Write `name` atomically; a failed write (a full disk) is a StampError saying what the old file still holds.
        A file that already holds this very state is not written again (an epoch's end and the run's end, one step)."""
        path = self.out / name
        held = self._state_key()
        if self._held.get(name) == held and path.is_file():
            return path
        try:
            self.out.mkdir(parents=True, exist_ok=True)
            write_checkpoint(self.checkpoint(), path)
        except OSError as e:
            raise StampError(self._unsaved(path, e)) from e
        self._held[name] = held
        if name == "latest.pt":
            self._last_save = time.monotonic()
        return path

    def _state_key(self) -> tuple[int, int, int, int]:
        """What a checkpoint of this moment holds: step, epoch, batch in the epoch and the evaluations made."""
        st = self.state
        return st.step, st.epoch, st.batch_in_epoch, len(st.history)

    def _step_held(self, name: str) -> int | None:
        """The step that checkpoint `name` holds on disk, as far as this process knows."""
        return self._held[name][0] if name in self._held else None

    def _unsaved(self, path: Path, e: OSError) -> str:
        if (step := self._step_held(path.name)) is not None:
            kept = f"{path.name} is untouched: it holds step {step}"
        else:
            kept = f"the previous {path.name} is untouched" if path.exists() else f"no {path.name} was written"
        return write_failure(f"{path} at step {self.state.step}", e, f"{kept} (a checkpoint replaces the old one only once written in full)",
                             f"run {self._again()} (or choose another --out)")

    def _again(self) -> str:
        latest = self._step_held("latest.pt")
        return f"the same command with --resume to continue from step {latest}" if latest is not None else "the same command again"

    def load(self, path: str | os.PathLike) -> None:
        ck = load_checkpoint(path)
        diffs = config_differences(dataset_identity(ck["dataset"]), dataset_identity(self.checkpoint_dataset()))
        if diffs:
            raise StampError(f"{path} was trained on another dataset ({ck['dataset'].get('path')}):\n  " + "\n  ".join(diffs)
                             + f"\nResume with --data {ck['dataset'].get('path')}, or choose another --out.")
        diffs = config_differences(ck["policy_config"], self.pcfg.to_dict())
        if diffs:
            raise StampError(f"{path} was trained with another policy config:\n  " + "\n  ".join(diffs)
                             + "\nResume with the existing values" + old_stamp_defaults_hint(ck["policy_config"], self.pcfg)
                             + ", or choose another --out.")
        run_shaping = lambda tcfg: json.loads(json.dumps({k: tcfg.get(k) for k in RESUME_FIELDS}))  # tuples as lists
        diffs = config_differences(run_shaping(ck["train_config"]), run_shaping(self.tcfg.to_dict()))
        if diffs:
            old_stretch = ck["train_config"].get("stretch") == 16 and self.tcfg.stretch == 4
            raise StampError(f"{path} was trained with other training options:\n  " + "\n  ".join(diffs)
                             + "\nResume with the existing values" + (" (a run from before --stretch defaulted to 4 needs "
                               "--stretch 16)" if old_stretch else "") + ", or choose another --out.")
        self.policy.load_state_dict(ck["model"])
        self.ema.load_state_dict(ck["ema"])
        if self.teacher_ema is not None:
            self.teacher_ema.load_state_dict(ck["teacher_ema"])
        self.opt.load_state_dict(ck["optimizer"])
        self.sched.load_state_dict(ck["scheduler"])
        self.state = TrainState(**ck["state"])
        same_file = Path(path).resolve() == (self.out / "latest.pt").resolve()  # a resume (train/run.py)
        self._held = {"latest.pt": self._state_key()} if same_file else {}  # what this process wrote no longer describes the files
        self._purge_step = self.state.step + 1
        if self.rank == 0:
            self._drop_log_past(self.state)

    def _drop_log_past(self, st: TrainState) -> None:
        """After a kill, metrics.jsonl may run past the checkpoint: keep what the checkpoint covers (train lines up to
        its step, evaluations in its history), so that the resumed log is an uninterrupted run's with no step twice.
        From step 0 that is nothing: the log of a run killed before its first latest.pt goes."""
        log = self.out / "metrics.jsonl"
        if not log.is_file():  # none yet, or not a file of ours to rewrite (a test's link to /dev/full)
            return
        evaluated = {h["step"] for h in st.history}
        lines = log.read_text().splitlines(keepends=True)
        keep = []
        for line in lines:
            try:
                m = json.loads(line)
                step = int(m["step"])
            except (json.JSONDecodeError, TypeError, KeyError, ValueError):
                continue  # half a line, cut by the kill
            covered = step in evaluated if any(k.startswith("eval/") for k in m) else step <= st.step
            if covered:
                keep.append(line if line.endswith("\n") else line + "\n")
        if keep != lines:
            write_text_atomic(log, "".join(keep))

    # ---- logging --------------------------------------------------------
    def _log(self, scalars: dict[str, float]) -> None:
        if self.rank != 0:
            return
        log = self.out / "metrics.jsonl"
        try:
            if self._writer is None:
                from torch.utils.tensorboard import SummaryWriter

                self._writer = SummaryWriter(str(self.out / "tb"), purge_step=self._purge_step)
            for k, v in scalars.items():
                self._writer.add_scalar(k, v, self.state.step)  # TensorBoard's writer thread reports a failed write here
            if self.tcfg.wandb_project:
                if self._wandb is None:
                    from train.wandb_run import WandbRun

                    self._wandb = WandbRun(self.tcfg.wandb_project, self.out, {"train": self.tcfg.to_dict(), "policy": self.pcfg.to_dict()})
                self._wandb.log(scalars, self.state.step)
            with open(log, "a") as fh:
                fh.write(json.dumps({"step": self.state.step, "epoch": self.state.epoch, **scalars}) + "\n")
        except OSError as e:
            raise StampError(self._unlogged(f"the training log ({log} and {self.out / 'tb'})", e)) from e

    def _unlogged(self, what: str, e: OSError) -> str:
        latest = self._step_held("latest.pt")
        kept = (f"the checkpoints are untouched (latest.pt holds step {latest}; a resume trims the log to it)"
                if latest is not None else "no checkpoint was written yet")
        return write_failure(f"{what} at step {self.state.step}", e, kept, f"run {self._again()}")

    # ---- the loop -------------------------------------------------------
    def global_noise(self, step: int, global_batch: int) -> FlowNoise:
        """Every random draw of global batch `step`, identical on every rank (each slices its share)."""
        g = torch.Generator().manual_seed(self.tcfg.seed * 1_000_003 + step)
        return self.policy.draw_noise(global_batch, g)

    def train(self, progress: bool = True, stop_at: int | None = None) -> TrainState:
        """Train to `total_steps`; `stop_at` ends early (as an interruption would) without changing the schedule."""
        tcfg, st = self.tcfg, self.state
        end = min(self.total_steps, stop_at or self.total_steps)
        self.out.mkdir(parents=True, exist_ok=True)
        if st.step == 0 and self.rank == 0:
            self._drop_log_past(st)
            self._purge_step = 1  # TensorBoard hides the killed run's events too
        bar = tqdm(total=self.total_steps, initial=st.step, disable=not progress or self.rank != 0, dynamic_ncols=True, desc=self.pcfg.policy)
        t_log, n_log = time.perf_counter(), 0
        stop = StopRequest(enabled=self.world == 1)  # Ctrl-C: stop after the step, latest.pt saved (train/stop_request.py)
        try:
            with stop:
                if st.batch_in_epoch >= self.steps_per_epoch:  # stopped (Ctrl-C) after an epoch's last step: end it now
                    self._end_epoch()
                while st.step < end and not stop.requested:
                    self.batches.set_epoch(st.epoch, st.batch_in_epoch)
                    loader = DataLoader(self.dataset, batch_sampler=self.batches, collate_fn=collate_stretches,
                                        num_workers=tcfg.num_workers, persistent_workers=False, worker_init_fn=ignore_ctrl_c)
                    for batch in loader:
                        logs, gnorm, windows = self._optimise(batch)
                        st.step += 1
                        st.batch_in_epoch += 1
                        n_log += windows
                        if st.step % tcfg.log_every == 0 or st.step == self.total_steps:
                            rate = n_log / (time.perf_counter() - t_log)
                            self._log({**{f"train/{k}": v for k, v in logs.items()}, "train/lr": self.sched.get_last_lr()[0],
                                       "train/grad_norm": gnorm, "train/samples_per_s": rate})
                            bar.set_postfix(loss=f"{logs['loss']:.4g}", sps=f"{rate:.0f}")
                            t_log, n_log = time.perf_counter(), 0
                        bar.update(1)
                        if st.step % tcfg.save_every == 0 and self.rank == 0:
                            self.save("latest.pt")
                        if st.step >= end or stop.requested:
                            break
                    if st.batch_in_epoch >= self.steps_per_epoch and not stop.requested:
                        self._end_epoch()
        finally:
            bar.close()
        if stop.requested:
            self.save("latest.pt")  # a resume ends the epoch (evaluation included) where it stopped
            self._close_loggers()
            print(f"stopped at step {st.step} of {self.total_steps}: {self.out / 'latest.pt'} holds it; run {self._again()}",
                  file=sys.stderr)
            raise KeyboardInterrupt
        self._finish()
        return st

    def _optimise(self, batch: dict[str, torch.Tensor]) -> tuple[dict[str, float], float, int]:
        """One update on this rank's share of the global batch; returns the logs, the gradient norm and the global
        batch's window count. A non-finite loss or gradient stops training before the update is applied."""
        st, tcfg = self.state, self.tcfg
        batch = {k: v.to(self.device, non_blocking=True) for k, v in batch.items()}
        # Ranks may hold different window counts (an episode's last stretch is shorter): each takes its slice of the
        # global batch's noise, and weights its mean loss by its share of the windows, so that DDP's gradient average
        # is the global batch's mean, as in one process.
        sizes = [sum(self.dataset.stretches[i][2] for i in share) for share in self.batches.rank_shares(st.epoch, st.batch_in_epoch)]
        B, N, lo = sizes[self.rank], sum(sizes), sum(sizes[:self.rank])
        assert B == len(batch["actions"]), (B, len(batch["actions"]))
        noise = self.global_noise(st.step, N).slice(slice(lo, lo + B)).to(self.device)
        with torch.autocast(self.device.type, dtype=torch.bfloat16, enabled=tcfg.bf16):
            loss, logs = self.model_loss(batch, noise)
        self.opt.zero_grad(set_to_none=True)
        (loss * (B * self.world / N)).backward()
        max_norm = tcfg.grad_clip if tcfg.grad_clip is not None else math.inf  # inf: the norm, for the log, unclipped
        gnorm = torch.nn.utils.clip_grad_norm_(self.policy.parameters(), max_norm).item()
        if not (math.isfinite(gnorm) and math.isfinite(logs["loss"])):  # both already synced scalars
            raise StampError(self._diverged(logs["loss"], gnorm))
        self.opt.step()
        self.sched.step()
        self.ema.update(self.policy)
        if self.teacher_ema is not None:
            self.teacher_ema.update(self.policy)
        return logs, gnorm, N

    def _end_epoch(self) -> None:
        st = self.state
        st.epoch += 1
        st.batch_in_epoch = 0
        if self.tcfg.eval_every and st.epoch % self.tcfg.eval_every == 0:
            self.evaluate()
            if self.rank == 0:
                self.save("latest.pt")
        elif self.rank == 0 and time.monotonic() - self._last_save >= 60 * self.tcfg.save_minutes:
            self.save("latest.pt")

    def _finish(self) -> None:
        """The final evaluation (unless the last epoch just had it), the last checkpoint, the loggers closed. The
        trained weights are saved before that evaluation too: an interruption during it loses none of the training."""
        st = self.state
        if not st.history or st.history[-1]["step"] != st.step:
            if self.rank == 0:
                self.save("latest.pt")
            self.evaluate()
        if self.rank == 0:
            self.save("latest.pt")
        self._close_loggers()

    def _close_loggers(self) -> None:
        if self._writer is not None:
            self._writer.close()
        if self._wandb is not None:
            self._wandb.close()

    def _diverged(self, loss: float, gnorm: float) -> str:
        latest = self._step_held("latest.pt")
        kept = (f"{self.out / 'latest.pt'} keeps step {latest}, the last finite state" if latest is not None
                else "no checkpoint was written yet")
        return (f"training diverged at step {self.state.step + 1}: the loss is {loss:.4g}, the gradient norm {gnorm:.4g}: "
                f"not finite. Training stopped before applying this update; {kept}. A run is deterministic, so resuming "
                "diverges again: lower --lr or raise --warmup-steps and train into a new --out, and check the data "
                f"(python datagen/inspect_dataset.py {self.tcfg.data}).")

    def model_loss(self, batch: dict[str, torch.Tensor], noise: FlowNoise) -> tuple[torch.Tensor, dict[str, Any]]:
        """The loss through `self.model`: the policy itself, or its DDP wrapper (Policy.forward is compute_loss)."""
        teachers = {"eval-ema": self.ema, "ema": self.teacher_ema}
        ema = teachers.get(self.pcfg.teacher) if self.pcfg.generator == "cfm" else None
        return self.model(batch, noise, ema.model if ema is not None else None)

    def evaluate(self) -> dict[str, float]:
        if self.rank != 0:
            return {}
        metrics = self.eval_hook(self.ema.model, self.state.epoch)
        if self.rollout_hook is not None:
            metrics = {**metrics, **self.rollout_hook(self.ema.model, self.state.epoch)}
        entry = {"step": self.state.step, "epoch": self.state.epoch, **metrics}
        self.state.history.append(entry)
        if metrics:
            self._log({f"eval/{k}": v for k, v in metrics.items()})
            key = "success_rate" if "success_rate" in metrics else "val_action_mse"
            value = -metrics[key] if key == "success_rate" else metrics[key]
            if value < self.state.best_metric:
                self.state.best_metric = value
                self.save("best.pt")
            try:
                plot_learning_curve(self.out / "metrics.jsonl", self.out / "learning_curve.png",
                                    f"{self.pcfg.policy}/{self.pcfg.preset} on {self.info.task}")
            except OSError as e:
                raise StampError(self._unlogged(str(self.out / "learning_curve.png"), e)) from e
        return metrics
