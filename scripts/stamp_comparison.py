"""STAMP against FlowPolicy and DP3 on MetaWorld tasks the diagnosis never saw (studies/stamp-comparison.toml): the
tables, and the verdict that docs/results/stamp-comparison.md declared before the runs.

  python scripts/stamp_comparison.py runs/study-comparison [--markdown docs/results/stamp-comparison.md] [--figures DIR]

There are two rows of settings. "Own" is each policy at its repository's settings (docs/baselines.md), STAMP at the
defaults the diagnosis chose. "Equal" is the cpu study's: Δt 0.1 for both flow policies. DP3 has no Δt, so its runs
stand in both rows, and so do STAMP's own runs when its own Δt is 0.1 (the study file then has no stamp-equal).
Per row, STAMP is compared with each baseline by pooled final-EMA successes: "below" or "above" beyond two
standard errors of the difference of two rates, else "within noise". A verdict with a run missing is "pending".
The own row decides: STAMP learns at least as fast as its baselines when it is below neither; the equal row is
reported beside it.
"""

from __future__ import annotations

import statistics
from pathlib import Path

from stamp_ms.cli import run_main
from stamp_ms.errors import StampError
from train.study_plan import StudyConfig, parse_argv, plan_stages, run_key
from train.study_rules import Run, Runs, complete, held_out_curves_png, mean_sd, pooled, rule_report_main, success_drop

POLICIES = ("STAMP", "FlowPolicy", "DP3")
OWN, EQUAL = "own settings", "equal settings (the cpu study's Δt 0.1)"
ROWS = {OWN: ("stamp", "flowpolicy", "dp3"), EQUAL: ("stamp-equal", "flowpolicy-equal", "dp3")}
START, END = "<!-- comparison tables: scripts/stamp_comparison.py -->", "<!-- end comparison tables -->"


def stamp_delta_ts(cfg: StudyConfig) -> set[float]:
    """The Δt that the study's own-settings STAMP trains with in each of its stages: its options on top of the model's
    default (a suite's own options may differ)."""
    from train.run import policy_config

    stamp = {"train-" + run_key(suite, task, "stamp", seed) for suite, task in cfg.tasks for seed in cfg.seeds}
    stages = [s for s in plan_stages(cfg, "cpu") if s.id in stamp]
    if not stages:
        raise StampError("the study has no variant named stamp: the comparison's own-settings STAMP (docs/results/stamp-comparison.md)")
    return {policy_config(parse_argv("train", list(s.argv), f"stage {s.id}")).cfm_delta_t for s in stages}


def row_variants(row: str, cfg: StudyConfig) -> dict[str, str]:
    """Policy name -> the study variant that runs it in `row`. Only STAMP's own runs may stand in the equal row, and
    only where their Δt is the equal row's 0.1; a missing flowpolicy-equal stays missing (its verdicts pending)."""
    names = dict(zip(POLICIES, ROWS[row]))
    if row == EQUAL and "stamp-equal" not in cfg.policies:
        if (dts := stamp_delta_ts(cfg)) != {0.1}:
            raise StampError(f"the study has no stamp-equal, but its stamp trains at Δt {', '.join(map(str, sorted(dts)))}, not "
                             "the equal row's 0.1: add a stamp-equal variant with cfm-delta-t = 0.1 (docs/results/stamp-comparison.md)")
        names["STAMP"] = "stamp"
    return names


def verdict(stamp: list[Run], baseline: list[Run]) -> str:
    """below | above | within noise: STAMP's pooled successes against the baseline's; pending while a run is missing."""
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
    k, n = pooled(done)
    return f"{mean_sd([100 * p for p in per_seed], 1)} ({k}/{n})"


def headline(verdicts: list[str]) -> str:
    """The own row's answer to the issue's title: at least as fast as its baselines when below neither."""
    if "below" in verdicts:
        return "no: below " + ("both baselines" if verdicts.count("below") == 2 else "one baseline")
    return "pending" if "pending" in verdicts else "yes: below neither baseline"


def mse_text(runs: list[Run]) -> str:
    mse = [r.mse for r in runs if r.complete]
    return mean_sd(mse, 4) if mse else "–"


def tables(runs: Runs, cfg: StudyConfig, commit: str) -> str:
    tasks = [t for _, t in cfg.tasks]
    lines = [f"Code the finished stages ran at: {commit}. Success: the final EMA weights, in %, mean ± sd over "
             f"{len(cfg.seeds)} seeds (per seed the mean over the tasks), with the pooled episodes. MSE: the final held-out "
             "action MSE, mean ± sd over runs; per task in the second table."]
    for row in ROWS:
        names = row_variants(row, cfg)
        head = " | ".join(tasks)
        lines += ["", f"### {row[0].upper()}{row[1:]}" + ("" if row == OWN else " (reported beside; it decides nothing)"), "",
                  f"| policy (variant) | success, {len(tasks)} tasks | {head} | held-out MSE | runs |",
                  "| --- | --- | " + "--- | " * len(tasks) + "--- | --- |"]
        mse_lines = [f"| policy (variant) | {head} |", ("| --- | " + "--- | " * len(tasks)).rstrip()]
        for policy, v in names.items():
            rs = runs.get(v, [])
            per_task = [[r for r in rs if r.task == t] for t in tasks]
            lines.append(f"| {policy} ({v}) | {percent_over_seeds(rs, cfg.seeds)} | "
                         + " | ".join(percent_over_seeds(t, cfg.seeds) for t in per_task)
                         + f" | {mse_text(rs)} | {sum(r.complete for r in rs)} of {len(rs)} |")
            mse_lines.append(f"| {policy} ({v}) | " + " | ".join(mse_text(t) for t in per_task) + " |")
        verdicts = [verdict(runs.get(names["STAMP"], []), runs.get(names[p], [])) for p in POLICIES[1:]]
        lines += ["", "Held-out MSE per task:", "", *mse_lines, "",
                  " · ".join(f"**STAMP against {p}:** {v}" for p, v in zip(POLICIES[1:], verdicts))]
        if row == OWN:
            lines += ["", f"**STAMP learns at least as fast as its baselines (own settings decide):** {headline(verdicts)}"]
    return "\n".join(lines)


def figures(runs: Runs, cfg: StudyConfig, folder: Path) -> dict[Path, bytes]:
    return {folder / "curves.png": held_out_curves_png(runs, cfg, list(cfg.policies),
                                                       "STAMP, FlowPolicy and DP3 on tasks the diagnosis did not use")}


def main(argv: list[str] | None = None) -> int:
    """The command line, on a folder of the study stamp-comparison only; `argv` lets tests run it in-process (None: sys.argv)."""
    return rule_report_main(__doc__, "stamp-comparison", tables, (START, END), figures, argv=argv)


if __name__ == "__main__":
    run_main(main)
