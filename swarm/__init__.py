"""What every process of the swarm shares: CLI, scenario config, wire protocol, transport."""
