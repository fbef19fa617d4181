"""The paper's Table I from what a study's runs measured, with the published numbers beside ours.

Per run it reads results.json (the paper-style number: mean of the best 5 rollout evaluations during
training) and eval.json (the final EMA weights on fresh episodes). Per task and per group it gives
mean ± std over seeds, in percent, with the episode counts; a group's number per seed is the mean over
its tasks, so a group with a missing or failed cell says so instead of averaging what is there.
"""

from __future__ import annotations

import csv
import io
import statistics
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from stamp_ms.errors import StampError
from stamp_ms.source_version import stage_commits
from train.study_plan import ALL_GROUPS, StudyConfig, chart_file, load_study, run_key
from train.study_rules import compute_spent, read_run
from train.study_stages import BadRecord, is_number, is_whole, read_object, record_field

# Table I of the STAMP paper (../shared/seeds/000_de6f605976022463.txt), success rate in %, mean ± std over seeds.
# MetaWorld by the FlowPolicy grouping (Easy 21, Medium 4, Hard 4, Very hard 5); Adroit per task; "all" = Average.
PAPER_TABLE_I = {
    "dp3": {"metaworld easy": (87.3, 2.2), "metaworld medium": (44.5, 8.7), "metaworld hard": (32.7, 7.7),
            "metaworld very hard": (39.4, 9.0), "adroit/hammer": (100, 0), "adroit/door": (56, 5), "adroit/pen": (46, 10),
            "all": (68.7, 4.7)},
    "flowpolicy": {"metaworld easy": (90.2, 2.8), "metaworld medium": (47.5, 7.7), "metaworld hard": (37.2, 7.2),
                   "metaworld very hard": (36.6, 7.6), "adroit/hammer": (100, 0), "adroit/door": (58, 5), "adroit/pen": (53, 12),
                   "all": (70.0, 4.7)},
    "stamp": {"metaworld easy": (92.3, 2.6), "metaworld medium": (46.8, 6.5), "metaworld hard": (38.7, 7.6),
              "metaworld very hard": (36.5, 9.1), "adroit/hammer": (100, 0), "adroit/door": (62, 7), "adroit/pen": (53, 10),
              "all": (72.4, 4.7)},
}
PAPER_TASKS = {"metaworld easy": 21, "metaworld medium": 4, "metaworld hard": 4, "metaworld very hard": 5, "all": 37}
PAPER_NOTE = ("Table I of the STAMP paper, under its own protocol (3,000 epochs, 3 seeds), not this study's budget; its ± is "
              "its own (ours: the std over seeds of the mean over a row's tasks). Its Average is the mean over its 37 tasks: "
              "STAMP's 72.4 and DP3's 68.7 follow from its columns, FlowPolicy's 70.0 does not (its columns give 71.0)")
METRICS = {"paper_style": "paper-style (best-5 mean)", "final_ema": "final EMA"}


@dataclass
class Cell:
    """One (task, policy, seed) run: its two numbers in [0, 1], or why it has none."""

    group: str
    suite: str
    task: str
    policy: str
    seed: int
    paper_style: float | None = None
    best: int = 0  # the paper-style number averages the best `best` of `evaluations` rollout evaluations
    evaluations: int = 0
    episodes_per_evaluation: int = 0
    final_ema: float | None = None
    final_episodes: int = 0
    problem: str = ""  # failed / blocked / changed / missing, with the reason

    def value(self, metric: str) -> float | None:
        """A number only where the run is complete and current (an old number of a changed run is not one)."""
        return None if self.problem else getattr(self, metric)


def read_cells(out: Path, cfg: StudyConfig) -> list[Cell]:
    """Every planned run's cell. Its records are read with the rule scripts' checks (study_rules.read_run): a damaged
    one is a StampError naming it, and an eval.json counts only when it is complete for this run's seed and checkpoint,
    as `run` takes it (one copied from another run's folder would be a silent wrong number)."""
    status = read_status(out)
    cells = []
    for g in cfg.groups:
        for task in g.tasks:
            for policy in cfg.policies:
                for seed in cfg.seeds:
                    c = Cell(g.name, g.suite, task, policy, seed)
                    for kind in ("train", "eval"):
                        s = status.get(f"{kind}-{run_key(g.suite, task, policy, seed)}", {})
                        if s.get("status") in ("failed", "blocked", "changed") and not c.problem:
                            c.problem = f"{s['status']}: {kind} ({s.get('reason', '')}{'; log ' + s['log'] if s.get('log') else ''})"
                    run, results, ev = read_run(out, cfg, g.suite, task, policy, seed, lambda rec, _: _read_paper_style(rec, c))
                    if run.successes is not None:  # a complete evaluation of this run's seed and checkpoint
                        c.final_ema, c.final_episodes = run.successes / run.episodes, run.episodes
                    if not c.problem and (results is None or c.final_ema is None):  # no rollouts in training: no paper-style number
                        c.problem = "missing: " + ("not trained" if results is None else "no final evaluation" if ev is None else
                                                   "eval.json is not a complete evaluation of this run's seed and latest.pt")
                    cells.append(c)
    return cells


def _read_paper_style(results: dict[str, Any], c: Cell) -> None:
    """results.json's paper-style number into `c`, where training ran rollouts (without, it has none)."""
    if "paper_style" not in results:
        return
    ps = record_field(results, "paper_style", lambda v: isinstance(v, dict), "an object")
    c.paper_style = float(record_field(ps, "success_rate", lambda v: is_number(v) and 0 <= v <= 1, "a number from 0 to 1",
                                       "paper_style"))
    c.best = len(record_field(ps, "best", lambda v: isinstance(v, list) and v, "a list of the best evaluations", "paper_style"))
    c.evaluations = record_field(ps, "evaluations", lambda v: is_whole(v) and v >= c.best, f"a whole number >= {c.best}",
                                 "paper_style") if "evaluations" in ps else c.best
    c.episodes_per_evaluation = record_field(ps, "episodes_per_evaluation", lambda v: is_whole(v) and v >= 1,
                                             "a whole number >= 1", "paper_style")


def read_status(out: Path) -> dict[str, dict[str, Any]]:
    """study_status.json's stages (what the last `run` saw of each: failed, blocked, changed, with why); {} where there is
    none. A damaged one is a StampError naming it, not a traceback: `run` writes it again."""
    path = out / "study_status.json"
    try:
        status = read_object(path) or {"stages": {}}
        stages = record_field(status, "stages", lambda v: isinstance(v, dict), "an object of stages")
        for sid, s in stages.items():
            record_field(stages, sid, lambda v: isinstance(v, dict), "an object", "stages")
            for key in ("status", "reason", "log"):
                if key in s:
                    record_field(s, key, lambda v: isinstance(v, str), "a string", f"stages.{sid}")
    except BadRecord as e:
        raise StampError(f"{path} is damaged ({e}); delete it: the next train/study.py run {out / 'study.toml'} --out {out} "
                         "writes it again") from None
    return stages


def seed_means(cells: list[Cell], metric: str) -> list[float] | None:
    """Per seed, the mean over the cells' tasks; None if any cell has no number (never an average over holes)."""
    values = [c.value(metric) for c in cells]
    if not cells or any(v is None for v in values):
        return None
    return [statistics.fmean(c.value(metric) for c in cells if c.seed == s) for s in sorted({c.seed for c in cells})]


def mean_std(values: list[float]) -> tuple[float, float | None]:
    """In percent; no std from a single value."""
    return 100 * statistics.fmean(values), 100 * statistics.stdev(values) if len(values) > 1 else None


def cell_text(cells: list[Cell], metric: str) -> str:
    per_seed = seed_means(cells, metric)
    if per_seed is None and cells and all(not c.problem and not c.evaluations for c in cells) and metric == "paper_style":
        return "— (no rollouts in training)"  # a study that measures held-out error while training (stamp-diagnosis.toml)
    if per_seed is None:
        return f"incomplete ({sum(c.value(metric) is None for c in cells)} of {len(cells)} runs without a number)"
    m, sd = mean_std(per_seed)
    return f"{m:.1f}" + (f" ± {sd:.1f}" if sd is not None else "")


def episodes_text(cells: list[Cell]) -> str:
    """The episode counts behind a row's numbers (every run of a study has the same)."""
    d = next((c for c in cells if not c.problem), None)
    return f"best {d.best} of {d.evaluations} × {d.episodes_per_evaluation} in training; {d.final_episodes} final" if d else ""


def paper_entry(policy: str, key: str) -> tuple[float, float] | None:
    return PAPER_TABLE_I.get(policy, {}).get(key.lower())


def paper_text(policy: str, key: str, n_tasks: int) -> str:
    """The published number; where the row covers only part of the paper's group, says over how many tasks it is."""
    v = paper_entry(policy, key)
    if v is None:
        return "—"
    total = PAPER_TASKS.get(key.lower())
    return f"{v[0]:g} ± {v[1]:g}" + (f" (its {total} tasks)" if total and total != n_tasks else "")


def render(cfg: StudyConfig, cells: list[Cell], compute: str = "") -> tuple[str, str]:
    """Markdown (group table, task table, runs without a number) and CSV (a row per task and per group)."""
    md = [f"## {cfg.name}: success rate (%), mean ± std over seeds", "", cfg.description.strip(), "",
          f"Budget: {cfg.budget.strip() or 'as in the study file'}", "", *([compute, ""] if compute else []),
          f"The paper column: {PAPER_NOTE}.", "",
          "| group | policy | tasks × seeds | " + " | ".join(METRICS.values()) + " | episodes per run | paper |",
          "| --- | --- | --- | --- | --- | --- | --- |"]
    rows = io.StringIO()
    w = csv.writer(rows, lineterminator="\n")
    w.writerow(["level", "group", "suite", "task", "policy", "tasks", "seeds", "runs_with_numbers", "paper_style_mean", "paper_style_std",
                "final_ema_mean", "final_ema_std", "best_of", "evaluations", "episodes_per_evaluation", "final_episodes",
                "paper_mean", "paper_std", "problems"])

    def csv_row(level: str, group: str, suite: str, task: str, policy: str, cs: list[Cell], paper: tuple[float, float] | None) -> None:
        stats = []
        for m in METRICS:
            values = [c.value(m) for c in cs]
            per = seed_means(cs, m) if level == "group" else (values if all(v is not None for v in values) else None)
            mean, sd = mean_std(per) if per else ("", "")
            stats += [round(mean, 2) if per else "", round(sd, 2) if sd not in ("", None) else ""]
        d = next((c for c in cs if not c.problem), None)
        w.writerow([level, group, suite, task, policy, len({c.task for c in cs}), len({c.seed for c in cs}),
                    sum(not c.problem for c in cs), *stats, *([d.best, d.evaluations, d.episodes_per_evaluation, d.final_episodes]
                                                              if d else ["", "", "", ""]),
                    *(paper if paper else ("", "")), "; ".join(f"{c.task} seed {c.seed} {c.problem}" for c in cs if c.problem)])

    groups = [(g.name, g.suite, [c for c in cells if c.group == g.name]) for g in cfg.groups]
    if len(groups) > 1:
        groups.append((ALL_GROUPS, "", cells))
    for name, suite, gc in groups:
        n_tasks = len({(c.suite, c.task) for c in gc})
        for policy in cfg.policies:
            pc = [c for c in gc if c.policy == policy]
            md.append(f"| {name} | {policy} | {n_tasks} × {len(cfg.seeds)} | " + " | ".join(cell_text(pc, m) for m in METRICS)
                      + f" | {episodes_text(pc)} | {paper_text(policy, name, n_tasks)} |")
            csv_row("group", name, suite, "", policy, pc, paper_entry(policy, name))
    md += ["", "| group | task | policy | runs | " + " | ".join(METRICS.values()) + " | episodes per run | paper |",
           "| --- | --- | --- | --- | --- | --- | --- | --- |"]
    for g in cfg.groups:
        for task in g.tasks:
            for policy in cfg.policies:
                tc = [c for c in cells if c.group == g.name and c.task == task and c.policy == policy]
                problems = "; ".join(f"seed {c.seed} {c.problem}" for c in tc if c.problem)
                cols = [cell_text(tc, m) for m in METRICS] if not problems else [problems, ""]
                md.append(f"| {g.name} | {task} | {policy} | {sum(not c.problem for c in tc)} of {len(tc)} | {cols[0]} | {cols[1]} | "
                          f"{episodes_text(tc)} | {paper_text(policy, f'{g.suite}/{task}', 1)} |")
                csv_row("task", g.name, g.suite, task, policy, tc, paper_entry(policy, f"{g.suite}/{task}"))
    problems = [c for c in cells if c.problem]
    if problems:
        md += ["", f"**{len(problems)} of {len(cells)} runs have no number:**", ""]
        md += [f"- {c.suite}/{c.task} {c.policy} seed {c.seed}: {c.problem}" for c in problems]
    return "\n".join(md) + "\n", rows.getvalue()


def bar_charts(cfg: StudyConfig, cells: list[Cell], folder: Path) -> list[Path]:
    """One PNG per group: ours (both numbers, std over seeds as error bars) beside the paper's, per policy."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from stamp_ms.atomic_files import atomic_path

    paths = []
    for g in cfg.groups:
        fig, ax = plt.subplots(figsize=(1.8 + 1.6 * len(cfg.policies), 3.8))
        width = 0.27
        for i, policy in enumerate(cfg.policies):
            pc = [c for c in cells if c.group == g.name and c.policy == policy]
            for j, metric in enumerate(METRICS):
                per_seed = seed_means(pc, metric)
                if per_seed:
                    mean, sd = mean_std(per_seed)
                    ax.bar(i + (j - 1) * width, mean, width, yerr=sd or 0, capsize=3, color=f"C{j}",
                           label=METRICS[metric] if i == 0 else None)
                else:
                    ax.text(i + (j - 1) * width, 2, "n/a", ha="center", rotation=90, fontsize=8)
            pv = paper_entry(policy, g.name)
            if pv:
                total = PAPER_TASKS.get(g.name.lower(), len(g.tasks))
                label = f"paper (its budget{f', its {total} tasks' if total != len(g.tasks) else ''})"
                ax.bar(i + width, pv[0], width, yerr=pv[1], capsize=3, color="0.7", label=label if i == 0 else None)
        ax.set_xticks(range(len(cfg.policies)), cfg.policies)
        ax.set_ylim(0, 105)
        ax.set_ylabel("success rate (%)")
        n_t, n_s = len(g.tasks), len(cfg.seeds)
        ax.set_title(f"{cfg.name}: {g.name} ({n_t} task{'s' * (n_t > 1)}, {n_s} seed{'s' * (n_s > 1)})", fontsize=9)
        if ax.get_legend_handles_labels()[0]:
            ax.legend(fontsize=7, loc="upper center", bbox_to_anchor=(0.5, -0.1), ncol=3, frameon=False)
        fig.tight_layout()
        path = folder / chart_file(g.name)
        with atomic_path(path) as tmp:
            fig.savefig(tmp, dpi=110)
        plt.close(fig)
        paths.append(path)
    return paths


def write_report(out: Path, folder: Path | None = None) -> tuple[str, list[Path]]:
    """Tabulate the study in `out` into `folder` (default OUT/report): table.md, table.csv, one PNG per group."""
    from stamp_ms.atomic_files import write_text_atomic

    cfg = load_study(out / "study.toml")
    cells = read_cells(out, cfg)
    spent = compute_spent(out, cfg)  # first: a damaged done/ record is named before any other output is made
    commits = stage_commits(out)
    md, rows = render(cfg, cells, spent + (f" Code: {', '.join(commits)}." if commits else ""))
    folder = folder or out / "report"
    folder.mkdir(parents=True, exist_ok=True)
    files = [write_text_atomic(folder / "table.md", md), write_text_atomic(folder / "table.csv", rows)]
    return md, files + bar_charts(cfg, cells, folder)
