"""The node's command line, checked before rcl reads it: each --params-file a small YAML mapping.

rcl's own YAML parser reads whatever file it is given: a binary file or a non-YAML one ends in an
RCLError from `rclpy.init`, and a long list keeps it busy for minutes (its time grows with the
square of the length: 100 s for 330,000 numbers), deaf to SIGINT. A parameter file is a few kB and
the node's longest list has 7 numbers, so a file larger than MAX_PARAMS_FILE_BYTES is refused unread
and one with a list longer than MAX_LIST_LENGTH before rcl sees it.
"""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path

import yaml

from neuroloc_ros.errors import NeuroLocError, first_line

__all__ = ["MAX_LIST_LENGTH", "MAX_PARAMS_FILE_BYTES", "check_params_files", "params_files"]

MAX_PARAMS_FILE_BYTES = 1_000_000
MAX_LIST_LENGTH = 10_000


def params_files(argv: Sequence[str]) -> list[str]:
    """The files named by `--params-file FILE` among the ROS arguments (`--ros-args ... [--]`)."""
    files: list[str] = []
    in_ros_args = False
    args = iter(argv)
    for arg in args:
        if arg == "--ros-args":
            in_ros_args = True
        elif arg == "--":
            in_ros_args = False
        elif in_ros_args and arg == "--params-file":
            files.append(next(args, ""))
    return files


def check_params_file(name: str) -> None:
    """NeuroLocError naming `name` unless it is a readable YAML mapping of at most MAX_PARAMS_FILE_BYTES."""
    path = Path(name)
    where = f"{name}: --params-file"
    try:
        if not path.is_file():
            raise NeuroLocError(f"{where} is not a file" if path.exists() else f"{where}: no such file")
        size = path.stat().st_size
        if size > MAX_PARAMS_FILE_BYTES:
            raise NeuroLocError(
                f"{where} is {size} bytes, more than {MAX_PARAMS_FILE_BYTES} (parameter files are a few kB)"
            )
        with path.open("rb") as handle:
            data = handle.read(MAX_PARAMS_FILE_BYTES + 1)
    except OSError as exc:
        raise NeuroLocError(f"{where} cannot be read ({exc.strerror})") from None
    try:
        content = yaml.load(data.decode("utf-8"), Loader=getattr(yaml, "CSafeLoader", yaml.SafeLoader))
    except UnicodeDecodeError:
        raise NeuroLocError(f"{where} is not text (not UTF-8: a binary file?)") from None
    except yaml.YAMLError as exc:
        mark, problem = getattr(exc, "problem_mark", None), getattr(exc, "problem", None)
        why = f"{problem} at line {mark.line + 1}" if mark is not None and problem else first_line(exc)
        raise NeuroLocError(f"{where} is not YAML ({why})") from None
    except RecursionError:
        raise NeuroLocError(f"{where} is not a parameter file (nested too deeply)") from None
    if not isinstance(content, dict):
        raise NeuroLocError(f"{where} is not a YAML mapping of node names to their ros__parameters")
    pending: list[object] = [content]
    while pending:  # every value, without recursion
        value = pending.pop()
        if isinstance(value, dict):
            pending.extend(value.values())
        elif isinstance(value, list):
            if len(value) > MAX_LIST_LENGTH:
                raise NeuroLocError(f"{where} has a list of {len(value)} values, more than {MAX_LIST_LENGTH}")
            pending.extend(value)


def check_params_files(argv: Sequence[str]) -> None:
    """check_params_file for every --params-file of `argv`."""
    for name in params_files(argv):
        check_params_file(name)
