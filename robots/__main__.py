"""`python -m robots ID ...` is `swarm robot ID ...`."""

import sys

from swarm.cli import main

sys.exit(main(["robot", *sys.argv[1:]]))
