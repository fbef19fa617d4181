"""STAMP against FlowPolicy and DP3 on MetaWorld tasks the diagnosis never saw (studies/stamp-comparison.toml): the
tables, and the verdict that docs/results/stamp-comparison.md declared before the runs.

  python scripts/stamp_comparison.py runs/study-comparison [--markdown docs/results/stamp-comparison.md] [--figures DIR]

There are two rows of settings. "Own" is each policy at its repository's settings (docs/baselines.md), STAMP at the
defaults the diagnosis chose. "Equal" is the cpu study's: Δt 0.1 for both flow policies. DP3 has no Δt, so its runs
stand in both rows, and so do STAMP's own runs when its own Δt is 0.1 (the study file then has no stamp-equal).
Per row, STAMP is compared with each baseline by pooled final-EMA successes: "below" or "above" beyond two
standard errors of the difference of two rates, else "within noise". A verdict with a run missing is "pending".
"""

from __future__ import annotations

import statistics
import sys
from pathlib import Path

from train.study_plan import StudyConfig
from train.study_rules import Run, complete, plot_held_out_curves, pooled, rule_report_main, success_drop

POLICIES = ("STAMP", "FlowPolicy", "DP3")
ROWS = {"own settings": ("stamp", "flowpolicy", "dp3"),
        "equal settings (the cpu study's Δt 0.1)": ("stamp-equal", "flowpolicy-equal", "dp3")}
START, END = "<!-- comparison tables: scripts/stamp_comparison.py -->", "<!-- end comparison tables -->"


def row_variants(row: str, cfg: StudyConfig) -> dict[str, str]:
    """Policy name -> the study variant that runs it in `row`; an '-equal' variant the study lacks is the own one."""
    return {p: v if v in cfg.policies else v.removesuffix("-equal") for p, v in zip(POLICIES, ROWS[row])}


def verdict(stamp: list[Run], baseline: list[Run]) -> str:
    if not (complete(stamp) and complete(baseline)):
        return "pending"
    s, b = pooled(stamp), pooled(baseline)
    return "below" if success_drop(b, s) else "above" if success_drop(s, b) else "within noise"


def percent_over_seeds(runs: list[Run], seeds: list[int]) -> str:
    """Mean ± sd over seeds of the success rate in %: per seed the mean over the runs' tasks."""
    done = [r for r in runs if r.complete]
    if not done:
        return "–"
    per_seed = [statistics.fmean(r.successes / r.episodes for r in done if r.seed == s) for s in seeds
                if any(r.seed == s for r in done)]
    text = f"{100 * statistics.fmean(per_seed):.1f}" + (f" ± {100 * statistics.stdev(per_seed):.1f}" if len(per_seed) > 1 else "")
    k, n = pooled(done)
    return f"{text} ({k}/{n})"


def mse_text(runs: list[Run]) -> str:
    mse = [r.mse for r in runs if r.complete]
    return (f"{statistics.fmean(mse):.4f}" + (f" ± {statistics.stdev(mse):.4f}" if len(mse) > 1 else "")) if mse else "–"


def tables(runs: dict[str, list[Run]], cfg: StudyConfig, commit: str) -> str:
    tasks = [t for _, t in cfg.tasks]
    lines = [f"Code the finished stages ran at: {commit}. Success: the final EMA weights, in %, mean ± sd over "
             f"{len(cfg.seeds)} seeds (per seed the mean over the tasks), with the pooled episodes. MSE: the final held-out "
             "action MSE, mean ± sd over runs."]
    for row in ROWS:
        names = row_variants(row, cfg)
        lines += ["", f"### {row[0].upper()}{row[1:]}", "",
                  f"| policy (variant) | success, {len(tasks)} tasks | " + " | ".join(tasks) + " | held-out MSE | runs |",
                  "| --- | --- | " + "--- | " * len(tasks) + "--- | --- |"]
        for policy, v in names.items():
            rs = runs.get(v, [])
            per_task = [percent_over_seeds([r for r in rs if r.task == t], cfg.seeds) for t in tasks]
            lines.append(f"| {policy} ({v}) | {percent_over_seeds(rs, cfg.seeds)} | " + " | ".join(per_task)
                         + f" | {mse_text(rs)} | {sum(r.complete for r in rs)} of {len(rs)} |")
        stamp = runs.get(names["STAMP"], [])
        lines += ["", " · ".join(f"**STAMP against {p}:** {verdict(stamp, runs.get(names[p], []))}" for p in POLICIES[1:])]
    return "\n".join(lines)


def figures(runs: dict[str, list[Run]], cfg: StudyConfig, folder: Path) -> list[Path]:
    plot_held_out_curves(runs, cfg, folder / "curves.png", list(cfg.policies), "STAMP, FlowPolicy and DP3 on tasks the diagnosis did not use")
    return [folder / "curves.png"]


if __name__ == "__main__":
    sys.exit(rule_report_main(__doc__, tables, (START, END), figures))
