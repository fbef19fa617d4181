"""What a study's declared decision rule reads, and the two tests it applies.

Per run the rule reads the held-out action-MSE curve (results.json) and the final EMA weights' successes
(eval.json). Two variants are compared by their pooled successes (a difference of two rates beyond two
standard errors) and by their MSE paired over (task, seed): runs with the same task and seed share demos
and initial noise, so the per-pair gap is the fair comparison. The STAMP diagnosis and the comparison on
new tasks (docs/results/stamp-*.md) declare their rules in these terms; the stretch study uses the same
success test. `held_out_curves_png` draws the curves the rules read.
"""

from __future__ import annotations

import argparse
import io
import math
import statistics
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable

from stamp_ms.atomic_files import replace_file, write_failure, write_text_new
from stamp_ms.cli import input_dir, new_file, output_dir, replaceable_file
from stamp_ms.doc_blocks import filled_doc
from stamp_ms.errors import StampError
from stamp_ms.source_version import stage_commits
from train.study_plan import StudyConfig, load_study, plan_stages, run_dir
from train.study_stages import (
    BadRecord,
    evaluation_complete,
    is_number,
    is_whole,
    read_object,
    read_stage_record,
    record_field,
    record_path,
    show,
)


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
                runs[variant].append(read_run(out, cfg, suite, task, variant, seed)[0])
    return runs


RunRecords = tuple[Run, dict[str, Any] | None, dict[str, Any] | None]  # the run, its results.json, its eval.json


def read_run(out: Path, cfg: StudyConfig, suite: str, task: str, variant: str, seed: int,
             read_results: Callable[[dict[str, Any], Run], None] | None = None) -> RunRecords:
    """One planned run of the study folder `out`: the Run (`read_results` reads results.json into it, by default its
    held-out curve; eval.json gives its successes), then results.json and eval.json as read (None: not written yet).
    A record that is there but unreadable, holds what its stage never writes, or names another run (a suite, policy,
    seed or checkpoint of its own: copied from elsewhere) is a StampError naming it, for the rule scripts and
    `study.py report` alike: read as missing it would show a broken run as pending, read as it is count nonsense."""
    rel = run_dir(suite, task, variant, seed)
    this = {"suite": suite, "policy": cfg.arm(variant)[0], "seed": seed}  # its "task" is the env's id
    r = Run(variant, task, seed)
    results = _checked(out, out / rel / "results.json", "train", this, lambda rec: (read_results or _read_results)(rec, r))
    checkpoint = Path(rel) / "latest.pt"
    ev = _checked(out, out / rel / "eval.json", "eval", {**this, "checkpoint": checkpoint},
                  lambda rec: _read_eval(rec, r, checkpoint, seed))
    return r, results, ev


def _checked(out: Path, path: Path, stage: str, this: dict[str, Any],
             read: Callable[[dict[str, Any]], None]) -> dict[str, Any] | None:
    """The record `path` of the run `this`, checked by `read`; None where there is none (its stage has not run yet)."""
    try:
        if (record := _record(path, this)) is not None:
            read(record)
        return record
    except BadRecord as e:
        advice = e.advice or f"remove it and rerun its {stage} stage (train/study.py run {out / 'study.toml'} --out {out})"
        raise StampError(f"{path}: {e}; {advice}") from None


def _record(path: Path, this: dict[str, Any]) -> dict[str, Any] | None:
    """The JSON object in `path` (None: no file), refused where it names another run (a checkpoint path compares as a
    path: ./runs/... is the same file)."""
    data = read_object(path)
    for key, want in this.items():
        if data is not None and key in data and not _same(data[key], want):
            raise BadRecord(f"is the record of {key} {show(data[key], 100)}, not of this run's {show(want, 100)}")
    return data


def _same(value: Any, want: Any) -> bool:
    if isinstance(want, Path):
        return isinstance(value, str) and Path(value) == want
    return value == want


def _read_results(results: dict[str, Any], r: Run) -> None:
    """results.json's held-out MSE curve into `r`: at least one evaluation, at increasing steps, each a finite MSE >= 0."""
    held = record_field(results, "held_out", lambda v: isinstance(v, list), "a list of held-out evaluations")
    if not held:  # its dataset has no held-out demos: a rerun measures nothing again
        raise BadRecord("held_out is [], the run measured no held-out action MSE because its dataset holds no held-out "
                         "demos (mask/valid)", "give the study's [collect] a valid-fraction and episodes that hold one "
                         "out (round(valid-fraction × episodes) ≥ 1, e.g. 0.1 of 10; datagen/collect.py says so when it "
                         "holds none) and run the study into a new --out")
    for i, h in enumerate(held):
        where = f"held_out[{i}]"
        if not isinstance(h, dict):
            raise BadRecord(f"{where} is {show(h)}, not an object with step and val_action_mse")
        after = r.curve[-1][0] if r.curve else -1
        step = record_field(h, "step", lambda v: is_whole(v) and v > after, f"a whole number above {after}", where)
        mse = record_field(h, "val_action_mse", lambda v: is_number(v) and math.isfinite(v) and v >= 0, "a finite number >= 0", where)
        r.curve.append((step, float(mse)))


def _read_eval(ev: dict[str, Any], r: Run, checkpoint: Path, seed: int) -> None:
    """eval.json's successes into `r` where it is a complete evaluation of this run's seed and checkpoint, as `run`
    counts it done (evaluation_complete): a partial one ("complete": false), or one that names neither, is pending."""
    if record_field(ev, "complete", lambda v: isinstance(v, bool), "true or false"):
        episodes = record_field(ev, "episodes", lambda v: is_whole(v) and v >= 1, "a whole number >= 1")
        successes = record_field(ev, "successes", lambda v: is_whole(v) and 0 <= v <= episodes,
                                 f"a whole number from 0 to its {episodes} episodes")
        if evaluation_complete(ev, checkpoint, seed):
            r.episodes, r.successes = episodes, successes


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


def held_out_curves_png(runs: Runs, cfg: StudyConfig, variants: list[str], title: str) -> bytes:
    """Per task, the mean over seeds of each variant's held-out MSE curve (log scale), one panel per task, as PNG bytes:
    a report draws its figures before it writes any output, so that a refused one writes none."""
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
    png = io.BytesIO()
    fig.savefig(png, format="png", dpi=110)
    plt.close(fig)
    return png.getvalue()


def compute_spent(out: Path, cfg: StudyConfig) -> str:
    """What the finished stages cost: CPU hours (each stage's wall time x the CPUs the study file gives it) per stage
    kind, from done/<stage>.json. A stage's earlier failed attempts are not in its record and not counted."""
    hours: dict[str, float] = {}
    wall = 0.0
    for stage in plan_stages(cfg, "cpu"):
        rec = read_stage_record(record_path(stage.id, out)) or {}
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
    """Write `text` to `path` whole, refusing what new_file refuses: a file that exists (it may be a study already
    under way), a folder, a path under a file or in a folder that cannot be written."""
    try:
        new_file.check(path, str(path))
    except argparse.ArgumentTypeError as e:
        raise StampError(str(e)) from None
    try:
        write_text_new(path, text)
    except FileExistsError:  # made since the check
        raise StampError(f"{path} exists and was left as it is: remove it first, or give another path") from None
    except OSError as e:
        raise StampError(write_failure(path, e, "nothing was written there", "run this again")) from e


def read_study(out: Path, name: str) -> StudyConfig:
    """The study of the folder `out`, which must be the study `name` whose rule a script applies: another study's runs
    would read as "pending", or fail on a variant it lacks."""
    study_file = out / "study.toml"
    if not study_file.is_file():
        raise StampError(f"{out} holds no study.toml: give the --out folder of train/study.py run")
    cfg = load_study(study_file)
    if cfg.name != name:
        raise StampError(f"{study_file} holds the study {cfg.name!r}, but this script reads the study {name!r}: give the "
                         f"--out folder of train/study.py run studies/{name}.toml")
    return cfg


def report_parser(doc: str, files: tuple[FileFromRule, ...] = ()) -> argparse.ArgumentParser:
    """A rule's report script's options (`doc`: its docstring); each path is checked while parsing."""
    p = argparse.ArgumentParser(description=doc.split("\n\n")[0], formatter_class=argparse.RawDescriptionHelpFormatter,
                                epilog=doc.split("\n\n", 1)[1])
    p.add_argument("out", type=input_dir, help="the study's folder (train/study.py run ... --out)")
    p.add_argument("--markdown", type=replaceable_file, help="replace the tables between the markers of this doc")
    p.add_argument("--figures", type=output_dir, help="write the figures (PNG) into this folder")
    for f in files:
        p.add_argument("--" + f.flag, type=new_file, metavar="PATH", help=f.help)
    return p


def rule_report_main(doc: str, study: str, tables: Callable[[Runs, StudyConfig, str], str], markers: tuple[str, str],
                     figures: Callable[[Runs, StudyConfig, Path], dict[Path, bytes]], files: tuple[FileFromRule, ...] = (),
                     argv: list[str] | None = None) -> int:
    """The command line of the report script of the study named `study` (`doc`: its docstring): print the tables of a
    study folder, put them between the markers of --markdown, draw the figures (path -> PNG) into --figures, and
    write each of `files`. Every output is made and checked before the first is written: a refused report writes
    nothing."""
    args = report_parser(doc, files).parse_args(argv)
    cfg = read_study(args.out, study)
    runs = read_runs(args.out, cfg)
    spent = compute_spent(args.out, cfg)  # first: a damaged done/ record is named before any other output is made
    text = tables(runs, cfg, ", ".join(stage_commits(args.out)) or "none finished") + "\n\n" + spent
    outputs = {args.markdown: filled_doc(args.markdown, markers, text)} if args.markdown else {}
    new = {path: f.text(runs, cfg) for f in files if (path := getattr(args, f.flag.replace("-", "_"))) is not None}
    for path, png in (figures(runs, cfg, args.figures) if args.figures else {}).items():
        if path.is_dir():
            raise StampError(f"{path} is a folder, so the figure cannot be written there: remove it or give another --figures")
        outputs[path] = png
    print(text)
    for path, data in outputs.items():
        replace_file(path, data)
        print(f"wrote {path}")
    for path, body in new.items():
        write_new_file(path, body)
        print(f"wrote {path}")
    return 0
