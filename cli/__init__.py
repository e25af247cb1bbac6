"""The `swarm` command: every process's and tool's command under one name. It sits at the top
of the package graph: it imports the packages, and nothing imports it."""
