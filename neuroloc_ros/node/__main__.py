"""`python -m neuroloc_ros.node`: the same as the `neuroloc_node` executable."""

import sys

from neuroloc_ros.node.entry import main

sys.exit(main())
