"""Every numeric or path option of every command refuses bad values while parsing: exit 2, a message naming the option,
no traceback, nothing created. The options are read from each command's parser, so a new option is covered (or the
first test fails because it uses a bare int, float or Path)."""

from __future__ import annotations

import argparse
import importlib.util
import os
import subprocess
import sys
from pathlib import Path

import pytest
import torch

from stamp_ms.cli import (
    DefaultsHelpFormatter,
    Device,
    ExistingPath,
    Integer,
    OutputPath,
    Real,
    device,
    paths_unchecked,
    sample_file,
    sample_folder,
)
from tests.conftest import REPO

COMMANDS = ["datagen/collect.py", "datagen/inspect_dataset.py", "datagen/convert.py", "datagen/recloud.py", "train/run.py",
            "train/eval.py", "train/study.py", "bench/collect_speed.py", "bench/eval_throughput.py", "bench/fps.py",
            "bench/latency.py", "bench/maniskill.py", "bench/train_throughput.py",
            "scripts/bench_tables.py", "scripts/stretch_study.py"]
CHECKED = (Integer, Real, ExistingPath, OutputPath, Device)
UNCHECKED = (int, float, Path, str)  # free text (task names) has type None and is checked where it is used


def build_parser(command: str) -> argparse.ArgumentParser:
    spec = importlib.util.spec_from_file_location(command.replace("/", "_")[:-3], os.path.join(REPO, command))
    module = importlib.util.module_from_spec(spec)
    sys.modules[spec.name] = module  # dataclasses look their module up while the file runs
    spec.loader.exec_module(module)
    return module.build_parser()


def value_actions(parser: argparse.ArgumentParser, prefix: tuple[str, ...] = ()):
    """(argv prefix, action) for every action that takes a value, sub-commands included."""
    for a in parser._actions:
        if isinstance(a, argparse._SubParsersAction):
            for name, sub in a.choices.items():
                yield from value_actions(sub, prefix + (name,))
        elif a.nargs != 0 and not isinstance(a, argparse._HelpAction):
            yield prefix, a


def argv_for(prefix: tuple[str, ...], a: argparse.Action, value: str) -> list[str]:
    fill = [] if a.nargs in (None, "?", "+", "*") else ["0"] * (int(a.nargs) - 1)
    if not a.option_strings:
        return [*prefix, value, *fill]
    if fill:
        return [*prefix, a.option_strings[-1], value, *fill]
    return [*prefix, f"{a.option_strings[-1]}={value}"]  # "=": a value such as -inf is not read as an option


def option_name(a: argparse.Action) -> str:
    return a.option_strings[-1] if a.option_strings else (a.metavar or a.dest)


@pytest.fixture(scope="module")
def parsers() -> dict[str, argparse.ArgumentParser]:
    return {c: build_parser(c) for c in COMMANDS}


def test_every_value_option_is_checked(parsers) -> None:
    counts = {}
    for command, parser in parsers.items():
        for prefix, a in value_actions(parser):
            label = f"{command} {' '.join(prefix)} {option_name(a)}"
            assert not isinstance(a.type, type) or a.type not in UNCHECKED, \
                f"{label} uses type={a.type.__name__}: use a type from stamp_ms/cli.py"
            counts[command] = counts.get(command, 0) + isinstance(a.type, CHECKED)
    assert all(counts[c] > 0 for c in COMMANDS), counts


@pytest.mark.parametrize("command", COMMANDS)
def test_bad_values_are_refused_while_parsing(parsers, command, tmp_path, capsys) -> None:
    parser = parsers[command]
    expected = {sample_file(tmp_path), sample_folder(tmp_path)}
    tried = 0
    for prefix, a in value_actions(parser):
        if not isinstance(a.type, CHECKED):
            continue
        for bad in a.type.bad_values(tmp_path):
            argv = argv_for(prefix, a, bad)
            with pytest.raises(SystemExit) as e:
                parser.parse_args(argv)
            err = capsys.readouterr().err
            assert e.value.code == 2, argv
            assert option_name(a) in err and "Traceback" not in err, (argv, err)
            tried += 1
    assert tried > 0
    assert set(tmp_path.iterdir()) == expected, "parsing created files"


def run(command: str, *args: str, cwd: Path) -> subprocess.CompletedProcess:
    """A script (path in the repository) or an installed console command (stamp-train)."""
    env = {**os.environ, "PYTHONPATH": REPO}
    argv = [sys.executable, os.path.join(REPO, command)] if command.endswith(".py") else [str(Path(sys.executable).parent / command)]
    return subprocess.run([*argv, *args], cwd=cwd, env=env, capture_output=True, text=True, timeout=300)


@pytest.mark.parametrize("command,args", [
    ("datagen/collect.py", ["--task", "reach", "--episodes", "1", "--out", "new.h5", "--seed", "-1"]),
    ("train/run.py", ["--data", "a file", "--out", "run", "--lr", "nan"]),
    ("train/run.py", ["--data", "a file", "--out", "run", "--lr", "-1"]),
    ("train/run.py", ["--data", "a file", "--out", "run", "--workers", "-1"]),
    ("train/run.py", ["--data", "a file", "--out", "a file"]),
    ("train/eval.py", ["--ckpt", "a folder", "--json", "report.json"]),
    ("train/eval.py", ["--ckpt", "a file", "--json", "report.json", "--device", "banana"]),
    ("train/run.py", ["--data", "a file", "--out", "run", "--device", "banana"]),
    ("stamp-train", ["--data", "a file", "--out", "run", "--device", "banana"]),
    ("datagen/convert.py", ["--from", "maniskill", "a file", "--out", "new.h5", "--device", "banana"]),
    ("train/study.py", ["run", "a file", "--out", "study", "--num-cpus", "0"]),
])
def test_a_bad_value_creates_nothing(tmp_path, command, args) -> None:
    """The issue's cases, as a user runs them: the refusal comes before any folder or .parts is made."""
    sample_file(tmp_path), sample_folder(tmp_path)
    before = sorted(tmp_path.rglob("*"))
    r = run(command, *args, cwd=tmp_path)
    assert r.returncode == 2, r.stderr
    assert "Traceback" not in r.stderr and "error:" in r.stderr, r.stderr
    assert sorted(tmp_path.rglob("*")) == before
    if "banana" in args:
        assert "argument --device: expected cpu or cuda[:K]" in r.stderr and "'banana'" in r.stderr, r.stderr


def test_help_names_each_default_once(parsers):
    """Issue #25: every option explains itself; one whose help says its default gets no second "(default: ...)",
    and none says "(default: None)"."""
    for command, parser in parsers.items():
        for prefix, a in value_actions(parser):
            sub = parser
            for name in prefix:
                sub = next(x for x in sub._actions if isinstance(x, argparse._SubParsersAction)).choices[name]
            assert a.help, f"{command} {option_name(a)} has no help"
            fmt = sub._get_formatter()
            text = fmt._get_help_string(a) % {**vars(a), "prog": sub.prog} if a.help else ""
            own = (a.help or "").lower().count("default")
            shown = a.default is not None and a.default is not False  # `is`: a default of 0 is shown (0 == False)
            assert text.lower().count("default") == max(own, 1 if shown else 0), (command, option_name(a), text)
            assert "(default: None)" not in text, (command, option_name(a), text)


@pytest.mark.parametrize("command,option", [("datagen/collect.py", "--seed"), ("train/run.py", "--seed"),
                                            ("train/run.py", "--workers"), ("train/eval.py", "--seed")])
def test_help_shows_a_default_of_0(parsers, command, option):
    """0 == False, so `default in (None, False)` hid every default of 0; a flag's False stays hidden."""
    parser = parsers[command]
    (a,) = [a for a in parser._actions if option in a.option_strings]
    assert a.default == 0 and a.default is not False
    text = " ".join(parser.format_help().split())  # the help as printed, unwrapped
    entry = text.split(f" {option} {a.metavar or a.dest.upper()} ", 1)[1].split(" --", 1)[0]
    assert entry.endswith("(default: 0)"), entry
    flags = [a for a in parser._actions if a.default is False]
    assert flags and all("%(default)" not in parser._get_formatter()._get_help_string(f) for f in flags)
    assert "(default: False)" not in text


def test_help_formatter_hides_only_none_false_and_suppress():
    parser = argparse.ArgumentParser(formatter_class=DefaultsHelpFormatter)
    for name, default in (("zero", 0), ("zero-float", 0.0), ("none", None), ("suppressed", argparse.SUPPRESS)):
        parser.add_argument(f"--{name}", default=default, help="h")
    parser.add_argument("--flag", action="store_true", help="h")
    text = " ".join(parser.format_help().split())
    assert "--zero ZERO h (default: 0)" in text and "--zero-float ZERO_FLOAT h (default: 0.0)" in text
    assert "--none NONE h --" in text and text.endswith("--flag h") and text.count("(default:") == 2


def test_device_reads_cpu_and_cuda_k_and_refuses_the_rest():
    assert device("cpu") == "cpu"
    for bad in ("banana", "cuda:x", "cuda:", "cpu:0", " cpu", "cuda:1.5", "cuda:\u00b3"):
        with pytest.raises(argparse.ArgumentTypeError, match="expected cpu or cuda"):
            device(bad)


@pytest.mark.skipif(torch.cuda.is_available(), reason="needs a machine without CUDA")
def test_device_cuda_without_cuda_says_what_to_do_except_while_a_study_plans():
    with pytest.raises(argparse.ArgumentTypeError, match="no CUDA device.*use --device cpu --replay-envs 1"):
        Device(without_cuda="use --device cpu --replay-envs 1")("cuda")
    with paths_unchecked():  # a study plans on its head node; the stage may run on a GPU node
        assert device("cuda") == "cuda" and device("cuda:1") == "cuda:1"
        with pytest.raises(argparse.ArgumentTypeError):
            device("banana")  # the form is still checked


@pytest.mark.gpu
def test_device_refuses_a_gpu_index_this_machine_lacks():
    n = torch.cuda.device_count()
    assert device("cuda") == "cuda" and device(f"cuda:{n - 1}") == f"cuda:{n - 1}"
    with pytest.raises(argparse.ArgumentTypeError, match=f"has {n} CUDA device"):
        device(f"cuda:{n}")
