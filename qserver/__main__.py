"""`python -m qserver ...` is `swarm qserver ...`."""

import sys

from qserver.command import COMMAND
from swarm.args import main

sys.exit(main([COMMAND], prog="python -m qserver"))
