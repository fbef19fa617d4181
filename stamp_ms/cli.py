"""Command-line plumbing shared by every entry point: option types that refuse a bad value while parsing (exit 2, the
option named, nothing written yet), and clear errors instead of tracebacks.

Every numeric or path option of every command uses one of the types below (tests/stamp_ms/test_cli.py reads each
parser and fails on a bare `int`, `float` or `Path`); each type also lists values it must refuse, which that test
feeds to every option that uses it.
"""

from __future__ import annotations

import argparse
import math
import os
import sys
from contextlib import contextmanager
from pathlib import Path
from typing import Callable, Iterator

from stamp_ms.devices import DEVICE_FORM
from stamp_ms.errors import StampError

INT_MAX = 2**31 - 1  # counts, sizes and steps above this are typing mistakes (and overflow int32 tensors)
EPISODES_MAX = 100_000  # evaluation episodes: each gets its seed and result before the first runs (2**31 would take days)
SEED_MAX = 2**32 - 1  # numpy's seed range


class Integer:
    """A whole number in [low, high]."""

    def __init__(self, low: int, high: int = INT_MAX) -> None:
        self.low, self.high = low, high
        self.__name__ = f"integer >= {low}"  # argparse names the type in its messages

    def __call__(self, text: str) -> int:
        try:
            v = int(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"expected a whole number, got {text!r}") from None
        if v < self.low:
            raise argparse.ArgumentTypeError(f"must be at least {self.low}, got {v}")
        if v > self.high:
            raise argparse.ArgumentTypeError(f"must be at most {self.high}, got {v}")
        return v

    def bad_values(self, tmp: Path) -> list[str]:
        return [str(self.low - 1), str(self.high + 1), "1.5", "nan", "inf", "ten", ""]


class Real:
    """A finite number in the interval from low to high, each end open or closed."""

    def __init__(self, low: float = -math.inf, high: float = math.inf, *, low_open: bool = False, high_open: bool = False) -> None:
        self.low, self.high, self.low_open, self.high_open = low, high, low_open, high_open
        self.interval = f"{'(' if low_open else '['}{low:g}, {high:g}{')' if high_open else ']'}"
        self.__name__ = f"number in {self.interval}"

    def __call__(self, text: str) -> float:
        try:
            v = float(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"expected a number, got {text!r}") from None
        if not math.isfinite(v):
            raise argparse.ArgumentTypeError(f"must be a finite number, got {text!r}")
        below = v < self.low or (self.low_open and v == self.low)
        above = v > self.high or (self.high_open and v == self.high)
        if below or above:
            raise argparse.ArgumentTypeError(f"must be in {self.interval}, got {v:g}")
        return v

    def bad_values(self, tmp: Path) -> list[str]:
        out = ["nan", "inf", "-inf", "1e999", "ten", ""]
        if math.isfinite(self.low):
            out += [repr(self.low - 1.0)] + ([repr(self.low)] if self.low_open else [])
        if math.isfinite(self.high):
            out += [repr(self.high + 1.0)] + ([repr(self.high)] if self.high_open else [])
        return out


KINDS = ("file", "folder", "path")  # what a path option names; "path": either
_paths_checked = True  # off inside paths_unchecked()


@contextmanager
def paths_unchecked() -> Iterator[None]:
    """Parse command lines whose paths do not exist yet: a study plans its stages before their inputs are made, and
    from another folder than the stages run in (and on another machine: a Ray node with the GPU the head lacks). Path
    options are read as paths and --device by its form only (cuda[:K] not looked for here); every other check stays."""
    global _paths_checked
    before, _paths_checked = _paths_checked, False
    try:
        yield
    finally:
        _paths_checked = before


class PathOption:
    """A path option naming a file, a folder or either (kind); `check` refuses what does not fit."""

    role = ""

    def __init__(self, kind: str) -> None:
        self.kind = kind
        self.__name__ = f"{self.role} {kind}"

    def __call__(self, text: str) -> Path:
        if not text:
            raise argparse.ArgumentTypeError("expected a path, got an empty string")
        p = Path(text)
        if _paths_checked:
            self.check(p, text)
        return p

    def check(self, p: Path, text: str) -> None:
        raise NotImplementedError


class ExistingPath(PathOption):
    """A file or folder (kind) that exists and can be read."""

    role = "existing"

    def check(self, p: Path, text: str) -> None:
        if not p.exists():
            raise argparse.ArgumentTypeError(f"{text} does not exist")
        if self.kind == "file" and p.is_dir():
            raise argparse.ArgumentTypeError(f"{text} is a folder; a file is expected")
        if self.kind == "folder" and not p.is_dir():
            raise argparse.ArgumentTypeError(f"{text} is a file; a folder is expected")
        if not os.access(p, os.R_OK):
            raise argparse.ArgumentTypeError(f"{text} cannot be read (permissions)")

    def bad_values(self, tmp: Path) -> list[str]:
        wrong_kind = {"file": [str(sample_folder(tmp))], "folder": [str(sample_file(tmp))], "path": []}[self.kind]
        return ["", str(tmp / "no such file.h5")] + wrong_kind


class OutputPath(PathOption):
    """A file or folder (kind) to create or add to: not a folder where a file is wanted nor the other way round, under a
    folder that exists or can be created."""

    role = "output"

    def check(self, p: Path, text: str) -> None:
        if self.kind == "folder" and p.exists() and not p.is_dir():
            raise argparse.ArgumentTypeError(f"{text} is a file; a folder is expected (choose another path)")
        if self.kind == "file" and p.is_dir():
            raise argparse.ArgumentTypeError(f"{text} is a folder; a file path is expected, e.g. {p / 'out'}")
        for parent in p.absolute().parents:
            if parent.exists():
                if not parent.is_dir():
                    raise argparse.ArgumentTypeError(f"{parent} is a file, so {text} cannot be created under it")
                if not os.access(parent, os.W_OK | os.X_OK):
                    raise argparse.ArgumentTypeError(f"{parent} is not writable, so {text} cannot be created")
                break

    def bad_values(self, tmp: Path) -> list[str]:
        f = sample_file(tmp)
        wrong_kind = {"file": [str(sample_folder(tmp))], "folder": [str(f)], "path": []}[self.kind]
        return ["", str(f / "below-a-file")] + wrong_kind


class NewFile(OutputPath):
    """A file to create where none is (one there may be a study already under way): OutputPath's checks, then that."""

    role = "new"

    def __init__(self) -> None:
        super().__init__("file")

    def check(self, p: Path, text: str) -> None:
        super().check(p, text)
        if p.exists() or p.is_symlink():
            raise argparse.ArgumentTypeError(f"{text} exists and was left as it is: remove it first, or give another path")

    def bad_values(self, tmp: Path) -> list[str]:
        return super().bad_values(tmp) + [str(sample_file(tmp))]


class ReplaceableFile(ExistingPath):
    """A file to rewrite (a doc whose generated block a script fills): it exists and can be read, and its folder takes
    the new version, which is renamed into place."""

    role = "replaceable"

    def __init__(self) -> None:
        super().__init__("file")

    def check(self, p: Path, text: str) -> None:
        super().check(p, text)
        folder = p.resolve().parent  # a link's target is what is rewritten (write_bytes_atomic)
        if not os.access(folder, os.W_OK | os.X_OK):
            raise argparse.ArgumentTypeError(f"{folder} is not writable, so {text} cannot be replaced")


def sample_file(tmp: Path) -> Path:
    """A file in `tmp` for bad_values (a file where a folder is expected)."""
    f = tmp / "a file"
    f.write_text("not a folder")
    return f


def sample_folder(tmp: Path) -> Path:
    d = tmp / "a folder"
    d.mkdir(exist_ok=True)
    return d


positive_int = Integer(1)
non_negative_int = Integer(0)
seed = Integer(0, SEED_MAX)
episode_count, episode_count_or_none = Integer(1, EPISODES_MAX), Integer(0, EPISODES_MAX)
positive_float = Real(0.0, low_open=True)
non_negative_float = Real(0.0)
finite_float = Real()
fraction = Real(0.0, 1.0, high_open=True)
probability = Real(0.0, 1.0)
input_file, input_dir, input_path = (ExistingPath(k) for k in KINDS)
output_file, output_dir, output_path = (OutputPath(k) for k in KINDS)
new_file, replaceable_file = NewFile(), ReplaceableFile()


class Device:
    """`cpu` or `cuda[:K]`, a CUDA device only where this machine has it: a typo or a missing GPU is refused while
    parsing, before a run folder, an output file or a worker exists (torch would refuse it later, with a traceback).
    `without_cuda` says what to do on a machine without one."""

    def __init__(self, without_cuda: str = "use --device cpu") -> None:
        self.without_cuda = without_cuda
        self.__name__ = "device"

    def __call__(self, text: str) -> str:
        if not DEVICE_FORM.fullmatch(text):
            raise argparse.ArgumentTypeError(f"expected cpu or cuda[:K] (K a GPU's index), got {text!r}")
        kind, colon, index = text.partition(":")
        if kind == "cuda" and _paths_checked:
            import torch

            count = torch.cuda.device_count() if torch.cuda.is_available() else 0
            if not count:
                raise argparse.ArgumentTypeError(f"{text}: this machine has no CUDA device (torch.cuda.is_available() "
                                                 f"is False); {self.without_cuda}")
            if colon and int(index) >= count:
                raise argparse.ArgumentTypeError(f"{text}: this machine has {count} CUDA device(s), cuda:0 to cuda:{count - 1}")
        return text

    def bad_values(self, tmp: Path) -> list[str]:
        import torch

        return ["", "banana", "gpu", "CPU", "cpu:0", "cuda:", "cuda:x", "cuda:-1", "cuda:99999"] + \
            ([] if torch.cuda.is_available() else ["cuda", "cuda:0"])


device = Device()


class DefaultsHelpFormatter(argparse.RawDescriptionHelpFormatter, argparse.ArgumentDefaultsHelpFormatter):
    """The help of every stamp-ms command: the description and epilog as written (usage examples), and argparse's
    "(default: X)" after an option's help, except where there is nothing to show (no default, a flag's False) or
    the help already says its default in its own words."""

    def _get_help_string(self, action: argparse.Action) -> str:
        text = action.help or ""
        # `is`, not `in (None, False)`: 0 == False, and a default of 0 (--seed, --workers) is worth showing
        if action.default is None or action.default is False or action.default == argparse.SUPPRESS or "default" in text.lower():
            return text
        return super()._get_help_string(action)


def run_main(main: Callable[[], int]) -> None:
    """Run a CLI main: StampError -> message and exit 2; Ctrl-C -> exit 130; a closed stdout (`| head`) -> quiet exit."""
    try:
        code = main()
        sys.stdout.flush()  # a closed pipe shows here, inside the handler, rather than at interpreter exit
        sys.exit(code)
    except StampError as e:
        print(f"error: {e}", file=sys.stderr)
        sys.exit(2)
    except KeyboardInterrupt:
        print("\ninterrupted", file=sys.stderr)
        sys.exit(130)
    except BrokenPipeError:
        # The reader went away (`inspect.py FILE | head`): what it wanted was written. Point stdout at /dev/null so
        # that the flush at exit does not raise again (Python's documented recipe); 141 is the shell's SIGPIPE code.
        os.dup2(os.open(os.devnull, os.O_WRONLY), sys.stdout.fileno())
        sys.exit(141)
