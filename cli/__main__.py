"""`python -m cli ...` is `swarm ...` (how the launcher starts a process it does not fork)."""

import sys

from cli.main import main

sys.exit(main())
