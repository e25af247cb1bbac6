"""`python -m robots ID ...` is `swarm robot ID ...`."""

import sys

from robots.command import COMMAND
from swarm.args import main

sys.exit(main([COMMAND], prog="python -m robots"))
