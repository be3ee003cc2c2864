"""Thin script: `neuroloc bench soak`."""

import sys

from neuroloc_ros.cli import main

sys.exit(main(["bench", "soak", *sys.argv[1:]]))
