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
    if len(set(cfg.tasks)) != len(cfg.tasks) or len({g.name for g in groups}) != len(groups):
        raise StampError(f"{path}: a task or a group name is listed twice")
    if len(set(cfg.policies)) != len(cfg.policies) or len(set(cfg.seeds)) != len(cfg.seeds):
        raise StampError(f"{path}: a policy or a seed is listed twice in [study] (two runs would share one folder)")
    unsafe = [n for n in [*cfg.policies, *cfg.variants] if not re.fullmatch(r"[A-Za-z0-9][A-Za-z0-9._-]*", n)]
    if unsafe:
        raise StampError(f"{path}: policy or variant names {unsafe} are not file-name-safe words (letters, digits, . _ -, "
                         "not starting with a dot): each names its runs' folder")
    return cfg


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


def options_for(section: dict[str, Any], kind: str, *keys: str, extra: dict[str, Any] | None = None) -> dict[str, Any]:
    """A section's plain options, then those of its sub-tables named by `keys` (a suite, a policy), then `extra`
    (a variant's) on top."""
    opts = {k: v for k, v in section.items() if not isinstance(v, dict)}
    for k in keys:
        opts.update(section.get(k, {}))
    opts.update(extra or {})
    bad = STAGE_KINDS[kind].reserved & set(opts)
    if bad:
        raise StampError(f"[{kind}] sets {sorted(bad)}, which the study sets per stage; remove them")
    return opts


def to_argv(opts: dict[str, Any]) -> list[str]:
    argv = []
    for k, v in opts.items():
        if v is False:
            continue
        argv.append(f"--{k}")
        if v is not True:
            argv += [str(x) for x in v] if isinstance(v, list) else [str(v)]
    return argv


def parse_argv(kind: str, argv: list[str], where: str) -> argparse.Namespace:
    """Parse with the program's own parser, so a typo fails before any stage runs, with argparse's message (paths
    are relative to the study's folder and made by earlier stages: not checked here)."""
    parser = importlib.import_module(STAGE_KINDS[kind].program).build_parser()
    err = io.StringIO()
    try:
        with contextlib.redirect_stderr(err), paths_unchecked():
            return parser.parse_args(argv)
    except SystemExit:
        lines = err.getvalue().strip().splitlines()
        raise StampError(f"{where}: {STAGE_KINDS[kind].script} refuses these options: "
                         f"{lines[-1] if lines else shlex.join(argv)}{_unknown_keys(parser, argv, kind)}") from None


def _unknown_keys(parser: argparse.ArgumentParser, argv: list[str], kind: str) -> str:
    """The study-file keys behind options the program does not know, each with the nearest key it does know."""
    known = {o for a in parser._actions for o in a.option_strings if o.startswith("--")}
    unknown = [a for a in argv if a.startswith("--") and a.split("=")[0] not in known]
    hints = []
    for opt in unknown:
        near = difflib.get_close_matches(opt, sorted(known), n=1)
        hints.append(f"[{kind}] {opt[2:]}" + (f" (did you mean {near[0][2:]}?)" if near else ""))
    return f". Study-file keys to fix: {', '.join(hints)}" if hints else ""


def check_task_names(cfg: StudyConfig, path: str | Path) -> None:
    """Every task as collect would read it, so a misspelt task is refused before Ray starts, not a collect stage in."""
    for group in cfg.groups:
        for task in group.tasks:
            try:
                suite_class(group.suite).canonical_task(task)
            except StampError as e:
                raise StampError(f"{path}: [[groups]] {group.name!r}: {e}") from None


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
        c_argv = ["--suite", suite, "--task", task, "--out", data, *to_argv(options_for(cfg.collect, "collect", suite))]
        c = parse_argv("collect", c_argv, f"stage collect {suite}/{task}")
        collect = Stage(f"collect-{suite}-{task}", "collect", f"collect {suite}/{task}", tuple(c_argv), stage_settings("collect", c),
                        num_cpus=float(c.workers))
        stages.append(collect)
        for arm in cfg.policies:
            policy, variant = cfg.arm(arm)
            t_opts = to_argv(options_for(cfg.train, "train", suite, policy, extra=variant))
            e_opts = to_argv(options_for(cfg.eval, "eval", suite, policy))
            for seed in cfg.seeds:
                run, key, label = run_dir(suite, task, arm, seed), run_key(suite, task, arm, seed), f"{suite}/{task} {arm} seed {seed}"
                t_argv = ["--data", data, "--policy", policy, "--seed", str(seed), "--out", run, "--final-episodes", "0", *t_opts,
                          *(["--device", "cuda"] if gpu else [])]
                t = parse_argv("train", t_argv, f"stage train {label}")
                rollout_cpus = t.rollout_envs if (t.rollout_episodes is None or t.rollout_episodes) else 1
                train = Stage(f"train-{key}", "train", f"train {label}", tuple(t_argv), stage_settings("train", t), needs=(collect.id,),
                              num_cpus=float(rollout_cpus), num_gpus=gpu)
                e_argv = ["--ckpt", f"{run}/latest.pt", "--seed", str(seed), "--json", f"{run}/eval.json", "--device", device, *e_opts]
                e = parse_argv("eval", e_argv, f"stage eval {label}")
                evaluate = Stage(f"eval-{key}", "eval", f"eval {label}", tuple(e_argv), stage_settings("eval", e), needs=(train.id,),
                                 num_cpus=float(min(e.num_envs, e.episodes)), num_gpus=gpu)
                stages += [train, evaluate]
    return stages
