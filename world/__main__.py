"""`python -m world SCENARIO ...` is `swarm world SCENARIO ...`."""

import sys

from swarm.args import main
from world.command import COMMAND

sys.exit(main([COMMAND], prog="python -m world"))
