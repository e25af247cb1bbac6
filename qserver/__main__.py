"""`python -m qserver ...` is `swarm qserver ...`."""

import sys

from swarm.cli import main

sys.exit(main(["qserver", *sys.argv[1:]]))
