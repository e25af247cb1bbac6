"""The viewer process (`swarm viz`): streams a running swarm to rerun, live or to a recording."""
