"""`python -m viz ...` is `swarm viz ...`."""

import sys

from swarm.cli import main

sys.exit(main(["viz", *sys.argv[1:]]))
