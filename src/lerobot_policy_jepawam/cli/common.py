"""What every `jepawam-*` CLI shares: LeRobot's command line (`--a.b=c`, `--help` listing the config's fields and
their comments, a bare `--name` for a bool `flags.switch()`), a start without LeRobot's torchcodec notice, and bad input
reported in one line; and, for those that run LeRobot's own CLIs (the quickstart, the benchmarks), `run_cli`."""

import argparse
import dataclasses
import logging
import re
import subprocess
import sys
from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path
from typing import NoReturn, TypeVar

import draccus
from lerobot.configs import parser
from lerobot.utils.import_utils import register_third_party_plugins
from lerobot.utils.utils import has_method

T = TypeVar("T")
BIN = Path(sys.executable).parent  # LeRobot's CLIs and ours, installed beside this interpreter

# Where FFmpeg's shared libraries are missing, LeRobot logs torchcodec's failed loads (a traceback per FFmpeg
# version) whenever it picks a default video decoder, the `--help` of a config with a dataset included, and then
# decodes with PyAV, which needs no system FFmpeg. With FFmpeg installed it picks torchcodec and logs nothing.
TORCHCODEC_FALLBACK = "'torchcodec' is installed but cannot be loaded"


def _without_torchcodec_fallback(record: logging.LogRecord) -> bool:
    return TORCHCODEC_FALLBACK not in record.getMessage()


@dataclass
class DatasetPath:
    """The LeRobotDataset to read."""

    repo_id: str
    root: Path | None = None  # a local copy; default: LeRobot's cache ($HF_LEROBOT_HOME/<repo_id>)


@contextmanager
def saved_figure(path: Path, dpi: int = 120, **subplots):
    """`plt.subplots(**subplots)`'s figure and axes to draw on in the block, then laid out and saved to `path`, on
    machines without a display too."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(dpi=dpi, **subplots)
    try:
        yield fig, axes
        fig.tight_layout()
        fig.savefig(path)
    finally:
        plt.close(fig)


def fail(message: str) -> NoReturn:
    """Exit on bad input with argparse's error line, without the usage above it that buries it."""
    raise SystemExit(f"{Path(sys.argv[0]).name}: error: {message}")


def _required_flags(config_class: type, prefix: str = "") -> list[str]:
    """The flags a command line must give: the fields without a default, a dataclass one's own spelt out."""
    flags = []
    for f in dataclasses.fields(config_class):
        if f.default is dataclasses.MISSING and f.default_factory is dataclasses.MISSING:
            nested = dataclasses.is_dataclass(f.type)
            flags += _required_flags(f.type, f"{prefix}{f.name}.") if nested else [f"--{prefix}{f.name}"]
    return flags


def _error_message(err: Exception, config_class: type, args: list[str]) -> str:
    """One line naming the flag, where draccus nests the value's own message (`invalid literal for int()`, a
    config's ValueError) in its own and names a missing dataclass rather than the flag it needs."""
    while isinstance(err.__cause__, draccus.utils.DecodingError):
        err = err.__cause__
    if not isinstance(err, draccus.utils.DecodingError):
        return str(err.__cause__ or err)
    given = {arg.split("=", 1)[0] for arg in args}
    missing = [flag for flag in _required_flags(config_class) if flag not in given]
    if err.message.startswith("Missing required field") and missing:
        return "missing " + ", ".join(missing)
    return f"--{'.'.join(err.key_path)}: {err.__cause__ or err.message}"


def parse(config_class: type[T], args: list[str] | None = None) -> T:
    """`config_class` from the command line (default `sys.argv`) as LeRobot's `parser.wrap()` reads it: `--help`
    scoped to the chosen `.type`s, a `--<field>.path` loaded by the config itself. Bad input exits via `fail`."""
    logging.getLogger("lerobot.utils.import_utils").addFilter(_without_torchcodec_fallback)
    register_third_party_plugins()
    args = sys.argv[1:] if args is None else args
    if "--help" in args or "-h" in args:
        parser.print_scoped_help(config_class, args)
        sys.exit(0)
    try:
        if has_method(config_class, "__get_path_fields__"):
            args = parser.filter_path_args(config_class.__get_path_fields__(), args)
        return draccus.parse(config_class, args=args, exit_on_error=False)
    except (argparse.ArgumentError, draccus.utils.DraccusException, ValueError) as err:
        fail(_error_message(err, config_class, args))


# A record of LeRobot's logging (`init_logging`'s format), possibly behind a progress bar on the same line.
LOG_RECORD = re.compile(r"(INFO|WARNING|ERROR|CRITICAL) \d{4}-\d\d-\d\d [\d:]+ \S+:\d+ (.*)")
PROGRESS = re.compile(r"step:\d|pc_success|Feature cache")
EXPECTED = re.compile(r"Using CPU, this will be slow")  # the quickstart runs on the CPU by design


def _shown(line: str) -> str | None:
    """What a CLI's output line shows on the terminal: LeRobot's own progress records and every warning or error
    record it logs; the libraries' prints, warnings and progress bars stay in the log."""
    record = LOG_RECORD.search(line)
    if record and ((record[1] == "INFO" and PROGRESS.search(record[2]))
                   or (record[1] != "INFO" and not EXPECTED.search(record[2]))):
        return record[0].rstrip()[:240]
    return None


def run_cli(cmd: list[str], log: Path) -> str:
    """Run a CLI, echo its progress and keep all its output in `log`; a failure shows the output's last lines."""
    print("$", " ".join(cmd), flush=True)
    lines = []
    with subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True, bufsize=1) as proc, \
            log.open("w") as sink:
        for line in proc.stdout:
            sink.write(line)
            lines.append(line)
            if shown := _shown(line):
                print("  " + shown, flush=True)
    if proc.returncode != 0:
        raise SystemExit(f"command failed ({proc.returncode}); see {log}:\n{''.join(lines[-40:])}")
    return "".join(lines)
