"""The key expressions of a swarm: every message's address, under `swarm/<name>/`."""

from __future__ import annotations

import functools

from swarm.protocol import SHARED_TABLE

ROBOT_KEYS = 4096
"""The keys whose robot id `Keys.robot_of` keeps parsed (several per robot: command, update,
token)."""
CACHED_KEY_CHARS = 64
"""Keys longer than the swarm's root by more than this are parsed each time, not kept: none of
the swarm's own is."""


class Keys:
    """Every key expression of one swarm, all under `swarm/<name>/`."""

    def __init__(self, swarm: str) -> None:
        if not swarm or any(c in swarm for c in "/*$?#"):
            raise ValueError(
                f"--swarm: {swarm!r} is not a valid swarm name (no '/', '*', '$', '?', '#')"
            )
        self.swarm = swarm
        self.root = f"swarm/{swarm}"

    def obs(self, robot: int | str) -> str:
        return f"{self.root}/robot/{robot}/obs"

    def cmd(self, robot: int | str) -> str:
        return f"{self.root}/robot/{robot}/cmd"

    def motion(self, cell: tuple[int, int] | None, robot: int | str) -> str:
        """IR broadcast key; `cell` is the sender's spatial cell, so receivers subscribe nearby."""
        cx, cy = ("*", "*") if cell is None else cell
        return f"{self.root}/ir/{cx}/{cy}/{robot}"

    def update(self, robot: int | str) -> str:
        return f"{self.root}/q/update/{robot}"

    def delta(self, table: int | str) -> str:
        return f"{self.root}/q/delta/{_table_chunk(table)}"

    def table(self, table: int | str) -> str:
        return f"{self.root}/q/table/{_table_chunk(table)}"

    @property
    def tick(self) -> str:
        return f"{self.root}/world/tick"

    @property
    def state(self) -> str:
        return f"{self.root}/world/state"

    @property
    def config(self) -> str:
        return f"{self.root}/world/config"

    @property
    def episode(self) -> str:
        return f"{self.root}/world/episode"

    @property
    def qstats(self) -> str:
        return f"{self.root}/q/stats"

    @property
    def merged(self) -> str:
        return f"{self.root}/q/merged"

    def control(self, robot: int | str) -> str:
        """A robot's fault-injection queryable (link faults act in its own transport stage)."""
        return f"{self.root}/control/robot/{robot}"

    @property
    def launcher(self) -> str:
        """The queryable of the `swarm up` launcher that owns the processes (`swarm inject`)."""
        return f"{self.root}/control/launcher"

    @property
    def hold(self) -> str:
        """The launcher's queryable where the world waits at a tick with scheduled faults."""
        return f"{self.root}/control/hold"

    def alive(self, role: str, robot: int | str | None = None) -> str:
        """Liveliness token of a process: `alive/world`, `alive/qserver`, `alive/robot/<id>`."""
        return f"{self.root}/alive/{role}" + ("" if robot is None else f"/{robot}")

    def robot_of(self, key: str) -> int | None:
        """The robot id in a `.../robot/<id>/...`, `.../update/<id>` or `alive/robot/<id>` key.
        Parsed once per key (the world and the Q service ask it of every command and batch):
        short keys are kept in a bounded cache, as keys come from the network."""
        key = str(key)
        if len(key) - len(self.root) > CACHED_KEY_CHARS:
            return _robot_id(self.root, key)
        return _cached_robot_id(self.root, key)

    def robot_of_ir(self, key: str) -> int | None:
        """The sender id of an IR broadcast key `ir/<cx>/<cy>/<id>`."""
        return parse_id(str(key).rsplit("/", 1)[-1])

    def table_of(self, key: str) -> int | None:
        """The table id of a `q/table/<chunk>` or `q/delta/<chunk>` key."""
        chunk = str(key).rsplit("/", 1)[-1]
        return SHARED_TABLE if chunk == "shared" else parse_id(chunk)


def _robot_id(root: str, key: str) -> int | None:
    parts = key.removeprefix(root + "/").split("/")
    for i, p in enumerate(parts[:-1]):
        if p in ("robot", "update"):
            return parse_id(parts[i + 1])
    return None


_cached_robot_id = functools.lru_cache(maxsize=ROBOT_KEYS)(_robot_id)


def parse_id(chunk: str) -> int | None:
    """The id a key chunk spells, or None. Only the canonical spelling (ASCII digits, no leading
    zero, at most 19) counts, so one id has one key: `07`, a Unicode digit or a 5000-digit
    chunk (beyond what `int()` converts) names no robot."""
    if len(chunk) <= 19 and chunk.isascii() and chunk.isdigit() and chunk == str(int(chunk)):
        return int(chunk)
    return None


def _table_chunk(table: int | str) -> str:
    return "shared" if table in (SHARED_TABLE, "shared") else str(table)
