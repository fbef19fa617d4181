"""The STAMP diagnosis (studies/stamp-diagnosis.toml): its tables, learning curves and the decision rule, applied.

  python scripts/stamp_diagnosis.py runs/study-diagnosis [--markdown docs/results/stamp-diagnosis.md] [--figures DIR]
      [--comparison-study studies/stamp-comparison.toml]

Reads each run of the study's folder (results.json: the held-out action MSE after epochs 2, 4, ..., 10;
eval.json: the final EMA weights' successes) and applies the rule that docs/results/stamp-diagnosis.md
declared before the runs: the check that STAMP's code path reproduces FlowPolicy, the first ladder rung
that drops, and the teacher / Δt and time-index winners. A verdict whose runs are not all finished is
"pending", never drawn from part of them. With --markdown the tables replace the text between the
doc's markers; --figures writes the learning curves (PNG). Once rules 2-4 (the ones that set defaults) have chosen
and rule 0 holds, --comparison-study writes the comparison's study file (docs/results/stamp-comparison.md) with
STAMP at the chosen options; pending ladder verdicts (rule 1) change no default and do not hold it back.
"""

from __future__ import annotations

import json
import re
import statistics
from pathlib import Path
from typing import Any

from stamp_ms.cli import run_main
from stamp_ms.errors import StampError
from train.study_plan import StudyConfig, options_for
from train.study_rules import (
    FileFromRule,
    Run,
    Runs,
    complete,
    held_out_curves_png,
    mean_sd,
    paired_gap,
    pooled,
    rule_report_main,
    success_drop,
)

COMPARISON_GROUPS = (("MetaWorld Easy", ("button-press-wall", "dial-turn", "door-close")), ("MetaWorld Medium", ("coffee-pull",)))
LADDER = ["r00-flowpolicy", "r01-stamp-path", "r02-teacher", "r03-condition", "r04-horizon", "r05-history", "r06-points",
          "r07-time", "r08-pyramid", "r09-gates", "r10-prior", "r11-inpaint"]
TEACHERS = {"r11-inpaint": ("eval-ema", 0.1), "t-ema-dt0.1": ("ema", 0.1), "t-online-dt0.1": ("online", 0.1),
            "t-stopgrad-dt0.1": ("stopgrad", 0.1), "t-evalema-dt0.01": ("eval-ema", 0.01), "t-ema-dt0.01": ("ema", 0.01),
            "t-online-dt0.01": ("online", 0.01), "t-stopgrad-dt0.01": ("stopgrad", 0.01)}
TODAY_TEACHER = "t-evalema-dt0.01"  # STAMP's default before the study: the evaluation EMA at the spec's Δt 0.01
TIMES = {"t-online-dt0.1": "absolute", "time-window": "window", "time-none": "none"}
TODAY_TIME = "t-online-dt0.1"
RELATIVE_MSE_DROP = 0.10  # a held-out MSE rise counts only beyond 2 se and 10 % of the rung before
VOID = "void: r01 does not reproduce r00 (rule 0)"
START, END = "<!-- diagnosis tables: scripts/stamp_diagnosis.py -->", "<!-- end diagnosis tables -->"


def mse_drop(a: list[Run], b: list[Run]) -> bool:
    gap, se = paired_gap(a, b)
    return gap > 2 * se and gap > RELATIVE_MSE_DROP * statistics.fmean(r.mse for r in a)


def shared_code_check(runs: Runs) -> str:
    """r01 (FlowPolicy written out on the stamp policy) must give r00's numbers: the same MSE curve and successes."""
    a, b = runs.get("r00-flowpolicy", []), runs.get("r01-stamp-path", [])
    if not (complete(a) and complete(b)):
        return "pending"
    same = all(ra.successes == rb.successes and len(ra.curve) == len(rb.curve)
               and all(abs(x[1] - y[1]) <= 1e-6 * max(1.0, abs(x[1])) for x, y in zip(ra.curve, rb.curve)) for ra, rb in zip(a, b))
    return "reproduced" if same else "DIFFERS: the stamp code path does not reproduce FlowPolicy; no other verdict holds"


def ladder_verdicts(runs: Runs) -> list[tuple[str, str]]:
    """Per rung from r02 on: 'drops' (success or MSE, against the rung before), 'same', or 'pending'."""
    out = []
    for before, rung in zip(LADDER[1:], LADDER[2:]):
        a, b = runs.get(before, []), runs.get(rung, [])
        if not (complete(a) and complete(b)):
            out.append((rung, "pending"))
            continue
        why = [w for w, dropped in (("success", success_drop(pooled(a), pooled(b))), ("held-out MSE", mse_drop(a, b))) if dropped]
        out.append((rung, f"drops ({' and '.join(why)})" if why else "same"))
    return out


def winner(runs: Runs, candidates: list[str], today: str) -> tuple[str, str]:
    """(the chosen candidate, why): the tie set is every candidate whose pooled success is not below the best one's by
    more than 2 se; the winner is the tie set's lowest mean held-out MSE; today's default stays if it is in the tie
    set and its paired MSE gap to the winner is within 2 se."""
    if not all(complete(runs.get(c, [])) for c in candidates):
        return "pending", f"{sum(complete(runs.get(c, [])) for c in candidates)} of {len(candidates)} candidates finished"
    best = max(candidates, key=lambda c: pooled(runs[c])[0] / pooled(runs[c])[1])
    ties = [c for c in candidates if not success_drop(pooled(runs[best]), pooled(runs[c]))]
    win = min(ties, key=lambda c: statistics.fmean(r.mse for r in runs[c]))
    if today in ties and win != today:
        gap, se = paired_gap(runs[win], runs[today])
        if gap <= 2 * se:
            return today, f"today's default is in the tie set {ties} and within 2 se of {win} in MSE ({gap:+.4f} ± {se:.4f})"
    return win, f"tie set on success {ties}; lowest mean held-out MSE in it"


def cell(runs: list[Run]) -> tuple[str, str, str]:
    done = [r for r in runs if r.complete]
    if not done:
        return "not run", "", ""
    mse = [r.mse for r in done]
    k, n = pooled(done)
    return (mean_sd(mse, 4),
            f"{k}/{n} ({100 * k / n:.0f} %)", f"{len(done)} of {len(runs)}")


def per_task(runs: list[Run], tasks: list[str]) -> str:
    parts = []
    for t in tasks:
        rs = [r for r in runs if r.task == t and r.complete]
        parts.append(f"{sum(r.successes for r in rs)}/{sum(r.episodes for r in rs)}" if rs else "–")
    return " · ".join(parts)


def tables(runs: Runs, cfg: StudyConfig, commit: str) -> str:
    tasks = [t for _, t in cfg.tasks]
    verdicts = dict(ladder_verdicts(runs))
    shared = shared_code_check(runs)
    void = shared.startswith("DIFFERS")  # rule 0: no other verdict holds
    lines = [f"Code the finished stages ran at: {commit}. Per variant: {len(tasks)} tasks × {len(cfg.seeds)} seeds; MSE is the "
             "final held-out action MSE (mean ± sd over runs), success the final EMA weights' pooled episodes.", "",
             f"**Shared code (r01 = r00):** {shared}", "",
             f"| rung | held-out MSE | success | per task ({', '.join(tasks)}) | runs | against the rung before |",
             "| --- | --- | --- | --- | --- | --- |"]
    for rung in LADDER:
        mse, succ, n = cell(runs.get(rung, []))
        lines.append(f"| {rung} | {mse} | {succ} | {per_task(runs.get(rung, []), tasks)} | {n} | {'void' if void and rung in verdicts else verdicts.get(rung, '')} |")
    order = ladder_verdicts(runs)
    first = next((i for i, (_, v) in enumerate(order) if v.startswith("drops")), None)
    pending_before = any(v == "pending" for _, v in order[:first])  # all rungs when none drops
    if first is None:
        found = "none yet (rungs pending)" if pending_before else "none"
    else:
        found = order[first][0] + (" so far: a rung before it is pending" if pending_before else "")
    lines += ["", f"**First rung that drops:** {VOID if void else found}"]
    for title, grid, today, label in (("Teacher and Δt (STAMP r11 otherwise)", TEACHERS, TODAY_TEACHER, lambda v: "%s, Δt %g" % TEACHERS[v]),
                                      ("Time index (online teacher, Δt 0.1)", TIMES, TODAY_TIME, lambda v: TIMES[v])):
        choice, why = winner(runs, list(grid), today)
        lines += ["", f"### {title}", "", "| variant | setting | held-out MSE | success | per task | runs |", "| --- | --- | --- | --- | --- | --- |"]
        for v in grid:
            mse, succ, n = cell(runs.get(v, []))
            lines.append(f"| {v}{' (the default when the study ran)' if v == today else ''} | {label(v)} | {mse} | {succ} | {per_task(runs.get(v, []), tasks)} | {n} |")
        chosen = VOID if void else f"{choice if choice == 'pending' else label(choice)} ({why})"
        lines += ["", f"**Rule's choice:** {chosen}"]
    inpaint = verdicts.get("r11-inpaint", "pending")
    lines += ["", "**Inpainting:** " + (VOID if void else f"r11 against r10 {inpaint}: " + (
        "pending" if inpaint == "pending" else "the default becomes 0" if inpaint.startswith("drops") else "the default 0.25 stays"))]
    return "\n".join(lines)


def figures(runs: Runs, cfg: StudyConfig, folder: Path) -> dict[Path, bytes]:
    return {folder / "ladder.png": held_out_curves_png(runs, cfg, LADDER, "STAMP diagnosis: the ladder from FlowPolicy (r00) to STAMP (r11)"),
            folder / "teacher.png": held_out_curves_png(runs, cfg, list(TEACHERS) + list(TIMES)[1:], "STAMP: teacher, Δt and time index")}


def variant_options(cfg: StudyConfig, variant: str) -> dict[str, Any]:
    """The train options a diagnosis variant's MetaWorld stages get: [train], its policy's and the suite's sub-tables,
    then the variant's own."""
    policy, extra = cfg.arm(variant)
    return options_for(cfg.train, "train", "metaworld", policy, extra=extra)


def rule_choices(runs: Runs) -> tuple[str, str, str]:
    """(the teacher rule's variant, the time rule's variant, r11's ladder verdict): what rules 2-4 read off. Refused
    while rule 0 fails or a rule is pending."""
    if (shared := shared_code_check(runs)) == "pending":
        raise StampError("the diagnosis has not chosen: rule 0 (r01 = r00) is still pending")
    if shared != "reproduced":
        raise StampError(f"the diagnosis chooses nothing: {VOID}")
    choices = (winner(runs, list(TEACHERS), TODAY_TEACHER)[0], winner(runs, list(TIMES), TODAY_TIME)[0],
               dict(ladder_verdicts(runs))["r11-inpaint"])
    if "pending" in choices:
        raise StampError("the diagnosis has not chosen: runs that rules 2-4 read are missing; finish it with "
                         "train/study.py run studies/stamp-diagnosis.toml")
    return choices


def chosen_settings(runs: Runs, cfg: StudyConfig) -> dict[str, Any]:
    """STAMP's options that rules 2-4 chose (teacher, its decay, Δt, time index, inpainting), read from the winning
    variants' own options."""
    teacher, time, inpaint = rule_choices(runs)
    t = variant_options(cfg, teacher)
    return {"teacher": t["teacher"], "teacher-decay": t["teacher-decay"], "cfm-delta-t": t["cfm-delta-t"],
            "time-index": variant_options(cfg, time)["time-index"],
            "inpaint-prob": 0.0 if inpaint.startswith("drops") else variant_options(cfg, "r11-inpaint")["inpaint-prob"]}


def comparison_study(runs: Runs, cfg: StudyConfig) -> str:
    """studies/stamp-comparison.toml as docs/results/stamp-comparison.md declared it: the diagnosis's budget, STAMP at
    the options the rule chose, each baseline at its repository's settings, and the equal row at Δt 0.1."""
    chosen = chosen_settings(runs, cfg)
    if other := sorted(k for k, v in cfg.train.items() if isinstance(v, dict) and k != "stamp"):
        raise StampError(f"the diagnosis's study file has train sub-tables {other}; the comparison's protocol says only how "
                         "to carry [train.stamp]: write studies/stamp-comparison.toml by hand from this script's choice")
    budget = {k: v for k, v in cfg.train.items() if not isinstance(v, dict) and k != "cfm-delta-t"}
    stamp = {**{k: v for k, v in cfg.train["stamp"].items() if k not in chosen}, **chosen}
    equal = [] if chosen["cfm-delta-t"] == 0.1 else ["stamp-equal"]
    variants = {"flowpolicy-equal": {"policy": "flowpolicy", "cfm-delta-t": 0.1}}
    if equal:
        variants["stamp-equal"] = {"policy": "stamp", "cfm-delta-t": 0.1}
    tables = [(("collect",), cfg.collect), (("train",), budget), (("train", "stamp"), stamp),
              (("train", "flowpolicy"), {"cfm-delta-t": 0.01}), (("train", "dp3"), {"inference-steps": 10}), (("eval",), cfg.eval)]
    tables += [(("variants", name), v) for name, v in variants.items()]
    lines = ["# STAMP, FlowPolicy and DP3 on 4 MetaWorld tasks the diagnosis did not use (issue #23). The protocol is",
             "# docs/results/stamp-comparison.md, declared before any run; scripts/stamp_comparison.py applies its verdict.",
             "# Written by scripts/stamp_diagnosis.py --comparison-study. STAMP's options are the diagnosis rule's choice:",
             "# teacher and Δt of {}, time index of {}, inpainting: r11 against r10 {}.".format(*rule_choices(runs)),
             "#   python train/study.py run studies/stamp-comparison.toml --out runs/study-comparison --num-cpus 2",
             "[study]", 'name = "stamp-comparison"',
             'description = "STAMP at the defaults the diagnosis chose, FlowPolicy and DP3 at their repositories\' settings, and '
             'the equal row at Δt 0.1, on 4 MetaWorld tasks the diagnosis did not use."',
             f"budget = {_toml(cfg.budget)}",
             f"policies = {_toml(['stamp', 'flowpolicy', 'dp3', 'flowpolicy-equal', *equal])}",
             f"seeds = {_toml(cfg.seeds)}", f"retries = {cfg.retries}"]
    for name, tasks in COMPARISON_GROUPS:
        lines += ["", "[[groups]]", f"name = {_toml(name)}", 'suite = "metaworld"', f"tasks = {_toml(list(tasks))}"]
    for name, table in tables:
        lines += _toml_table(name, table)
    return "\n".join(lines) + "\n"


def _toml_table(name: tuple[str, ...], table: dict[str, Any]) -> list[str]:
    """`[name]` with its plain keys, then each sub-table (`[collect.adroit]`) after them."""
    lines = ["", f"[{'.'.join(map(_toml_key, name))}]",
             *(f"{_toml_key(k)} = {_toml(v)}" for k, v in table.items() if not isinstance(v, dict))]
    for k, v in table.items():
        if isinstance(v, dict):
            lines += _toml_table((*name, k), v)
    return lines


def _toml_key(key: str) -> str:
    """A bare key where TOML allows one, else a quoted one (a variant named t-ema-dt0.1 holds a dot)."""
    return key if re.fullmatch(r"[A-Za-z0-9_-]+", key) else _toml(key)


def _toml(value: Any) -> str:
    """A TOML literal of a study file's values: strings, numbers, booleans and lists of them."""
    if isinstance(value, bool):
        return "true" if value else "false"
    if isinstance(value, (int, float)):
        return repr(value)
    if isinstance(value, str):  # a JSON string is a TOML basic string, except that TOML wants DEL escaped too
        return json.dumps(value, ensure_ascii=False).replace("\x7f", "\\u007f")
    if isinstance(value, (list, tuple)):
        return "[" + ", ".join(_toml(v) for v in value) + "]"
    raise TypeError(f"a study file holds no {type(value).__name__} value ({value!r})")


COMPARISON_STUDY = FileFromRule("comparison-study", "write the comparison's study file (studies/stamp-comparison.toml) with "
                                "STAMP at the options the rule chose; refused while the rule is pending, and never over an "
                                "existing file", comparison_study)


def main(argv: list[str] | None = None) -> int:
    """The command line, on a folder of the study stamp-diagnosis only; `argv` lets tests run it in-process (None: sys.argv)."""
    return rule_report_main(__doc__, "stamp-diagnosis", tables, (START, END), figures, files=(COMPARISON_STUDY,), argv=argv)


if __name__ == "__main__":
    run_main(main)
