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
import json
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
    """Every planned run of the study folder `out` by variant, finished or not (an unfinished one is incomplete). A
    results.json or eval.json that is there but unreadable, or holds what its stage never writes, is an error naming
    it: read as missing (study_stages.read_json) or as it is, it would show a broken run as pending or count nonsense."""
    runs: Runs = {v: [] for v in cfg.policies}
    for suite, task in cfg.tasks:
        for variant in cfg.policies:
            for seed in cfg.seeds:
                folder = out / run_dir(suite, task, variant, seed)
                this = {"suite": suite, "policy": cfg.arm(variant)[0], "seed": seed}  # its "task" is the env's id
                r = Run(variant, task, seed)
                for name, stage in (("results.json", "train"), ("eval.json", "eval")):
                    try:
                        if (record := _record(folder / name, this)) is not None:
                            (_read_results if stage == "train" else _read_eval)(record, r)
                    except _BadRecord as e:
                        advice = e.advice or (f"remove it and rerun its {stage} stage "
                                              f"(train/study.py run {out / 'study.toml'} --out {out})")
                        raise StampError(f"{folder / name}: {e}; {advice}") from None
                runs[variant].append(r)
    return runs


class _BadRecord(Exception):
    """What is wrong with a run's record; read_runs adds its path and what to do: `advice` where a rerun of its stage
    would not help, else that rerun."""

    def __init__(self, what: str, advice: str = "") -> None:
        super().__init__(what)
        self.advice = advice


_MISSING = object()


def _record(path: Path, this: dict[str, Any]) -> dict[str, Any] | None:
    """The JSON object in `path`; None where there is no file (its stage has not run yet). One that names another run
    (a suite, policy or seed of its own) is refused: it was copied from elsewhere."""
    try:
        data = json.loads(path.read_bytes())
    except FileNotFoundError:
        return None
    except OSError as e:
        raise _BadRecord(f"cannot be read ({e.strerror or e})") from None
    except ValueError as e:  # also bytes that are not UTF-8
        raise _BadRecord(f"is not valid JSON (cut short?): {e}") from None
    if not isinstance(data, dict):
        raise _BadRecord(f"holds {_show(data)}, not the JSON object its stage writes")
    for key, want in this.items():
        if key in data and data[key] != want:
            raise _BadRecord(f"is the record of {key} {_show(data[key])}, not of this run's {_show(want)}")
    return data


def _read_results(results: dict[str, Any], r: Run) -> None:
    """results.json's held-out MSE curve into `r`: at least one evaluation, at increasing steps, each a finite MSE >= 0."""
    held = _field(results, "held_out", lambda v: isinstance(v, list), "a list of held-out evaluations")
    if not held:  # its dataset has no held-out demos: a rerun measures nothing again
        raise _BadRecord("held_out is [], the run measured no held-out action MSE because its dataset holds no held-out "
                         "demos (mask/valid)", "give the study's [collect] a valid-fraction and episodes that hold one "
                         "out (round(valid-fraction × episodes) ≥ 1, e.g. 0.1 of 10; datagen/collect.py says so when it "
                         "holds none) and run the study into a new --out")
    for i, h in enumerate(held):
        where = f"held_out[{i}]"
        if not isinstance(h, dict):
            raise _BadRecord(f"{where} is {_show(h)}, not an object with step and val_action_mse")
        after = r.curve[-1][0] if r.curve else -1
        step = _field(h, "step", lambda v: _whole(v) and v > after, f"a whole number above {after}", where)
        mse = _field(h, "val_action_mse", lambda v: _number(v) and math.isfinite(v) and v >= 0, "a finite number >= 0", where)
        r.curve.append((step, float(mse)))


def _read_eval(ev: dict[str, Any], r: Run) -> None:
    """eval.json's successes into `r` where the evaluation is complete (a partial one says "complete": false)."""
    if _field(ev, "complete", lambda v: isinstance(v, bool), "true or false"):
        r.episodes = _field(ev, "episodes", lambda v: _whole(v) and v >= 1, "a whole number >= 1")
        r.successes = _field(ev, "successes", lambda v: _whole(v) and 0 <= v <= r.episodes,
                             f"a whole number from 0 to its {r.episodes} episodes")


def _field(obj: dict[str, Any], key: str, ok: Callable[[Any], bool], expected: str, where: str = "") -> Any:
    """obj[key], where `ok` accepts it."""
    name = f"{where}.{key}" if where else key
    if (v := obj.get(key, _MISSING)) is _MISSING:
        raise _BadRecord(f"{name} is missing ({expected} expected)")
    if not ok(v):
        raise _BadRecord(f"{name} is {_show(v)}, not {expected}")
    return v


def _number(v: Any) -> bool:
    return isinstance(v, (int, float)) and not isinstance(v, bool)  # JSON's true is no number


def _whole(v: Any) -> bool:
    return isinstance(v, int) and not isinstance(v, bool)


def _show(v: Any) -> str:
    """A JSON value as the file spells it, cut to a readable length."""
    text = json.dumps(v)
    return text if len(text) <= 40 else text[:37] + "..."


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
    text = tables(runs, cfg, ", ".join(stage_commits(args.out)) or "none finished") + "\n\n" + compute_spent(args.out, cfg)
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
