"""Deployment: scenario files, zenoh config files and the launcher of a whole swarm."""
