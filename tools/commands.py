"""The two ways every fleetloc command is reached: `fleetloc <command>` (registered on the CLI's
subparsers) and `python -m fleetloc.tools.<module>` (a standalone parser for the same arguments);
and what every command's parser shares: one-line parse errors (Parser), the argparse `type=`
checks of numbers (number and its named instances), the early checks that an output can be
written, and the full datasets the reports default to, found in the data folder (docs/datasets.md)."""

from __future__ import annotations

import argparse
import logging
import math
import os
import re
import sys
import traceback
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

from fleetloc.factors.errors import FleetlocError, one_line

#: errors of reading user files, reported as one line (the traceback with -v)
USER_ERRORS = (FileNotFoundError, NotADirectoryError, IsADirectoryError, PermissionError, EOFError)

#: the environment variable naming the data folder the full datasets are in (docs/datasets.md)
DATA_ENV = "FLEETLOC_DATA"


@dataclass(frozen=True)
class DataDefault:
    """A full public dataset a command defaults to: where it sits in the data folder, what it is,
    where to download it, and the embedded excerpt that runs without it."""

    relative: str
    what: str
    download: str
    sample: str

    def __str__(self) -> str:
        return f"data/{self.relative}"


#: the MRCLAM dataset the reports and identification default to
MRCLAM_DS6 = DataDefault("mrclam/MRCLAM_Dataset6", "MRCLAM dataset 6",
                         "http://asrl.utias.utoronto.ca/datasets/mrclam/ (MRCLAM_Dataset6.zip)", "sample:mrclam6")
#: the TIERS UWB team file
TIERS_PYFG = DataDefault("tiers_uwb_pyfg/tiers.pyfg", "the TIERS UWB team file",
                         "examples/data/tiers.pyfg of github.com/MarineRoboticsGroup/cora", "sample:tiers")
#: how the help of an option defaulting to a full dataset says where it is looked for
DATA_DEFAULT_HELP = f"in the data folder: ${DATA_ENV}, else ./data (docs/datasets.md)"


#: the examples `fleetloc --help` and `fleetloc replay --help` end with
EPILOG = """examples:
  fleetloc demo                                    # server + simulated team on loopback, then the report
  fleetloc serve & fleetloc simulate --robots 5 --speed 4 ; fleetloc replay fleetloc-log --report out/live
  fleetloc report dmls | homography | stereo | mrclam --report DIR
  fleetloc report mrclam --seeds 1,2 --cluster local:2     # its replays as Dask tasks (docs/cluster.md)
  fleetloc replay logs/ --report out/logs                  # a folder of server logs: one summary table
  fleetloc replay sample:mrclam6 --report out/sample
  fleetloc replay ../shared/data/mrclam/MRCLAM_Dataset6 --mode landmarks --report out/ds6-landmarks
  fleetloc replay ../shared/data/mrclam/MRCLAM_Dataset6 --inject-outliers 0.1 --seed 1 --report out/ds6-outliers
  fleetloc replay ../shared/data/posegraph_sesync/intel.g2o
  fleetloc replay "sim:robots=5,duration_s=120,seed=1" --methods isam2,isam2_known_starts,ekf  # exact noise model
  fleetloc replay "sim:robots=5,duration_s=120,seed=0,landmarks=4" --mode landmarks
  fleetloc replay "sim:robots=4,duration_s=60,ranges_only=1"   # a UWB-like team: robots link by ranges alone
  fleetloc replay ../shared/data/tiers_uwb_pyfg/tiers.pyfg --report out/tiers   # real UWB ranges (TIERS)
  fleetloc replay sample:tiers --mode landmarks                  # its first 60 s, embedded
  fleetloc bench replay ../shared/data/mrclam/MRCLAM_Dataset6 --json bench.json
"""


class Parser(argparse.ArgumentParser):
    """An ArgumentParser whose errors are one line (`PROG: error: MESSAGE (see PROG --help)`, exit
    status 2) instead of the usage block and the error. Subparsers inherit the class.

    `checks`: functions of the parsed namespace run after this parser's arguments are all parsed,
    each returning an error message or None: for what only the options together can tell (e.g.
    several --graph overrides that must fit each other)."""

    def __init__(self, *args, **kwargs) -> None:
        super().__init__(*args, **kwargs)
        self.checks: list[Callable[[argparse.Namespace], str | None]] = []

    def parse_known_args(self, args=None, namespace=None):  # type: ignore[override]
        namespace, extras = super().parse_known_args(args, namespace)
        for check in self.checks:
            message = check(namespace)
            if message:
                self.error(message)
        return namespace, extras

    def error(self, message: str):  # type: ignore[override]
        self.exit(2, f"{self.prog}: error: {message} (see {self.prog} --help)\n")


def number(kind: type = float, *, gt: float | None = None, ge: float | None = None, le: float | None = None,
           lt: float | None = None, inf: bool = False, zero: bool = False) -> Callable[[str], float]:
    """An argparse `type=` for a finite number of `kind` (float or int) within the given bounds;
    `inf`: +inf is accepted too (no limit), `zero`: 0 is accepted too whatever the bounds (0 = off).
    NaN never is. A bad value is an ArgumentTypeError naming the value; argparse prefixes the option."""
    bounds = [(gt, ">", lambda v, b: v > b), (ge, ">=", lambda v, b: v >= b), (le, "<=", lambda v, b: v <= b),
              (lt, "<", lambda v, b: v < b)]
    what = "a whole number" if kind is int else "a number"
    rule = " and ".join(f"{op} {b:g}" for b, op, _ in bounds if b is not None)
    if gt is not None and lt is not None or ge is not None and le is not None:  # an interval, e.g. [0, 1]
        lo, hi = (gt, lt) if gt is not None else (ge, le)
        rule = f"in {'(' if gt is not None else '['}{lo:g}, {hi:g}{')' if lt is not None else ']'}"

    def spelled(words: str) -> str:  # "a number > 0", "0 or a number > 2", "a number > 0 or inf"
        return " or ".join(part for part in ("0" if zero else "", f"{words} {rule}".strip(), "inf" if inf else "")
                           if part)

    def parse(text: str):
        try:
            value = kind(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"expected {spelled(what)}, got {text!r}") from None
        if zero and value == 0 or inf and value == math.inf:
            return value
        if not math.isfinite(value):  # NaN, or an infinity not allowed
            finite = what if inf else "a finite number"
            raise argparse.ArgumentTypeError(f"expected {spelled(finite)}, got {text!r}")
        for bound, _, ok in bounds:
            if bound is not None and not ok(value, bound):
                raise argparse.ArgumentTypeError(f"must be {spelled('')}, got {text!r}")
        return value

    parse.__name__ = spelled(what)
    return parse


positive_float = number(float, gt=0)  #: > 0: rates, durations, time scales
non_negative_float = number(float, ge=0)  #: >= 0: timeouts where 0 means "do not wait"
fraction = number(float, ge=0, le=1)  #: in [0, 1]: a fraction of the measurements
positive_int = number(int, ge=1)  #: >= 1: repeats, counts
non_negative_int = number(int, ge=0)  #: >= 0: seeds
team_size = number(int, ge=2)  #: >= 2: a simulated team (a robot alone measures nobody)


def check_writable_dir(option: str, path: str | Path) -> None:
    """Create the folder `path` (and its parents) and check a file can be written in it, before any
    work is done; FleetlocError naming the option and the path otherwise."""
    _check_writable(option, path, file=False)


def check_writable_file(option: str, path: str | Path) -> None:
    """Check that the file `path` can be written (creating its folder), before any work is done; the
    file itself is left as it was. FleetlocError naming the option and the path otherwise."""
    if Path(path).is_dir():
        raise FleetlocError(f"{option} {path}: is a directory, expected a file name")
    _check_writable(option, path, file=True)


def _check_writable(option: str, path: str | Path, *, file: bool) -> None:
    """Create the folder of `path` (`path` itself unless `file`), then transports.server.probe_writable."""
    from fleetloc.transports.server import probe_writable

    try:
        (Path(path).parent if file else Path(path)).mkdir(parents=True, exist_ok=True)
        probe_writable(path, file=file)
    except OSError as exc:
        raise FleetlocError(f"{option} {path}: cannot write there ({exc.strerror or exc})") from exc


def project_root() -> Path | None:
    """The folder holding fleetloc's pyproject.toml, found upwards from this package's files (an
    editable install or a source checkout); None for an installed copy."""
    here = Path(__file__).resolve().parent
    for folder in (here, *here.parents):
        toml = folder / "pyproject.toml"
        if toml.is_file() and re.search(r'(?m)^name\s*=\s*"fleetloc"', toml.read_text(errors="replace")):
            return folder
    return None


def data_folders() -> list[Path]:
    """Where the full datasets are looked for, in order: $FLEETLOC_DATA alone when it is set; else
    ./data, then the data folder of the development checkout (../shared/data beside the project
    root, where the project's CI keeps the datasets)."""
    given = os.environ.get(DATA_ENV)
    if given:
        return [Path(given)]
    folders = [Path("data")]
    root = project_root()
    if root is not None:
        folders.append(root.parent / "shared" / "data")
    return folders


def data_default(dataset: DataDefault) -> str:
    """The path of `dataset` in the first data folder that has it; a FleetlocError (one line: what,
    where it was looked for, where to get it, what runs without it) when none has."""
    folders = data_folders()
    for folder in folders:
        if (folder / dataset.relative).exists():
            return str(folder / dataset.relative)
    looked = folders[0] / dataset.relative  # the user's folder; the development checkout's is not theirs to fill
    raise FleetlocError(f"{dataset.what} not found (looked for {looked}): download it from {dataset.download} "
                        f"into the data folder (${DATA_ENV}, else ./data; docs/datasets.md), give its path, "
                        f"or run on the embedded excerpt {dataset.sample}")


def command_description(text: str | None, prog: str) -> str | None:
    """A module docstring as the description of `prog`: its `python -m fleetloc.tools.X` usage lines
    read `prog` (the command as it was typed, e.g. `fleetloc make-certs`)."""
    return None if text is None else re.sub(r"python -m fleetloc\.tools\.\w+", prog, text)


def add_command(subparsers, name: str, help: str, description: str | None,
                build: Callable[[argparse.ArgumentParser], object], run: Callable[[argparse.Namespace], int]) -> None:
    """Register `name` on the CLI's subparsers: `build(parser)` adds the arguments, `run(args)` runs."""
    p = subparsers.add_parser(name, help=help, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.description = description  # finish_commands rewrites its usage lines for the command as typed
    build(p)
    p.set_defaults(func=run)


def leaf_parsers(parser: argparse.ArgumentParser):
    """Every parser that runs a command (the ones without subcommands of their own)."""
    groups = [a for a in parser._actions if isinstance(a, argparse._SubParsersAction)]
    if not groups:
        yield parser
        return
    for group in groups:
        for sub in dict.fromkeys(group.choices.values()):
            yield from leaf_parsers(sub)


def finish_commands(parser: argparse.ArgumentParser) -> None:
    """On every command: -v/--verbose after the command too; descriptions whose `python -m
    fleetloc.tools.X` usage lines read as the command was typed (`fleetloc X`)."""
    for leaf in leaf_parsers(parser):
        if "-v" not in leaf._option_string_actions:
            leaf.add_argument("-v", "--verbose", action="store_true", default=argparse.SUPPRESS,
                              help="warnings about skipped rows etc. one a line, and the traceback of an error")
        leaf.description = command_description(leaf.description, leaf.prog)


def run_parsed(args: argparse.Namespace) -> int:
    """Run a parsed command (`args.func(args)`) the way every fleetloc entry point does: logging at
    WARNING with -v (the loaders' per-row warnings), ERROR without; an error on bad input
    (FleetlocError, USER_ERRORS) one line `fleetloc: error: ...` with exit status 2, its traceback
    only with -v; Ctrl-C exit status 130; a reader that closed the pipe early (`fleetloc schema | head`)
    ends the command quietly with the shell's SIGPIPE status 141, as Unix tools do."""
    verbose = bool(getattr(args, "verbose", False))
    logging.basicConfig(format="%(levelname)s %(message)s")
    logging.getLogger().setLevel(logging.WARNING if verbose else logging.ERROR)
    try:
        return args.func(args)
    except KeyboardInterrupt:
        print("fleetloc: interrupted", file=sys.stderr)
        return 130
    except BrokenPipeError:
        # the interpreter's exit flush would raise again on the closed pipe (Python's signal docs)
        os.dup2(os.open(os.devnull, os.O_WRONLY), sys.stdout.fileno())
        return 141
    except (FleetlocError, *USER_ERRORS) as exc:
        if verbose:
            traceback.print_exc()
        print(f"fleetloc: error: {one_line(exc)}", file=sys.stderr)
        return 2


def standalone(register: Callable[[object], None], prog: str, argv: list[str] | None = None) -> int:
    """Run a module's registered subcommands from `python -m` (argv as after `fleetloc <group>`)."""
    parser = Parser(prog=prog)
    register(parser.add_subparsers(dest="command", required=True))
    finish_commands(parser)
    return run_parsed(parser.parse_args(argv))
