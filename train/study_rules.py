"""What a study's declared decision rule reads, and the two tests it applies.

Per run the rule reads the held-out action-MSE curve (results.json) and the final EMA weights' successes
(eval.json). Two variants are compared by their pooled successes (a difference of two rates beyond two
standard errors) and by their MSE paired over (task, seed): runs with the same task and seed share demos
and initial noise, so the per-pair gap is the fair comparison. The STAMP diagnosis and the comparison on
new tasks (docs/results/stamp-*.md) declare their rules in these terms; the stretch study uses the same
success test. `plot_held_out_curves` draws the curves the rules read.
"""

from __future__ import annotations

import argparse
import math
import statistics
import sys
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable

from stamp_ms.atomic_files import write_text_atomic, write_text_new
from stamp_ms.doc_blocks import fill_block
from stamp_ms.errors import StampError
from stamp_ms.source_version import stage_commits
from train.study_plan import StudyConfig, load_study, plan_stages, run_dir
from train.study_stages import read_json, record_path


@dataclass
class Run:
    """One (variant, task, seed) of a study: its held-out curve and final successes, as far as they exist."""

    variant: str
    task: str
    seed: int
    curve: list[tuple[int, float]] = field(default_factory=list)  # (step, held-out MSE)
    successes: int | None = None
    episodes: int = 0

    @property
    def mse(self) -> float | None:
        return self.curve[-1][1] if self.curve else None

    @property
    def complete(self) -> bool:
        return self.mse is not None and self.successes is not None


Runs = dict[str, list[Run]]  # variant -> its runs


def read_runs(out: Path, cfg: StudyConfig) -> Runs:
    """Every planned run of the study folder `out` by variant, finished or not (an unfinished one is incomplete)."""
    runs: Runs = {v: [] for v in cfg.policies}
    for suite, task in cfg.tasks:
        for variant in cfg.policies:
            for seed in cfg.seeds:
                folder = out / run_dir(suite, task, variant, seed)
                r = Run(variant, task, seed)
                r.curve = [(h["step"], h["val_action_mse"]) for h in read_json(folder / "results.json").get("held_out", [])]
                ev = read_json(folder / "eval.json")
                if ev.get("complete"):
                    r.successes, r.episodes = ev["successes"], ev["episodes"]
                runs[variant].append(r)
    return runs


def complete(runs: list[Run]) -> bool:
    """Every run planned for the variant has finished (and there are some): a rule may read it."""
    return bool(runs) and all(r.complete for r in runs)


def mean_sd(values: list[float], digits: int) -> str:
    """'mean ± sd' (sample sd; the mean alone for one value) as the reports print their cells."""
    text = f"{statistics.fmean(values):.{digits}f}"
    return text + (f" ± {statistics.stdev(values):.{digits}f}" if len(values) > 1 else "")


def pooled(runs: list[Run]) -> tuple[int, int]:
    """(successes, episodes) over the finished runs."""
    return sum(r.successes or 0 for r in runs if r.complete), sum(r.episodes for r in runs if r.complete)


def success_drop(a: tuple[int, int], b: tuple[int, int]) -> bool:
    """b's pooled success rate is below a's by more than two standard errors of the difference of two rates."""
    (ka, na), (kb, nb) = a, b
    pa, pb = ka / na, kb / nb
    return pb < pa - 2 * math.sqrt(pa * (1 - pa) / na + pb * (1 - pb) / nb)


def paired_gap(a: list[Run], b: list[Run]) -> tuple[float, float]:
    """Mean and standard error over (task, seed) of MSE(b) - MSE(a)."""
    by_key = {(r.task, r.seed): r.mse for r in a}
    gaps = [r.mse - by_key[(r.task, r.seed)] for r in b]
    return statistics.fmean(gaps), statistics.stdev(gaps) / math.sqrt(len(gaps)) if len(gaps) > 1 else math.inf


def plot_held_out_curves(runs: Runs, cfg: StudyConfig, path: Path, variants: list[str], title: str) -> None:
    """Per task, the mean over seeds of each variant's held-out MSE curve (log scale), one panel per task."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    tasks = [t for _, t in cfg.tasks]
    fig, axes = plt.subplots(1, len(tasks), figsize=(5 * len(tasks), 4), squeeze=False)
    for ax, task in zip(axes[0], tasks):
        for v in variants:
            curves = [r.curve for r in runs.get(v, []) if r.task == task and r.curve]
            if not curves:
                continue
            steps = [s for s, _ in curves[0]]
            mean = [statistics.fmean(c[i][1] for c in curves if len(c) > i) for i in range(len(steps))]
            ax.plot(steps, mean, marker="o", ms=3, label=v)
        ax.set(title=task, xlabel="optimiser step", ylabel="held-out action MSE (mean over seeds)", yscale="log")
        ax.grid(alpha=0.3)
    axes[0][0].legend(fontsize=7)
    fig.suptitle(title)
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=110)
    plt.close(fig)


def compute_spent(out: Path, cfg: StudyConfig) -> str:
    """What the finished stages cost: CPU hours (each stage's wall time x the CPUs the study file gives it) per stage
    kind, from done/<stage>.json. A stage's earlier failed attempts are not in its record and not counted."""
    hours: dict[str, float] = {}
    wall = 0.0
    for stage in plan_stages(cfg, "cpu"):
        rec = read_json(record_path(stage.id, out))
        if "wall_s" in rec:
            hours[stage.kind] = hours.get(stage.kind, 0.0) + rec["wall_s"] * stage.num_cpus / 3600
            wall += rec["wall_s"]
    if not hours:
        return "Compute: no stage finished yet."
    kinds = ", ".join(f"{kind} {h:.1f}" for kind, h in hours.items())
    return (f"Compute: {sum(hours.values()):.1f} CPU hours over the finished stages ({kinds}); their wall times add up to "
            f"{wall / 3600:.1f} h.")


@dataclass(frozen=True)
class FileFromRule:
    """An extra output of a rule's report script: `--<flag> PATH` writes `text(runs, cfg)` to a new file (a study file
    that the rule's outcome decides). `text` raises StampError while the rule has not decided."""

    flag: str
    help: str
    text: Callable[[Runs, StudyConfig], str]


def write_new_file(path: Path, text: str) -> None:
    """Write `text` to `path` whole, refusing a file that exists (it may be a study already under way)."""
    try:
        write_text_new(path, text)
    except FileExistsError:
        raise StampError(f"{path} exists and was left as it is: remove it first, or give another path") from None


def rule_report_main(doc: str, tables: Callable[[Runs, StudyConfig, str], str], markers: tuple[str, str],
                     figures: Callable[[Runs, StudyConfig, Path], list[Path]], files: tuple[FileFromRule, ...] = ()) -> int:
    """The command line of a rule's report script (`doc`: its docstring): print the tables of a study folder, put
    them between the markers of --markdown, draw the figures into --figures, and write each of `files`."""
    p = argparse.ArgumentParser(description=doc.split("\n\n")[0], formatter_class=argparse.RawDescriptionHelpFormatter,
                                epilog=doc.split("\n\n", 1)[1])
    p.add_argument("out", type=Path, help="the study's folder (train/study.py run ... --out)")
    p.add_argument("--markdown", type=Path, help="replace the tables between the markers of this doc")
    p.add_argument("--figures", type=Path, help="write the figures (PNG) into this folder")
    for f in files:
        p.add_argument("--" + f.flag, type=Path, metavar="PATH", help=f.help)
    args = p.parse_args()
    study_file = args.out / "study.toml"
    if not study_file.is_file():
        print(f"error: {args.out} holds no study.toml: give the --out folder of train/study.py run", file=sys.stderr)
        return 2
    cfg = load_study(study_file)
    runs = read_runs(args.out, cfg)
    text = tables(runs, cfg, ", ".join(stage_commits(args.out)) or "none finished") + "\n\n" + compute_spent(args.out, cfg)
    print(text)
    if args.figures:
        print("wrote " + ", ".join(str(f) for f in figures(runs, cfg, args.figures)))
    if args.markdown:
        filled = fill_block(args.markdown.read_text(), *markers, text)
        if filled is None:
            print(f"error: {args.markdown} lacks the markers {markers[0]} ... {markers[1]}", file=sys.stderr)
            return 2
        write_text_atomic(args.markdown, filled)
        print(f"wrote {args.markdown}")
    for f in files:
        if (path := getattr(args, f.flag.replace("-", "_"))) is not None:
            write_new_file(path, f.text(runs, cfg))
            print(f"wrote {path}")
    return 0
