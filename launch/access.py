"""The router's access control in the secure profile: each identity may only do its own job.

Every process is a client of the router (its rules act only on what passes through it), known
by the common name of its certificate (`swarm keys`). What each may do is listed here from what
its adapter declares (`world/node.py`, `robots/node.py`, `qserver/node.py`, `viz/node.py`,
`launch/launcher.py` and `swarm inject`); the router denies everything else. A message crosses
the router twice, and both crossings are checked: in from its sender (ingress) and out to each
receiver (egress), so a grant names both sides.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

from swarm.keys import Keys
from swarm.transport import robot_identity

EFFECTS: dict[str, tuple[tuple[str, ...], tuple[str, ...]]] = {
    "publish": (("put",), ()),
    "subscribe": (("declare_subscriber",), ("put",)),
    "serve": (("declare_queryable", "reply"), ("query",)),
    "ask": (("query",), ("reply",)),
    "token": (("liveliness_token",), ()),
    "watch": (("declare_liveliness_subscriber",), ("liveliness_token",)),
}
"""What a grant lets through the router, by zenoh's ACL message kinds: (in from the identity,
out to it). A subscriber receives puts, a queryable receives queries and sends replies, a
querier receives replies, a liveliness subscriber receives tokens (their appearance and loss)."""
DECLARATIONS = ("declare_subscriber", "declare_queryable")
"""Sent out to every identity on all of its swarm's keys: who subscribes and who serves. A
publisher that sends only while someone listens (`LazyPublisher`) learns it from them."""


@dataclass(frozen=True)
class Grants:
    """The key expressions one identity may use, by what it does with them."""

    publish: tuple[str, ...] = ()
    subscribe: tuple[str, ...] = ()
    serve: tuple[str, ...] = ()
    """Queryables it declares and answers."""
    ask: tuple[str, ...] = ()
    """Keys it queries."""
    token: tuple[str, ...] = ()
    """Its own liveliness token."""
    watch: tuple[str, ...] = ()
    """Liveliness it watches."""


def grants(keys: Keys, n_robots: int) -> dict[str, Grants]:
    """Every identity of a swarm of `n_robots` robots, and what it may do."""
    tables = keys.table("*")
    found = {
        "world": Grants(
            publish=(keys.obs("*"), keys.tick, keys.state, keys.episode),
            subscribe=(keys.cmd("*"),),
            serve=(keys.config,),
            ask=(tables, keys.hold),  # a restarted world continues after the merged ticks
            token=(keys.alive("world"),),
            watch=(keys.alive("robot", "*"), keys.alive("qserver")),
        ),
        "qserver": Grants(
            publish=(keys.delta("*"), keys.qstats, keys.merged),
            subscribe=(keys.update("*"), keys.tick, keys.episode),
            serve=(tables,),
            ask=(keys.config,),
            token=(keys.alive("qserver"),),
            watch=(keys.alive("robot", "*"), keys.alive("world")),
        ),
        "viewer": Grants(
            subscribe=(keys.state, keys.merged, keys.delta("*"), keys.qstats, keys.episode),
            ask=(keys.config, tables),
            token=(keys.alive("viz"),),
            watch=(keys.alive("**"),),
        ),
        # `swarm up` (progress, faults, the world's holds), `swarm inject`, `swarm robots`
        # (the world's scenario, whether the world is there) and `swarm status`.
        "launcher": Grants(
            subscribe=(keys.episode, keys.qstats, keys.tick, keys.delta("*")),
            serve=(keys.launcher, keys.hold),
            ask=(keys.launcher, keys.control("*"), keys.config),
            token=(keys.alive("finished"),),
            watch=(keys.alive("**"),),
        ),
    }
    for i in range(n_robots):
        found[robot_identity(i)] = Grants(
            publish=(keys.cmd(i), keys.update(i), keys.motion(None, i)),
            subscribe=(keys.obs(i), keys.delta("shared"), keys.delta(i), keys.motion(None, "*")),
            serve=(keys.control(i),),
            ask=(keys.table("shared"), keys.table(i), keys.config),
            token=(keys.alive("robot", i),),
            watch=(keys.alive("qserver"), keys.alive("world")),
        )
    return found


def access_control(keys: Keys, n_robots: int) -> dict[str, list[dict[str, Any]]]:
    """The router's access-control rules, subjects and policies: one subject per identity, by
    its certificate's common name, with a rule per grant and direction."""
    rules: list[dict[str, Any]] = [
        {
            "id": "declarations",
            "messages": list(DECLARATIONS),
            "flows": ["egress"],
            "permission": "allow",
            "key_exprs": [f"{keys.root}/**"],
        }
    ]
    subjects, policies = [], []
    for identity, grant in grants(keys, n_robots).items():
        ids = ["declarations"]
        for kind, (sent, received) in EFFECTS.items():
            exprs = list(getattr(grant, kind))
            for flow, messages in (("ingress", sent), ("egress", received)):
                if exprs and messages:
                    ids.append(f"{identity} {kind} {flow}")
                    rules.append(
                        {
                            "id": ids[-1],
                            "messages": list(messages),
                            "flows": [flow],
                            "permission": "allow",
                            "key_exprs": exprs,
                        }
                    )
        subjects.append({"id": identity, "cert_common_names": [identity]})
        policies.append({"id": identity, "rules": ids, "subjects": [identity]})
    return {"rules": rules, "subjects": subjects, "policies": policies}
