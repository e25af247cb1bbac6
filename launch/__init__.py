"""Starting and steering a swarm of processes: `swarm up` and `swarm eval`, the robots' fork
server, fault injection, the run's summary."""
