"""The `neuroloc` command line: one entry point, one module per subcommand."""

import argparse
import errno
import importlib
import logging
import os
import sys
from typing import Any, NoReturn

from neuroloc_ros import __version__
from neuroloc_ros.errors import NeuroLocError

# Each module defines `register(subparsers)`, adding its parsers with `set_defaults(func=...)`;
# `func(args)` returns the process exit code.
COMMAND_MODULES = (
    "neuroloc_ros.export",
    "neuroloc_ros.data.info",
    "neuroloc_ros.synth.cli",
    "neuroloc_ros.capture.cli",
    "neuroloc_ros.training.cli",
    "neuroloc_ros.evaluation.cli",
    "neuroloc_ros.sitemap.cli",
    "neuroloc_ros.saliency",
    "neuroloc_ros.bench",
    "neuroloc_ros.bag_eval",
    "neuroloc_ros.replay",
    "neuroloc_ros.demo",
)


class OneLineParser(argparse.ArgumentParser):
    """An argument parser whose usage errors are one line on stderr (the usage is under --help).

    Subcommand parsers inherit the class (argparse makes them with the parent's type).
    """

    def error(self, message: str) -> NoReturn:
        """Print `PROG: error: MESSAGE (see PROG --help)` and exit with code 2."""
        self.exit(2, f"{self.prog}: error: {message} (see {self.prog} --help)\n")


def build_parser() -> argparse.ArgumentParser:
    """Return the parser with every subcommand registered."""
    parser = OneLineParser(prog="neuroloc", description="NeuroLoc visual localization tools.")
    parser.add_argument("--version", action="version", version=f"neuroloc_ros {__version__}")
    subparsers = parser.add_subparsers(dest="command", required=True, metavar="COMMAND")
    for name in COMMAND_MODULES:
        importlib.import_module(name).register(subparsers)
    return parser


class _ConsoleHandler(logging.StreamHandler):  # type: ignore[type-arg]
    """Writes to sys.stdout, or sys.stderr for `--json` commands, as they are at each record.

    pytest replaces both per test; with `--json` the JSON is all a command's stdout holds.
    """

    def __init__(self) -> None:
        super().__init__()
        self.setFormatter(logging.Formatter("%(message)s"))
        self.to_stderr = False

    @property  # type: ignore[override]
    def stream(self) -> Any:
        return sys.stderr if self.to_stderr else sys.stdout

    @stream.setter
    def stream(self, _value: Any) -> None:
        pass


def configure_logging(json_output: bool = False) -> None:
    """Library code logs to the `neuroloc_ros` logger; the CLI shows its INFO lines on stdout.

    On stderr instead when the command prints JSON (`json_output`).
    """
    logger = logging.getLogger("neuroloc_ros")
    logger.setLevel(logging.INFO)
    handler = next((h for h in logger.handlers if isinstance(h, _ConsoleHandler)), None)
    if handler is None:
        handler = _ConsoleHandler()
        logger.addHandler(handler)
    handler.to_stderr = json_output


def _output_of(args: argparse.Namespace | None) -> str:
    """The file or folder a command writes (its -o/--out/OUT argument), '' when it names none."""
    for name in ("output", "out", "out_dir", "output_dir"):
        value = getattr(args, name, None)
        if value:
            return str(value)
    return ""


def main(argv: list[str] | None = None) -> int:
    """Run one subcommand; user errors end in one line on stderr and exit code 2.

    The parser is built inside the handlers: importing the command modules takes seconds, and a
    Ctrl-C in them is one line too.
    """
    args: argparse.Namespace | None = None
    try:
        args = build_parser().parse_args(argv)
        configure_logging(json_output=bool(getattr(args, "json", False)))
        return int(args.func(args) or 0)
    except NeuroLocError as exc:
        print(f"neuroloc: error: {exc}", file=sys.stderr)
        return 2
    except OSError as exc:  # e.g. an output folder that cannot be written, a full disk
        if exc.errno == errno.EPIPE:  # output piped into e.g. `head`, which stopped reading
            os.dup2(os.open(os.devnull, os.O_WRONLY), sys.stdout.fileno())
            return 0
        where = exc.filename or _output_of(args)
        what = exc.strerror or str(exc) or type(exc).__name__
        print(f"neuroloc: error: {where}: {what}" if where else f"neuroloc: error: {what}", file=sys.stderr)
        return 2
    except KeyboardInterrupt as exc:  # Ctrl-C: one line (what was kept, when the command says)
        print(f"neuroloc: {str(exc) or 'interrupted'}", file=sys.stderr)
        return 130


if __name__ == "__main__":
    sys.exit(main())
