"""`python -m world SCENARIO ...` is `swarm world SCENARIO ...`."""

import sys

from swarm.cli import main

sys.exit(main(["world", *sys.argv[1:]]))
