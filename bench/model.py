"""Thin script: `neuroloc bench model`."""

import sys

from neuroloc_ros.cli import main

sys.exit(main(["bench", "model", *sys.argv[1:]]))
