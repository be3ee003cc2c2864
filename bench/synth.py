"""Thin wrapper: `python bench/synth.py [--json]` = `neuroloc bench synth`."""

import sys

from neuroloc_ros.cli import main

sys.exit(main(["bench", "synth", *sys.argv[1:]]))
