"""The `swarm` command: one subcommand per process, `swarm up` for the whole swarm, and the lab's
tools. Each package declares its own command; this only gathers them."""

from __future__ import annotations

from lab.command import STUDY
from lab.scene import SCENE
from launch.commands import EVAL, INJECT, KEYS, ROBOTS, ROUTER, STATUS, UP
from qserver.command import COMMAND as QSERVER
from robots.command import COMMAND as ROBOT
from swarm import args
from viz.command import COMMAND as VIZ
from world.command import COMMAND as WORLD

COMMANDS = (
    ROUTER, WORLD, QSERVER, ROBOT, ROBOTS, INJECT, UP, STATUS, VIZ, STUDY, EVAL, SCENE, KEYS,
)  # fmt: skip


def main(argv: list[str] | None = None) -> int:
    return args.main(COMMANDS, argv)
