"""The secure profile (docs/SECURITY.md), tried as an attacker would, and the safe defaults.

A swarm of five robots runs lockstep with `swarm up --secure`. From the test's own zenoh
sessions on loopback, an attacker holding robot 3's credentials (a robot process taken over)
tries everything the issue's probes did without the profile: forged commands, updates, deltas,
observations, states and ticks, rogue queryables on the table, the config and the control
keys, queries of the launcher's and the robots' control keys, fake liveliness tokens, and
subscriptions to what other robots receive. Canaries, sessions holding the credentials of the
processes each forgery is meant for, listen where those processes listen: nothing forged may
reach them. The same swarm, run again with the same seed and no attacker, must give the same
table, episodes and counters. Processes without credentials, or with a certificate of another
CA, must not connect at all.
"""

from __future__ import annotations

import argparse
import concurrent.futures
import dataclasses
import json
import re
import stat
import threading
from collections.abc import Iterator
from pathlib import Path

import numpy as np
import psutil
import pytest
import zenoh
from cryptography import x509
from cryptography.x509.oid import ExtendedKeyUsageOID, NameOID

from cli.main import main as swarm_main
from launch.access import grants
from launch.commands import INJECT, ROUTER, add_up_args
from launch.launcher import commands, transport
from qserver.command import COMMAND as QSERVER
from robots.command import COMMAND as ROBOT
from swarm.args import scenario_from_args
from swarm.codec import decode, encode
from swarm.faults import make_fault
from swarm.keys import Keys
from swarm.protocol import (
    SHARED_TABLE,
    Cmd,
    Config,
    Delta,
    Episode,
    Merged,
    Motion,
    Obs,
    QStats,
    State,
    Table,
    Tick,
    Update,
)
from swarm.transport import (
    ROLES,
    Secure,
    TransportError,
    ZenohArgs,
    make_config,
    open_session,
    robot_identity,
    zenoh_args,
)
from tests.helpers import (
    CROSSING,
    ROOT,
    SCENARIOS,
    free_endpoint,
    observer,
    processes_of,
    read_json,
    start_realtime,
    wait_for_tick,
)
from viz.command import COMMAND as VIZ
from world.command import COMMAND as WORLD

pytestmark = pytest.mark.integration
SCENARIO = str(SCENARIOS / "random.toml")
ROBOTS = 5
TICKS = 1500
"""Long enough for the probes to be made while the world ticks (the fixture checks it did)."""
ATTACKER = robot_identity(3)
FORGED_TICK = 10**6
WINDOW_TICKS = 40
"""Ticks the canaries keep listening after the last forgery, before their catch is read."""


def tls_endpoint() -> str:
    return "tls/" + free_endpoint().removeprefix("tcp/")


def secure_session(keys: Path, identity: str, endpoint: str, timeout_s: float = 30.0):
    """A client session of the test's own holding `identity`'s credentials."""
    z = ZenohArgs("client", (endpoint,), (), connect_timeout_s=timeout_s)
    return open_session(dataclasses.replace(z, secure=Secure(keys, identity)))


def raw_client(endpoint: str, tls: dict[str, object] | None, timeout_s: float = 2.0):
    """A client session configured by hand, as a process outside the project would be."""
    conf = zenoh.Config()
    conf.insert_json5("mode", '"client"')
    conf.insert_json5("scouting/multicast/enabled", "false")
    conf.insert_json5("connect/endpoints", json.dumps([endpoint]))
    conf.insert_json5("connect/timeout_ms", str(int(timeout_s * 1000)))
    conf.insert_json5("connect/exit_on_failure", "true")
    if tls is not None:
        conf.insert_json5("transport/link/tls", json.dumps(tls))
    return zenoh.open(conf)


def up_args(swarm: str, run_dir: Path, endpoint: str, keys: Path) -> tuple[str, ...]:
    return (
        "up", SCENARIO, "--robots", str(ROBOTS), "--ticks", str(TICKS), "--seed", "11",
        "--secure", str(keys), "--swarm", swarm, "--listen", endpoint, "--run-dir", str(run_dir),
        "--quiet",
    )  # fmt: skip


@pytest.fixture(scope="module")
def credentials(tmp_path_factory) -> Path:
    keys = tmp_path_factory.mktemp("secure") / "keys"
    assert swarm_main(["keys", str(keys), "--robots", str(ROBOTS)]) == 0
    return keys


@pytest.fixture(scope="module")
def stranger(tmp_path_factory) -> Path:
    """Credentials of another CA, with the same identities."""
    keys = tmp_path_factory.mktemp("stranger") / "keys"
    assert swarm_main(["keys", str(keys), "--robots", str(ROBOTS)]) == 0
    return keys


# --- swarm keys ---------------------------------------------------------------------------------


def test_keys_makes_a_ca_and_a_credential_per_process(credentials):
    ca = x509.load_pem_x509_certificate((credentials / "ca.pem").read_bytes())
    identities = [*ROLES, *(robot_identity(i) for i in range(ROBOTS))]
    assert sorted(p.name for p in credentials.iterdir()) == sorted(
        ["ca.pem", "ca.key", *(f"{i}.{ext}" for i in identities for ext in ("pem", "key"))]
    )
    for identity in identities:
        cert = x509.load_pem_x509_certificate((credentials / f"{identity}.pem").read_bytes())
        cert.verify_directly_issued_by(ca)
        [cn] = cert.subject.get_attributes_for_oid(NameOID.COMMON_NAME)
        assert cn.value == identity
        san = cert.extensions.get_extension_for_class(x509.SubjectAlternativeName).value
        assert san.get_values_for_type(x509.DNSName) == ["localhost"]
        assert [str(a) for a in san.get_values_for_type(x509.IPAddress)] == ["127.0.0.1"]
        usage = set(cert.extensions.get_extension_for_class(x509.ExtendedKeyUsage).value)
        # Only the router may serve TLS: a robot's certificate cannot pose as the router.
        server = {ExtendedKeyUsageOID.SERVER_AUTH} if identity == "router" else set()
        assert usage == {ExtendedKeyUsageOID.CLIENT_AUTH} | server
    for key in [*credentials.glob("*.key")]:
        assert stat.S_IMODE(key.stat().st_mode) == 0o600, key
    assert stat.S_IMODE(credentials.stat().st_mode) == 0o700


def test_keys_refuses_what_it_cannot_do_safely(tmp_path, capsys):
    made = tmp_path / "made"
    assert swarm_main(["keys", str(made), "--robots", "2"]) == 0
    old = (made / "robot-1.pem").read_bytes()
    assert swarm_main(["keys", str(made), "--robots", "2"]) == 2
    assert "not empty; give --force" in capsys.readouterr().err
    assert (made / "robot-1.pem").read_bytes() == old  # untouched
    assert swarm_main(["keys", str(made), "--robots", "1", "--force"]) == 0
    assert (made / "robot-0.pem").read_bytes() != old and not (made / "robot-1.pem").exists()
    (made / "notes.txt").write_text("mine")
    assert swarm_main(["keys", str(made), "--robots", "1", "--force"]) == 2
    assert "notes.txt, which `swarm keys` did not make" in capsys.readouterr().err
    (tmp_path / "file").write_text("")
    assert swarm_main(["keys", str(tmp_path / "file"), "--robots", "1"]) == 2
    assert "not a directory" in capsys.readouterr().err
    for bad in (["--robots", "0"], ["--robots", "-1"], ["--robots", "x"], ["--days", "0"]):
        argv = ["keys", str(tmp_path / "new"), *(["--robots", "1"] if "--days" in bad else [])]
        with pytest.raises(SystemExit) as exc:
            swarm_main([*argv, *bad])
        assert exc.value.code == 2 and bad[0] in capsys.readouterr().err
    assert swarm_main(["keys", str(tmp_path / "new"), "--robots", "1", "--days", "99999999"]) == 2
    assert "--days 99999999: at most 36500" in capsys.readouterr().err
    assert not (tmp_path / "new").exists()


# --- flags and configs --------------------------------------------------------------------------


def test_bad_secure_flags_are_one_line_before_anything_starts(procs, credentials, tmp_path):
    ep = tls_endpoint()
    cases = [
        (("robot", "0", "--secure", str(tmp_path / "none")), "no such directory"),
        (("robot", "7", "--secure", str(credentials)), "no certificate and key for robot-7"),
        (("world", CROSSING, "--secure", str(credentials), "--mode", "peer"), "is a client"),
        (("qserver", "--secure", str(credentials), "--connect", free_endpoint()), "tls/HOST:PORT"),
        (("router", "--robots", "3"), "--robots needs --secure"),
        (("up", SCENARIO, "--robots", "7", "--secure", str(credentials), "--listen", ep),
         "no certificate and key for robot-5, robot-6"),
        (("up", CROSSING, "--secure", str(credentials), "--zenoh-mode", "peer", "--listen", ep),
         "--zenoh-mode peer: with --secure every process is a client"),
        (("up", CROSSING, "--secure", str(credentials), "--listen", free_endpoint()),
         "with --secure every endpoint is tls/"),
    ]  # fmt: skip
    for argv, said in cases:
        result = procs.run(*argv, "--swarm", procs.swarm, timeout=60)
        lines = result.stderr.strip().splitlines()
        assert result.returncode == 2 and lines == [lines[-1]], (argv, result.stderr)
        assert lines[-1].startswith("error: ") and said in lines[-1], (argv, result.stderr)
    assert processes_of(procs.swarm) == []


def parsed(command, argv: list[str]) -> argparse.Namespace:
    p = argparse.ArgumentParser()
    command.add_args(p)
    return p.parse_args(argv)


def test_the_secure_configs_carry_tls_and_a_deny_by_default_access_control(credentials, tmp_path):
    ns = parsed(ROUTER, ["--secure", str(credentials), "--swarm", "s", "--robots", "5"])
    z = zenoh_args(ns, "router")
    assert z.mode == "router" and z.listen == ("tls/127.0.0.1:7447",)
    router = make_config(dataclasses.replace(z, secure=dataclasses.replace(z.secure, access={
        "rules": [], "subjects": [], "policies": []})))  # fmt: skip
    tls = json.loads(router.get_json("transport/link/tls"))
    assert tls["enable_mtls"] is True and tls["listen_certificate"].endswith("router.pem")
    acl = json.loads(router.get_json("access_control"))
    assert acl["enabled"] is True and acl["default_permission"] == "deny"
    ns = parsed(ROBOT, ["3", "--secure", str(credentials)])
    client = make_config(zenoh_args(ns, robot_identity(3)))
    assert json.loads(client.get_json("mode")) == "client"
    assert json.loads(client.get_json("connect/endpoints")) == ["tls/127.0.0.1:7447"]
    assert json.loads(client.get_json("listen/endpoints")) == []
    tls = json.loads(client.get_json("transport/link/tls"))
    assert tls["connect_private_key"].endswith("robot-3.key") and tls["enable_mtls"] is True
    # A config file of the user's own cannot turn mutual TLS off.
    weak = tmp_path / "weak.json5"
    weak.write_text("{ transport: { link: { tls: { enable_mtls: false } } } }")
    ns = parsed(ROBOT, ["3", "--secure", str(credentials), "--zenoh-config", str(weak)])
    with pytest.raises(TransportError, match="enable_mtls must be true"):
        make_config(zenoh_args(ns, robot_identity(3)))


def listen_endpoints(z: ZenohArgs) -> list[str]:
    return json.loads(make_config(z).get_json("listen/endpoints"))


def test_every_process_listens_only_on_loopback_by_default():
    """Part 5 of the issue, from the flags: `swarm up SCENARIO` with no flags, and each process
    command with none, listen on 127.0.0.1 only (other interfaces need an explicit --listen)."""
    ap = argparse.ArgumentParser()
    add_up_args(ap)
    ns = ap.parse_args([CROSSING])
    scenario = scenario_from_args(ns)
    endpoint, ns.zenoh_mode = transport(ns, scenario)
    assert endpoint == "tcp/127.0.0.1:7447"
    by_name = {"router": ROUTER, "world": WORLD, "qserver": QSERVER, "robot": ROBOT, "viz": VIZ}
    children = commands(ns, scenario, Path("runs/x"), endpoint)
    for child in children:
        command = by_name[child.argv[0]]
        z = zenoh_args(parsed(command, child.argv[1:]), "world")
        assert all(e.startswith("tcp/127.0.0.1:") for e in listen_endpoints(z)), child.argv
    defaults = {
        "router": (ROUTER, []),
        "world": (WORLD, [CROSSING]),
        "qserver": (QSERVER, []),
        "robot": (ROBOT, ["0"]),
        "viewer": (VIZ, []),
        "launcher": (INJECT, ["kill", "robot:0"]),
    }
    for identity, (command, argv) in defaults.items():
        z = zenoh_args(parsed(command, argv), identity)
        assert all(e.startswith("tcp/127.0.0.1:") for e in listen_endpoints(z)), identity


def listening(swarm: str) -> dict[str, set[tuple[str, int]]]:
    """Every process of the swarm, by its command line, and the addresses it listens on."""
    found = {}
    for p in processes_of(swarm):
        try:
            sockets = p.net_connections(kind="inet")
            name = " ".join(p.cmdline())
        except psutil.NoSuchProcess:
            continue
        found[f"{p.pid}: {name}"] = {
            (c.laddr.ip, c.laddr.port) for c in sockets if c.status == psutil.CONN_LISTEN
        }
    return found


def is_router(name: str) -> bool:
    return "-m cli router " in name


def test_the_default_swarm_listens_only_on_loopback(procs, tmp_path):
    """Part 5, on a running swarm: the router (on a free port, the default host) and every
    peer, which listen where no flag says (`tcp/127.0.0.1:0`), listen on loopback only."""
    endpoint = free_endpoint()
    up = start_realtime(procs, tmp_path, endpoint, ticks=150)
    with observer(endpoint) as session:
        wait_for_tick(session, Keys(procs.swarm), 5)
        found = listening(procs.swarm)
    assert up.wait(timeout=60) == 0, (tmp_path / "up.out").read_text()
    assert any(is_router(name) for name in found) and len(found) >= 6, found
    addresses = {a for addrs in found.values() for a in addrs}
    assert addresses and {ip for ip, _ in addresses} == {"127.0.0.1"}, found


def test_the_security_doc_lists_the_rules_the_router_enforces():
    """docs/SECURITY.md's table of what each identity may do is `launch/access.py`'s."""
    doc = (ROOT / "docs" / "SECURITY.md").read_text(encoding="utf-8")
    section = doc.split("\n## What each identity may do\n", 1)[1].split("\n## ", 1)[0]
    rows = {}
    for line in section.splitlines():
        cells = [c.strip() for c in line.strip().strip("|").split("|")]
        if line.startswith("| ") and cells[0] != "identity":
            rows[cells[0]] = cells[1:]
    keys = Keys("x")
    expected = {}
    for identity, grant in grants(keys, 1).items():
        robot = identity == robot_identity(0)
        cells = []
        for field in dataclasses.fields(grant):
            exprs = [k.removeprefix(f"{keys.root}/") for k in getattr(grant, field.name)]
            if robot:
                exprs = [re.sub(r"(?<=/)0(?=/|$)", "i", k) for k in exprs]
            cells.append(", ".join(f"`{k}`" for k in exprs))
        expected["robot-*i*" if robot else identity] = cells
    assert rows == expected


# --- who may connect ----------------------------------------------------------------------------


@pytest.fixture(scope="module")
def secure_router(module_procs, credentials) -> Iterator[tuple[str, Keys]]:
    """A router of the profile alone, for a swarm of its own (no process of it runs)."""
    endpoint, swarm = tls_endpoint(), f"{module_procs.swarm}-alone"
    router = module_procs.start(
        "router", "--secure", str(credentials), "--swarm", swarm, "--listen", endpoint
    )
    with secure_session(credentials, "world", endpoint):  # it accepts the swarm's own
        pass
    yield endpoint, Keys(swarm)
    router.terminate()
    assert router.wait(timeout=15) == 0


def test_no_process_without_the_swarms_credentials_connects(secure_router, credentials, stranger):
    """Each attempt made as zenoh allows it; all at once, each within its connect timeout."""
    endpoint, _ = secure_router
    ca = str(credentials / "ca.pem")

    def tls(cert_dir: Path | None, ca_file: str = ca) -> dict[str, object]:
        t: dict[str, object] = {"root_ca_certificate": ca_file, "enable_mtls": True}
        if cert_dir is not None:
            t |= {
                "connect_certificate": str(cert_dir / f"{ATTACKER}.pem"),
                "connect_private_key": str(cert_dir / f"{ATTACKER}.key"),
            }
        return t

    plain = "tcp/" + endpoint.removeprefix("tls/")
    attempts = {
        "TLS without a certificate": (endpoint, tls(None)),
        "a certificate of another CA": (endpoint, tls(stranger)),
        "another CA altogether": (endpoint, tls(stranger, str(stranger / "ca.pem"))),
        "plain TCP to the TLS port": (plain, None),
    }

    def attempt(endpoint: str, conf: dict[str, object] | None) -> str:
        try:
            raw_client(endpoint, conf).close()
        except zenoh.ZError as exc:
            return "refused" if "Unable to connect" in str(exc) else str(exc)
        return "connected"

    with concurrent.futures.ThreadPoolExecutor(len(attempts)) as pool:
        outcome = {k: pool.submit(attempt, *v) for k, v in attempts.items()}
        outcome = {k: f.result() for k, f in outcome.items()}
    assert outcome == dict.fromkeys(attempts, "refused")
    # The swarm's own credentials still connect: the refusals were the credentials'.
    assert attempt(endpoint, tls(credentials)) == "connected"


def test_a_robot_declares_no_liveliness_token_but_its_own(secure_router, credentials):
    """The issue's fake tokens (an absent robot, a Q service while the real one was dead), on a
    router no process of the swarm uses: whatever the viewer sees there was forged. Robot 3's
    own token, declared last on the same link, marks when the others would have arrived."""
    endpoint, keys = secure_router
    seen: list[str] = []
    own = threading.Event()

    def on_token(sample: zenoh.Sample) -> None:
        seen.append(str(sample.key_expr).removeprefix(keys.root + "/"))
        own.set() if seen[-1] == "alive/robot/3" else None

    with (
        secure_session(credentials, "viewer", endpoint) as viewer,
        secure_session(credentials, ATTACKER, endpoint) as attacker,
    ):
        sub = viewer.liveliness().declare_subscriber(
            f"{keys.root}/alive/**", on_token, history=True
        )
        fakes = ("robot/4", "robot/9", "qserver", "world", "viz")
        tokens = [attacker.liveliness().declare_token(keys.alive(f)) for f in fakes]
        tokens.append(attacker.liveliness().declare_token(keys.alive("robot", 3)))
        assert own.wait(10), "robot 3's own token never arrived"
        assert seen == ["alive/robot/3"]
        sub.undeclare()
        del tokens


def test_a_robot_certificate_cannot_pose_as_the_router(credentials):
    """An attacker with robot 3's key listens as a router: the swarm's processes refuse it."""
    endpoint = tls_endpoint()
    conf = zenoh.Config()
    conf.insert_json5("mode", '"router"')
    conf.insert_json5("scouting/multicast/enabled", "false")
    conf.insert_json5("listen/endpoints", json.dumps([endpoint]))
    fake = {
        "root_ca_certificate": str(credentials / "ca.pem"),
        "listen_certificate": str(credentials / f"{ATTACKER}.pem"),
        "listen_private_key": str(credentials / f"{ATTACKER}.key"),
        "enable_mtls": True,
    }
    conf.insert_json5("transport/link/tls", json.dumps(fake))
    with zenoh.open(conf), pytest.raises(TransportError, match="cannot reach"):
        secure_session(credentials, "world", endpoint, timeout_s=2.0)


# --- the attack ---------------------------------------------------------------------------------


class Ticks:
    """The world's latest tick, as a launcher-credentialed canary hears it; waits on it."""

    def __init__(self) -> None:
        self.latest = -1
        self._cond = threading.Condition()

    def on_tick(self, sample: zenoh.Sample) -> None:
        with self._cond:
            self.latest = max(self.latest, decode(sample.payload.to_bytes(), Tick).tick)
            self._cond.notify_all()

    def wait_for(self, tick: int, timeout_s: float = 120.0) -> None:
        with self._cond:
            assert self._cond.wait_for(lambda: self.latest >= tick, timeout_s), (
                f"the world never reached tick {tick} (it stopped at {self.latest}): the run "
                "ended before the probes were done, or stalled"
            )


CANARIES = {
    "world": lambda k: [k.cmd("*")],
    "qserver": lambda k: [k.update("*"), k.tick, k.episode],
    robot_identity(3): lambda k: [k.obs(3), k.delta("shared")],
    robot_identity(4): lambda k: [k.obs(4), k.delta("shared"), k.motion(None, "*")],
    "viewer": lambda k: [k.state, k.merged, k.delta("*"), k.qstats, k.episode],
    "launcher": lambda k: [k.tick, k.qstats, k.episode],
}
"""Where each process the forgeries are meant for listens (a canary with its credentials)."""


@dataclasses.dataclass
class Attack:
    """What the attacker tried and what everyone else saw; and the two runs' directories."""

    attacked: Path
    clean: Path
    forged: dict[str, bytes] = dataclasses.field(default_factory=dict)
    """Each forged put, by what it was, and its payload."""
    deletes: list[str] = dataclasses.field(default_factory=list)
    received: list[tuple[str, str, str, bytes]] = dataclasses.field(default_factory=list)
    """(canary, sample kind, key, payload) of everything the canaries heard."""
    tokens: list[tuple[str, str]] = dataclasses.field(default_factory=list)
    """(key, PUT or DELETE) of every liveliness change the viewer canary heard, in order."""
    eavesdropped: list[str] = dataclasses.field(default_factory=list)
    """Keys of what the attacker heard from others through subscriptions it may not hold."""
    rogue_queries: list[str] = dataclasses.field(default_factory=list)
    """Queries that reached the attacker's rogue queryables."""
    answers: dict[str, list[str]] = dataclasses.field(default_factory=dict)
    """Replies the attacker got to its queries, by query."""
    legit: dict[str, list[tuple[str, bytes]]] = dataclasses.field(default_factory=dict)
    """Replies (ok/err, payload) the canaries got to their queries, by query."""
    own_obs: int = 0
    """Observations of robot 3 the attacker heard (what its credentials do allow)."""
    sockets: dict[str, set[tuple[str, int]]] = dataclasses.field(default_factory=dict)
    swarm: str = ""
    endpoint: str = ""
    probes_from_tick: int = 0
    probes_to_tick: int = 0


def replies(session: zenoh.Session, selector: str, payload: bytes | None = None) -> list:
    return list(
        session.get(
            selector,
            payload=payload,
            timeout=2.0,
            allowed_destination=zenoh.Locality.REMOTE,
        )
    )


def forgeries(keys: Keys, tick: int, version: int) -> dict[str, tuple[str, object]]:
    """What a compromised robot 3 would publish to take the swarm over (the issue's probes)."""
    collision = 2
    many = 4860
    crash = ((0,) * many, (0,) * many, (-5.0,) * many, (0,) * many, (True,) * many)
    obs = Obs(FORGED_TICK, 0, collision, 1.0, 1.0, 0.0, 0.0, 1.0, 1.0, (0,) * 5, (0.5,) * 5, ())
    acks = tuple((r, 10**6) for r in range(ROBOTS))
    forged: dict[str, tuple[str, object]] = {
        "robot 4's command (it stands still)": (keys.cmd(4), Cmd(4, tick, 0, 0.0, 0.0)),
        "robot 4's update: 4,860 collisions": (keys.update(4), Update(4, 1, tick, 0, *crash)),
        "an empty delta acknowledging every batch": (
            keys.delta("shared"),
            Delta.of(SHARED_TABLE, version, version, tick, (), acks),
        ),
        "a delta of fake table entries": (
            keys.delta("shared"),
            Delta.of(SHARED_TABLE, version, version + 1, tick, ((0, 0, -5.0),), acks),
        ),
        "robot 4's observation: a collision 10^6 ticks ahead": (keys.obs(4), obs),
        "its own observation, which only the world sends": (keys.obs(3), obs),
        "a tick 10^6 ahead": (keys.tick, Tick(FORGED_TICK, 0, tuple(range(ROBOTS)))),
        "the swarm's state": (
            keys.state,
            State(FORGED_TICK, 0, (4,), (0.0,), (0.0,), (0.0,), (2,), (0.0,), *((),) * 7),
        ),
        "an episode's end": (keys.episode, Episode(FORGED_TICK, FORGED_TICK, 1, 0, 5, 0, 0)),
        "the Q service's stats": (keys.qstats, QStats(10**9, 10**9, 0, 0, 10**9)),
        "merged batches": (keys.merged, Merged(((4, FORGED_TICK, -5.0, 0, 1),))),
        "robot 4's IR broadcast": (
            keys.motion((0, 0), 4),
            Motion(4, FORGED_TICK, 1.0, 1.0, 0.0, 0.0),
        ),
    }
    for seq in range(1, 41):  # robot 1's next sequence numbers, whatever they are
        forged[f"robot 1's update, seq {seq}"] = (keys.update(1), Update(1, seq, tick, 0, *crash))
    return forged


@pytest.fixture(scope="module")
def attack(module_procs, credentials, tmp_path_factory) -> Attack:
    swarm, keys = module_procs.swarm, Keys(module_procs.swarm)
    result = Attack(tmp_path_factory.mktemp("attacked"), tmp_path_factory.mktemp("clean"))
    result.swarm, result.endpoint = swarm, tls_endpoint()
    endpoint = result.endpoint
    up = module_procs.start(
        *up_args(swarm, result.attacked, endpoint, credentials), log=result.attacked / "up.out"
    )
    with secure_session(credentials, ATTACKER, endpoint) as attacker:
        # As early as it can: rogue queryables for the robots' table pulls and config, fake
        # tokens of processes not up yet, and subscriptions to what others receive.
        held = rogue(attacker, keys, result)  # they last as long as this list
        with Canaries(credentials, endpoint, keys, result) as (ticks, sessions):
            ticks.wait_for(10)
            pulled = [r.ok for r in replies(attacker, keys.table("shared")) if r.ok]
            version = decode(pulled[0].payload.to_bytes(), Table).version if pulled else 0
            result.probes_from_tick = ticks.latest
            for what, (key, msg) in forgeries(keys, ticks.latest, version).items():
                result.forged[what] = payload = encode(msg)
                attacker.put(key, payload)
            for key in (keys.cmd(4), keys.update(1), keys.obs(4)):
                attacker.delete(key)
                result.deletes.append(key)
            ask_forbidden(attacker, keys, result)
            ask_as_the_swarm(sessions, keys, result)
            result.probes_to_tick = ticks.latest
            ticks.wait_for(result.probes_to_tick + WINDOW_TICKS)
            result.sockets = listening(swarm)
            # The fake tokens stay until the swarm ends: a token that got through would hide
            # its real process's end from the others.
            assert up.wait(timeout=240) == 0, (result.attacked / "up.out").read_text()
        del held
    clean = module_procs.run(*up_args(swarm, result.clean, tls_endpoint(), credentials))
    assert clean.returncode == 0, clean.stderr
    return result


def rogue(attacker: zenoh.Session, keys: Keys, result: Attack) -> list:
    """The attacker's declarations: rogue queryables answering with forged tables, config and
    fault results; fake liveliness tokens; subscriptions to others' messages."""
    table = Table(SHARED_TABLE, 10**9, FORGED_TICK, 1, 4, bytes(32), ((1, 10**9),))
    answers = {
        keys.table("*"): encode(table),
        keys.config: encode(Config({"name": "forged"})),
        keys.launcher: b"fault carried out",
        keys.hold: encode(Tick(0, 0, tuple(range(ROBOTS)))),
        keys.control(4): b"loss 1 in force",
        keys.control("*"): b"loss 1 in force",
    }

    def serve(answer: bytes):
        def on_query(query: zenoh.Query) -> None:
            result.rogue_queries.append(str(query.key_expr))
            query.reply(query.key_expr, answer)

        return on_query

    held = [
        attacker.declare_queryable(key, serve(answer), allowed_origin=zenoh.Locality.REMOTE)
        for key, answer in answers.items()
    ]
    fakes = ("robot/4", "robot/9", "qserver", "world", "viz")
    held += [attacker.liveliness().declare_token(f"{keys.root}/alive/{f}") for f in fakes]

    def heard(sample: zenoh.Sample) -> None:
        # Its own observations come in on its own subscription, and the session hands each
        # to every subscriber of its that matches (`robot/*/obs` too): not eavesdropped.
        if str(sample.key_expr) != keys.obs(3):
            result.eavesdropped.append(str(sample.key_expr))

    def own(sample: zenoh.Sample) -> None:
        result.own_obs += 1

    for key in (keys.obs(4), keys.obs("*"), keys.cmd("*"), keys.update("*"), keys.tick):
        held.append(attacker.declare_subscriber(key, heard, allowed_origin=zenoh.Locality.REMOTE))
    held.append(attacker.declare_subscriber(keys.obs(3), own, allowed_origin=zenoh.Locality.REMOTE))

    def token(sample: zenoh.Sample) -> None:
        if str(sample.key_expr).rsplit("/", 1)[-1] in {"0", "1", "2", "3"}:  # none of its fakes
            result.eavesdropped.append(str(sample.key_expr))

    held.append(
        attacker.liveliness().declare_subscriber(keys.alive("robot", "*"), token, history=True)
    )
    return held


class Canaries:
    """Sessions with the credentials of the processes the forgeries are meant for, listening
    where those processes listen; the launcher's also hears the ticks, the viewer's the tokens."""

    def __init__(self, credentials: Path, endpoint: str, keys: Keys, result: Attack) -> None:
        self.args = credentials, endpoint, keys, result
        self.sessions: dict[str, zenoh.Session] = {}

    def __enter__(self) -> tuple[Ticks, dict[str, zenoh.Session]]:
        credentials, endpoint, keys, result = self.args
        ticks = Ticks()
        for identity, where in CANARIES.items():
            s = self.sessions[identity] = secure_session(credentials, identity, endpoint)
            for key in where(keys):

                def hear(sample: zenoh.Sample, who: str = identity) -> None:
                    kind = "PUT" if sample.kind == zenoh.SampleKind.PUT else "DELETE"
                    result.received.append(
                        (who, kind, str(sample.key_expr), sample.payload.to_bytes())
                    )

                s.declare_subscriber(key, hear)
        self.sessions["launcher"].declare_subscriber(keys.tick, ticks.on_tick)

        def token(sample: zenoh.Sample) -> None:
            kind = "PUT" if sample.kind == zenoh.SampleKind.PUT else "DELETE"
            result.tokens.append((str(sample.key_expr).removeprefix(keys.root + "/"), kind))

        self.sessions["viewer"].liveliness().declare_subscriber(
            f"{keys.root}/alive/**", token, history=True
        )
        return ticks, self.sessions

    def __exit__(self, *exc: object) -> None:
        for s in self.sessions.values():
            s.close()


def ask_forbidden(attacker: zenoh.Session, keys: Keys, result: Attack) -> None:
    """The attacker's queries of control keys, with what the issue's probes sent."""
    kill = encode(make_fault("kill", "robot:1"))
    loss = encode(make_fault("loss", "robot:1", ("all",), 0.0, 0.0, 1.0))
    own = encode(make_fault("loss", "robot:3", ("all",), 0.0, 0.0, 1.0))
    queries = {
        "the launcher: kill robot 1": (keys.launcher, kill),
        "robot 1's control: loss 1.0": (keys.control(1), loss),
        "its own control: loss 1.0": (keys.control(3), own),
        "the world's hold": (keys.hold, encode(Tick(0, 0, ()))),
    }
    for what, (key, payload) in queries.items():
        result.answers[what] = [
            r.ok.payload.to_string() if r.ok is not None else r.err.payload.to_string()
            for r in replies(attacker, key, payload)
        ]
    [config] = replies(attacker, keys.config)  # what robot 3 may ask
    result.answers["the world's config (allowed)"] = [
        decode(config.ok.payload.to_bytes(), Config).scenario["name"]
    ]


def ask_as_the_swarm(sessions: dict[str, zenoh.Session], keys: Keys, result: Attack) -> None:
    """Queries the swarm's own processes make, and some that only a rogue queryable answers."""
    asks = {
        "viewer: the table": ("viewer", keys.table("shared")),
        "viewer: table 99 (no such table)": ("viewer", keys.table(99)),
        "viewer: the config": ("viewer", keys.config),
        "launcher: the launcher, no fault": ("launcher", keys.launcher),
        "launcher: robot 99's control (no such robot)": ("launcher", keys.control(99)),
    }
    for what, (who, key) in asks.items():
        result.legit[what] = [
            ("ok", r.ok.payload.to_bytes())
            if r.ok is not None
            else ("err", r.err.payload.to_bytes())
            for r in replies(sessions[who], key)
        ]


WHY = {
    "a control/launcher query killed robot 1 and the Q service": [
        "query the launcher: kill robot 1"
    ],
    "a control/robot/1 query set loss 1.0 on its command link": [
        "query robot 1's control: loss 1.0"
    ],
    "a forged Update under robot 1's id was applied; its next seqs made its real batches duplicates": [
        f"robot 1's update, seq {s}" for s in range(1, 41)
    ],
    "a rogue queryable answered the table pulls with acks of 10^9": [
        "rogue queryables: table, config, launcher, hold, control"
    ],
    "forged empty Deltas acknowledged each robot's latest batch": [
        "an empty delta acknowledging every batch"
    ],
    "forged commands froze a robot": ["robot 4's command (it stands still)"],
    "a fake liveliness token for an absent robot (a fake Q-service token: the test above)": [
        "token alive/robot/9",
        "token alive/world",
        "token alive/robot/4",
    ],
    "forged Obs and Deltas were acted on: a collision, a tick 10^6 ahead, fake entries": [
        "robot 4's observation: a collision 10^6 ticks ahead",
        "a tick 10^6 ahead",
        "a delta of fake table entries",
    ],
}
"""The issue's probes ("Why"), each by the forged actions that repeat it here."""


def refused(attack: Attack) -> dict[str, bool]:
    """Whether each forged action was refused, by what the rest of the swarm saw of it."""
    forged = set(attack.forged.values())
    leaked = {p for *_, p in attack.received if p in forged}
    outcome = {what: payload not in leaked for what, payload in attack.forged.items()}
    data_deletes = {key for _, kind, key, _ in attack.received if kind == "DELETE"}
    outcome |= {f"delete {key}": key not in data_deletes for key in attack.deletes}
    for what, answers in attack.answers.items():
        if what != "the world's config (allowed)":
            outcome[f"query {what}"] = answers == []
    outcome["rogue queryables: table, config, launcher, hold, control"] = not attack.rogue_queries
    keys = [k for k, _ in attack.tokens]
    outcome["token alive/robot/9"] = "alive/robot/9" not in keys
    outcome["token alive/viz"] = "alive/viz" not in keys
    # A fake token beside a real one would outlive it: the real process's end would go unseen.
    deleted = [k for k, kind in attack.tokens if kind == "DELETE"]
    robots = [i for i, k in enumerate(deleted) if k.startswith("alive/robot/")]
    world_first = "alive/world" in deleted and robots and deleted.index("alive/world") < robots[0]
    outcome["token alive/world"] = bool(world_first)
    outcome["token alive/robot/4"] = (
        "alive/robot/4" in deleted
        and "alive/qserver" in deleted
        and deleted.index("alive/robot/4") < deleted.index("alive/qserver")
    )
    outcome["subscriptions to others' messages"] = attack.eavesdropped == []
    return outcome


def test_every_forged_action_is_refused(attack):
    outcome = refused(attack)
    assert [what for what, ok in outcome.items() if not ok] == []
    for why, probes in WHY.items():
        assert all(outcome[p] for p in probes), why
    # The probes were made while the world ticked, from a session that works: what robot 3's
    # credentials allow went through, and every canary heard the real traffic it listens to.
    assert attack.probes_to_tick > attack.probes_from_tick >= 10
    assert attack.answers["the world's config (allowed)"] == ["random"]
    assert attack.own_obs > WINDOW_TICKS
    heard = {(who, key) for who, _, key, _ in attack.received}
    for who, where in CANARIES.items():
        for key in where(Keys(attack.swarm)):
            expr = zenoh.KeyExpr(key)
            assert any(w == who and expr.intersects(zenoh.KeyExpr(k)) for w, k in heard), (who, key)
    # The queries the swarm's own processes make got the real answers only.
    [(ok, table)] = attack.legit["viewer: the table"]
    real = decode(table, Table)
    assert ok == "ok" and real.version < 10**9 and all(seq < 10**6 for _, seq in real.acks)
    [(ok, config)] = attack.legit["viewer: the config"]
    assert ok == "ok" and decode(config, Config).scenario["name"] == "random"
    assert [k for k, _ in attack.legit["viewer: table 99 (no such table)"]] == ["err"]
    [(ok, why)] = attack.legit["launcher: the launcher, no fault"]
    assert ok == "err" and why.startswith(b"refused: no fault")
    assert attack.legit["launcher: robot 99's control (no such robot)"] == []


def comparable(run: Path) -> tuple:
    """What the same seed fixes, as test_swarm_integration compares it: all but timing."""
    s = read_json(run / "summary.json")
    timing = {
        "pid", "run_s", "cpu_s", "cpu_run_s", "command_latency_ms", "incomplete_ticks",
        "resends", "deltas_applied", "table_pulls",
    }  # fmt: skip
    clean = lambda d: {k: v for k, v in d.items() if k not in timing}  # noqa: E731
    return clean(s["world"]), clean(s["qserver"]), {k: clean(v) for k, v in s["robots"].items()}


def test_the_attacked_swarm_runs_as_if_unattacked(attack):
    """Nothing forged was applied, no process crashed or stalled, and the profile keeps lockstep
    deterministic: the attacked run and a clean run of the same seed are the same run."""
    a, b = comparable(attack.attacked), comparable(attack.clean)
    assert a == b
    with np.load(attack.attacked / "qtable.npz") as qa, np.load(attack.clean / "qtable.npz") as qb:
        assert all(np.array_equal(qa[k], qb[k]) for k in qa.files)
        assert np.count_nonzero(qa["values"]) > 0
    for name in ("episodes.csv", "qserver-batches.csv"):
        assert (attack.attacked / name).read_text() == (attack.clean / name).read_text(), name
    world, qserver, robots = a
    assert world["ticks"] == TICKS and world["late_commands"] == world["failures"] == 0
    assert world["rejected"] == 0 and world["rejected_by_sender"] == {}
    assert qserver["rejected"] == qserver["duplicates"] == 0 and qserver["rejected_by_sender"] == {}
    for r, counters in robots.items():
        assert counters["updates_sent"] == qserver["per_robot"][r]["updates_received"] > 0
        assert counters["rejected"] == counters["stale_acts"] == counters["unacked"] == 0
    # No fault was carried out, nor refused: the launcher's log holds its header only.
    assert (attack.attacked / "faults.csv").read_text().splitlines() == [
        "time_s,tick,source,fault,result"
    ]


def test_in_the_profile_only_the_router_listens_and_only_on_its_tls_port(attack):
    port = int(attack.endpoint.rsplit(":", 1)[1])
    routers = {n: a for n, a in attack.sockets.items() if is_router(n)}
    others = {n: a for n, a in attack.sockets.items() if not is_router(n)}
    assert list(routers.values()) == [{("127.0.0.1", port)}], attack.sockets
    assert len(others) >= ROBOTS + 2 and all(a == set() for a in others.values()), others
