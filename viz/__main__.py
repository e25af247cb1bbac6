"""`python -m viz ...` is `swarm viz ...`."""

import sys

from swarm.args import main
from viz.command import COMMAND

sys.exit(main([COMMAND], prog="python -m viz"))
