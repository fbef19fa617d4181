"""A study file (TOML) and the stages it means: collect once per task, train per (task, policy, seed), evaluate per run.

Each stage is one of the three command-line programs with the options the study file gives, so a
study run equals running them by hand (`Stage.shell`). The file's `[collect]`, `[train]` and `[eval]`
tables hold those programs' long options without the dashes (`batch-size = 64`; `true` is a bare flag);
a sub-table named after a suite or a policy (`[train.stamp]`, `[collect.adroit]`) applies to it only.
A `[variants.NAME]` table names a policy (`policy = "stamp"`) and train options of its own on top of those;
`[study] policies` may list variants beside policies, and a variant's runs go under its name (an ablation
ladder, studies/stamp-diagnosis.toml).
Options the study sets itself per stage (paths, task, policy, seed) are refused in the file.
Layout under the study's folder (paths in commands are relative to it):

  data/<suite>/<task>.h5                       collect
  runs/<suite>/<task>/<policy or variant>/seed<k>/        train (latest.pt, results.json, ...) and eval (eval.json)
  logs/<stage id>.log                          each stage's output
  started/<stage id>.json, done/<stage id>.json  the settings a stage began and finished with (train/study_stages.py)
"""

from __future__ import annotations

import argparse
import contextlib
import difflib
import importlib
import io
import json
import re
import shlex
import tomllib
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from envs.registry import SUITES, suite_class
from stamp_ms.cli import paths_unchecked
from stamp_ms.errors import StampError
from stamp_ms.models.config import POLICIES


@dataclass(frozen=True)
class StageKind:
    """What the study knows of one kind of stage: the program it runs, the options the study sets per stage, the
    options that change how a stage runs but not what it measures (left out of its settings, so a study moves from
    a laptop to a cluster without redoing it), and the option that sets how many processes (CPUs) it starts."""

    program: str
    reserved: frozenset[str]
    execution_only: frozenset[str]
    processes_option: str

    @property
    def script(self) -> str:
        return self.program.replace(".", "/") + ".py"


STAGE_KINDS = {
    "collect": StageKind("datagen.collect", frozenset({"suite", "task", "out", "list-tasks"}), frozenset({"workers"}), "workers"),
    "train": StageKind("train.run", frozenset({"data", "policy", "seed", "out", "resume", "final-episodes", "device"}),
                       frozenset({"device", "rollout_envs", "workers", "save_every", "save_minutes", "wandb", "wandb_project", "video_episodes"}),
                       "rollout-envs"),
    "eval": StageKind("train.eval", frozenset({"ckpt", "seed", "json", "device"}),
                      frozenset({"device", "num_envs", "quiet", "video", "video_episodes"}), "num-envs"),
}
STUDY_KEYS = {"name", "description", "budget", "policies", "seeds", "retries", "device"}
GROUP_KEYS = {"name", "suite", "tasks"}


@dataclass(frozen=True)
class Group:
    """Tasks reported together (the paper's MetaWorld Easy / Medium / Hard / Very hard, Adroit)."""

    name: str
    suite: str
    tasks: tuple[str, ...]


@dataclass(frozen=True)
class Stage:
    """One program run: `argv` goes after `python -m <module>`, in the study's folder."""

    id: str  # file-name safe, e.g. train-metaworld-button-press-stamp-seed0
    kind: str  # collect | train | eval
    label: str  # for people: "train metaworld/button-press stamp seed 0"
    argv: tuple[str, ...]
    settings: dict[str, Any] = field(default_factory=dict)  # what its outputs depend on (stage_settings)
    needs: tuple[str, ...] = ()  # ids of the stages whose outputs this one reads
    num_cpus: float = 1.0
    num_gpus: float = 0.0

    @property
    def shell(self) -> str:
        """The same run by hand, from the study's folder."""
        return shlex.join(["python", STAGE_KINDS[self.kind].script, *self.argv])


def run_dir(suite: str, task: str, policy: str, seed: int) -> str:
    """A run's folder, relative to the study's."""
    return f"runs/{suite}/{task}/{policy}/seed{seed}"


def run_key(suite: str, task: str, policy: str, seed: int) -> str:
    """The part of a run's stage ids after train- / eval-."""
    return f"{suite}-{task}-{policy}-seed{seed}"


def chart_file(group: str) -> str:
    """The file name of a group's bar chart in the report folder (its spaces become _)."""
    return f"{group.lower().replace(' ', '_')}.png"


# A name that becomes a file or folder name: never empty, hidden, a path or "..". A group's name is free text (a table's
# row, "MetaWorld Easy (21)") that only names its chart: it must not be empty, start with a dot or a space, or hold a
# path separator or a control character.
SAFE_NAME = r"[A-Za-z0-9][A-Za-z0-9._-]*"
SAFE_GROUP_NAME = r"[^./\\\s][^/\\\x00-\x1f\x7f]*"
ALL_GROUPS = "all"  # the report's row over every group


@dataclass
class StudyConfig:
    """What a study file says (see studies/*.toml)."""

    name: str
    groups: list[Group]
    policies: list[str]  # policies and variant names
    seeds: list[int]
    variants: dict[str, dict[str, Any]] = field(default_factory=dict)  # name -> {"policy": ..., train options}
    collect: dict[str, Any] = field(default_factory=dict)
    train: dict[str, Any] = field(default_factory=dict)
    eval: dict[str, Any] = field(default_factory=dict)
    description: str = ""
    budget: str = ""
    retries: int = 1  # a failing stage runs at most 1 + retries times
    device: str = "auto"  # auto: cuda for training and evaluation where the Ray cluster has a GPU
    source: str = ""  # the file's text, kept beside the results

    @property
    def tasks(self) -> list[tuple[str, str]]:
        return [(g.suite, t) for g in self.groups for t in g.tasks]

    def arm(self, name: str) -> tuple[str, dict[str, Any]]:
        """A listed policy or variant -> (its policy, the train options it adds)."""
        if name in self.variants:
            v = dict(self.variants[name])
            return v.pop("policy"), v
        return name, {}

    @property
    def num_runs(self) -> int:
        return len(self.tasks) * len(self.policies) * len(self.seeds)


def load_study(path: str | Path) -> StudyConfig:
    path = Path(path)
    try:
        text = path.read_text()
        raw = tomllib.loads(text)
    except FileNotFoundError:
        raise StampError(f"study file {path} does not exist (the shipped ones are in studies/)") from None
    except tomllib.TOMLDecodeError as e:
        raise StampError(f"{path} is not valid TOML: {e}") from None
    except UnicodeDecodeError:
        raise StampError(f"{path} is not a UTF-8 text file: give a study file (TOML)") from None
    except OSError as e:
        raise StampError(f"cannot read study file {path}: {e.strerror or e}") from None
    for key in ("study", "collect", "train", "eval", "variants"):
        if not isinstance(raw.get(key, {}), dict):
            raise StampError(f"{path}: {key} must be a table written [{key}], got {raw[key]!r}")
    head = raw.get("study", {})
    if not isinstance(raw.get("groups", []), list) or not all(isinstance(g, dict) for g in raw.get("groups", [])):
        raise StampError(f"{path}: groups must be tables written [[groups]] (two brackets), one per group")
    _check_types(path, head, raw.get("groups", []))
    _refuse_unknown(path, "", set(raw), {"study", "groups", "collect", "train", "eval", "variants"})
    _refuse_unknown(path, "[study]", set(head), STUDY_KEYS)
    for g in raw.get("groups", []):
        _refuse_unknown(path, "[[groups]]", set(g), GROUP_KEYS)
    for kind in ("collect", "train", "eval"):  # a sub-table applies to a suite or a policy: a typo would be ignored
        _refuse_unknown(path, f"[{kind}] sub-table", {k for k, v in raw.get(kind, {}).items() if isinstance(v, dict)},
                        set(SUITES) | set(POLICIES))
        for sub, table in raw.get(kind, {}).items():
            if isinstance(table, dict):
                _refuse_tables(path, f"{kind}.{sub}", table)
    for name, v in raw.get("variants", {}).items():
        if isinstance(v, dict):
            _refuse_tables(path, f"variants.{name}", v)
    try:
        groups = [Group(g["name"], g["suite"], tuple(g["tasks"])) for g in raw.get("groups", [])]
        cfg = StudyConfig(name=head.get("name", path.stem), groups=groups, policies=list(head["policies"]),
                          seeds=[int(s) for s in head["seeds"]], collect=raw.get("collect", {}), train=raw.get("train", {}),
                          eval=raw.get("eval", {}), description=head.get("description", ""), budget=head.get("budget", ""),
                          retries=int(head.get("retries", 1)), device=head.get("device", "auto"), source=text,
                          variants=raw.get("variants", {}))
    except KeyError as e:
        raise StampError(f"{path}: missing {e.args[0]!r} ([study] needs policies and seeds; each [[groups]] name, suite and tasks)") from None
    if not cfg.tasks or not cfg.policies or not cfg.seeds:
        raise StampError(f"{path}: a study needs at least one [[groups]] with tasks, one policy and one seed")
    for name, v in cfg.variants.items():
        if not isinstance(v, dict) or v.get("policy") not in POLICIES or name in POLICIES:
            raise StampError(f"{path}: [variants.{name}] needs policy = one of {', '.join(POLICIES)} (and a name that is not a policy's)")
    bad = [p for p in cfg.policies if p not in POLICIES and p not in cfg.variants] + [g.suite for g in groups if g.suite not in SUITES]
    if bad:
        raise StampError(f"{path}: unknown policy, variant or suite {bad} (policies: {', '.join(POLICIES)}; variants: "
                         f"{', '.join(cfg.variants) or 'none'}; suites: {', '.join(SUITES)})")
    if cfg.device not in ("auto", "cpu", "cuda"):
        raise StampError(f"{path}: [study] device must be auto, cpu or cuda, got {cfg.device!r}")
    if cfg.retries < 0:
        raise StampError(f"{path}: [study] retries must be >= 0")
    if "episodes" not in cfg.collect:
        raise StampError(f"{path}: [collect] needs episodes (the demos per task)")
    if len(set(cfg.tasks)) != len(cfg.tasks):
        raise StampError(f"{path}: a task is listed twice (in one group or in two of the same suite)")
    if len(set(cfg.policies)) != len(cfg.policies) or len(set(cfg.seeds)) != len(cfg.seeds):
        raise StampError(f"{path}: a policy or a seed is listed twice in [study] (two runs would share one folder)")
    unsafe = [n for n in [*cfg.policies, *cfg.variants] if not re.fullmatch(SAFE_NAME, n)]
    if unsafe:
        raise StampError(f"{path}: policy or variant names {unsafe} are not file-name-safe words (letters, digits, . _ -, "
                         "not starting with a dot): each names its runs' folder")
    _check_group_names(path, groups)
    return cfg


def _check_group_names(path: Path, groups: list[Group]) -> None:
    """Each group names its bar chart in the report folder: a name that is no file-name-safe word could write it
    elsewhere (../x) or fail only in the report at the study's end (a/b), and two groups whose charts share a file
    name would keep one chart. With two groups or more the report adds a row over all of them, so no group may take
    that row's name."""
    unsafe = [g.name for g in groups if not re.fullmatch(SAFE_GROUP_NAME, g.name)]
    if unsafe:
        raise StampError(f"{path}: [[groups]] names {unsafe} cannot name a chart file: a group's name must not be empty, "
                         "start with a dot or a space, or hold / \\ or a control character")
    if len(groups) > 1 and (taken := [g.name for g in groups if g.name.strip().lower() == ALL_GROUPS]):
        raise StampError(f"{path}: [[groups]] {taken[0]!r}: the report's row over all groups is called {ALL_GROUPS!r} (and "
                         "sits beside the paper's average over its 37 tasks), so a group of that name would be a second "
                         "such row: rename the group")
    charts: dict[str, str] = {}
    for g in groups:
        if (other := charts.get(chart_file(g.name))) is not None:
            raise StampError(f"{path}: [[groups]] {other!r} and {g.name!r} would both be charted as report/{chart_file(g.name)} "
                             "(a name listed twice, or two that differ only in case or in _ for a space): rename one")
        charts[chart_file(g.name)] = g.name


def _refuse_tables(path: Path, where: str, table: dict[str, Any]) -> None:
    """A table's options are values: a table inside it ([variants.v1.metaworld], [train.stamp.x]) would reach the
    program as the text of a dict."""
    if nested := sorted(k for k, v in table.items() if isinstance(v, dict)
                        or isinstance(v, list) and any(isinstance(x, dict) for x in v)):
        raise StampError(f"{path}: [{where}] holds the table(s) {', '.join(f'[{where}.{k}]' for k in nested)}; its options "
                         f"are plain values that apply to all its stages: put them in [{where}] itself"
                         + (" (a variant's runs get [train]'s suite and policy sub-tables)" if where.startswith("variants.") else ""))


def _check_types(path: Path, head: dict[str, Any], groups: list[dict[str, Any]]) -> None:
    """The [study] and [[groups]] values of the types they are read as, so that a string where a list belongs (tasks =
    "reach") is named, not read letter by letter, and a float seed is not rounded."""
    def want(where: str, value: Any, kind: type, many: bool) -> None:
        ok = lambda v: isinstance(v, kind) and not isinstance(v, bool)
        if not (isinstance(value, list) and all(map(ok, value)) if many else ok(value)):
            noun = {int: "integer", str: "string"}[kind]
            what = f"a list of {noun}s" if many else f"{'an' if noun[0] == 'i' else 'a'} {noun}"
            raise StampError(f"{path}: {where} must be {what}, got {value!r}")

    for key, kind, many in (("policies", str, True), ("seeds", int, True), ("retries", int, False), ("name", str, False),
                            ("description", str, False), ("budget", str, False), ("device", str, False)):
        if key in head:
            want(f"[study] {key}", head[key], kind, many)
    for g in groups:
        for key, kind, many in (("name", str, False), ("suite", str, False), ("tasks", str, True)):
            if key in g:
                want(f"[[groups]] {key}", g[key], kind, many)


def _refuse_unknown(path: Path, where: str, keys: set[str], known: set[str]) -> None:
    if keys - known:
        raise StampError(f"{path}: unknown {where + ' ' if where else ''}key(s) {sorted(keys - known)}; known: {', '.join(sorted(known))}")


def options_for(section: dict[str, Any], kind: str, *keys: str, extra: dict[str, Any] | None = None,
                extra_name: str = "variant") -> dict[str, Any]:
    """A section's plain options, then those of its sub-tables named by `keys` (a suite, a policy), then `extra`
    (a variant's, from the table `extra_name`) on top."""
    return sourced_options(section, kind, *keys, extra=extra, extra_name=extra_name)[0]


def sourced_options(section: dict[str, Any], kind: str, *keys: str, extra: dict[str, Any] | None = None,
                    extra_name: str = "variant") -> tuple[dict[str, Any], dict[str, str]]:
    """options_for's options, and for each the study-file table it came from ([train], [train.stamp],
    [variants.lean]), so that a message names the table to fix."""
    opts = {k: v for k, v in section.items() if not isinstance(v, dict)}
    origin = dict.fromkeys(opts, f"[{kind}]")
    for name, table in [*((f"[{kind}.{k}]", section.get(k, {})) for k in keys), (f"[{extra_name}]", extra or {})]:
        opts.update(table)
        origin.update(dict.fromkeys(table, name))
    if reserved := STAGE_KINDS[kind].reserved & set(opts):
        table = origin[min(reserved)]
        raise StampError(f"{table} sets {sorted(k for k in reserved if origin[k] == table)}, which the study sets per stage; "
                         "remove them")
    return opts, origin


def to_argv(opts: dict[str, Any]) -> list[str]:
    argv = []
    for k, v in opts.items():
        if v is False:
            continue
        argv.append(f"--{k}")
        if v is not True:
            argv += [str(x) for x in v] if isinstance(v, list) else [str(v)]
    return argv


def parse_argv(kind: str, argv: list[str], where: str, origin: dict[str, str] | None = None) -> argparse.Namespace:
    """Parse with the program's own parser, so a typo fails before any stage runs, with argparse's message (paths
    are relative to the study's folder and made by earlier stages: not checked here); `origin`: the table of each
    study-file key (sourced_options), named in the message."""
    parser = importlib.import_module(STAGE_KINDS[kind].program).build_parser()
    err = io.StringIO()
    try:
        with contextlib.redirect_stderr(err), paths_unchecked():
            return parser.parse_args(argv)
    except SystemExit:
        lines = err.getvalue().strip().splitlines()
        raise StampError(f"{where}: {STAGE_KINDS[kind].script} refuses these options: "
                         f"{lines[-1] if lines else shlex.join(argv)}{_unknown_keys(parser, argv, kind, origin or {})}") from None


def _unknown_keys(parser: argparse.ArgumentParser, argv: list[str], kind: str, origin: dict[str, str]) -> str:
    """The study-file keys behind options the program does not know, each with the nearest key it does know."""
    known = {o for a in parser._actions for o in a.option_strings if o.startswith("--")}
    unknown = [a for a in argv if a.startswith("--") and a.split("=")[0] not in known]
    hints = []
    for opt in unknown:
        near = difflib.get_close_matches(opt, sorted(known), n=1)
        key = opt.split("=")[0][2:]
        hints.append(f"{origin.get(key, f'[{kind}]')} {key}" + (f" (did you mean {near[0][2:]}?)" if near else ""))
    return f". Study-file keys to fix: {', '.join(hints)}" if hints else ""


def check_task_names(cfg: StudyConfig, path: str | Path) -> None:
    """Every task as collect would read it, so a misspelt task is refused before Ray starts, not a collect stage in;
    and each task once under any spelling (button-press, button-press-v3), in one group or across groups of its
    suite: twice, it would be collected, trained and averaged twice."""
    seen: dict[tuple[str, str], tuple[str, str]] = {}  # (suite, task's own name) -> (group, spelling)
    for group in cfg.groups:
        for task in group.tasks:
            try:
                name = suite_class(group.suite).canonical_task(task)
            except StampError as e:
                raise StampError(f"{path}: [[groups]] {group.name!r}: {e}") from None
            if (first := seen.get((group.suite, name))) is not None:
                raise StampError(f"{path}: the {group.suite} task {name} is listed twice, as {first[1]!r} in [[groups]] "
                                 f"{first[0]!r} and as {task!r} in [[groups]] {group.name!r}: list it once (twice, it would be "
                                 "collected, trained and averaged twice)")
            seen[(group.suite, name)] = (group.name, task)


def stage_settings(kind: str, args: argparse.Namespace) -> dict[str, Any]:
    """What a stage's outputs depend on: every parsed option but the execution-only ones, defaults filled in."""
    return json.loads(json.dumps({k: v for k, v in sorted(vars(args).items()) if k not in STAGE_KINDS[kind].execution_only}, default=str))


def plan_stages(cfg: StudyConfig, device: str) -> list[Stage]:
    """Every stage of the study, upstream stages first; `device` is cpu or cuda. The CPUs a stage declares
    are the processes its program starts (collect --workers, train --rollout-envs, eval --num-envs)."""
    stages = []
    gpu = 1.0 if device == "cuda" else 0.0
    for suite, task in cfg.tasks:
        data = f"data/{suite}/{task}.h5"
        c_opts, c_origin = sourced_options(cfg.collect, "collect", suite)
        c_argv = ["--suite", suite, "--task", task, "--out", data, *to_argv(c_opts)]
        c = parse_argv("collect", c_argv, f"stage collect {suite}/{task}", c_origin)
        collect = Stage(f"collect-{suite}-{task}", "collect", f"collect {suite}/{task}", tuple(c_argv), stage_settings("collect", c),
                        num_cpus=float(c.workers))
        stages.append(collect)
        for arm in cfg.policies:
            policy, variant = cfg.arm(arm)
            t_opts, t_origin = sourced_options(cfg.train, "train", suite, policy, extra=variant, extra_name=f"variants.{arm}")
            e_opts, e_origin = sourced_options(cfg.eval, "eval", suite, policy)
            t_args, e_args = to_argv(t_opts), to_argv(e_opts)
            for seed in cfg.seeds:
                run, key, label = run_dir(suite, task, arm, seed), run_key(suite, task, arm, seed), f"{suite}/{task} {arm} seed {seed}"
                t_argv = ["--data", data, "--policy", policy, "--seed", str(seed), "--out", run, "--final-episodes", "0", *t_args,
                          *(["--device", "cuda"] if gpu else [])]
                t = parse_argv("train", t_argv, f"stage train {label}", t_origin)
                rollout_cpus = t.rollout_envs if (t.rollout_episodes is None or t.rollout_episodes) else 1
                train = Stage(f"train-{key}", "train", f"train {label}", tuple(t_argv), stage_settings("train", t), needs=(collect.id,),
                              num_cpus=float(rollout_cpus), num_gpus=gpu)
                e_argv = ["--ckpt", f"{run}/latest.pt", "--seed", str(seed), "--json", f"{run}/eval.json", "--device", device, *e_args]
                e = parse_argv("eval", e_argv, f"stage eval {label}", e_origin)
                evaluate = Stage(f"eval-{key}", "eval", f"eval {label}", tuple(e_argv), stage_settings("eval", e), needs=(train.id,),
                                 num_cpus=float(min(e.num_envs, e.episodes)), num_gpus=gpu)
                stages += [train, evaluate]
    return stages
