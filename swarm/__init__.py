"""What every process of the swarm shares: CLI, scenario config, wire protocol, transport."""

import os

# Before numpy loads (every process imports this package first): OpenBLAS would otherwise start
# a thread per core that spins while numpy initialises, 0.13 CPU-s of a robot's 0.35 s start-up
# here, and no process of the swarm multiplies matrices large enough to gain from threads.
os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")
