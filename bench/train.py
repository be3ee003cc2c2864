"""Thin script: `neuroloc bench train`."""

import sys

from neuroloc_ros.cli import main

sys.exit(main(["bench", "train", *sys.argv[1:]]))
