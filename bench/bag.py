"""Thin script: `neuroloc bench bag`."""

import sys

from neuroloc_ros.cli import main

sys.exit(main(["bench", "bag", *sys.argv[1:]]))
