"""Thin script: `neuroloc bench node`."""

import sys

from neuroloc_ros.cli import main

sys.exit(main(["bench", "node", *sys.argv[1:]]))
