"""`neuroloc_node`'s entry point: its parameter files are checked before torch and rclpy load.

A file rcl cannot take is refused in a fraction of a second, one line and exit 1; the node module,
which imports torch, rclpy and the model code (about 2 s of a 2-core machine), loads after.
"""

from __future__ import annotations

import sys

from neuroloc_ros.errors import NeuroLocError
from neuroloc_ros.node.launch_args import check_params_files

__all__ = ["main"]


def main(argv: list[str] | None = None) -> int:
    """Entry point of `neuroloc_node`: exit 0 on shutdown, 1 when start-up fails (one error line)."""
    args = argv if argv is not None else sys.argv
    try:
        check_params_files(args)
    except NeuroLocError as exc:
        print(f"neuroloc_node: error: {exc}", file=sys.stderr)
        return 1
    from neuroloc_ros.node.neuroloc_node import serve

    return serve(args)
