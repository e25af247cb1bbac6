"""The shared score base as a service: it merges every robot's updates into the Q-table."""
