"""One swarm over three hosts, emulated on one machine by three network namespaces (issue 24).

Host A runs the world and the Q service, hosts B and C two robots each; every host has its own
`swarm router` (deploy/zenoh/host-router.json5), A's connected to B's and to C's over veth pairs:

    B 10.201.1.2 ----- 10.201.1.1  A  10.201.2.1 ----- 10.201.2.2 C
     robots 0, 1          world, Q service                 robots 2, 3

Every process is a zenoh client of its own host's router (`--mode client`): it needs no address
of its own that the other hosts can reach (a peer listens on its host's loopback by default, an
address that names nothing on another host), and all traffic between hosts goes over the
routers' links, the one thing a test here cuts or slows.

The tests need root (or CAP_NET_ADMIN) for `ip netns add` and skip, saying so, without it. They
delete their namespaces whatever happens. A test process cannot open a zenoh session inside a
namespace, so the tests watch the swarm through its processes' log lines and run-directory files,
and each host has a run directory of its own. The figures they measure are printed as one JSON
line each (`pytest tests/test_hosts.py -n 0 -s` shows them); none is asserted.
"""

from __future__ import annotations

import contextlib
import csv
import dataclasses
import functools
import json
import os
import re
import shutil
import signal
import subprocess
import uuid
from collections.abc import Callable
from datetime import datetime
from pathlib import Path

import numpy as np
import psutil
import pytest

from lab.inprocess import run_lockstep
from swarm.config import load_scenario
from swarm.transport import ZenohArgs, make_config
from tests.helpers import ROOT, SCENARIOS, Procs, read_json, swarm_cmd, swarm_name, wait_until

pytestmark = pytest.mark.integration

SCENARIO = SCENARIOS / "random.toml"
N_ROBOTS = 4
ROBOTS_ON = {"B": (0, 1), "C": (2, 3)}
LINKS = {"B": ("10.201.1.1", "10.201.1.2"), "C": ("10.201.2.1", "10.201.2.2")}
"""Host A's address and the other host's on the veth pair between them (a /24 each)."""
PORT = 7447
LOCAL = f"tcp/127.0.0.1:{PORT}"
"""Every process's endpoint: its own host's router, on the host's loopback."""
HOST_ROUTER = str(ROOT / "deploy" / "zenoh" / "host-router.json5")
REALTIME = ("--clock", "realtime", "--set", "clock.tick_s=0.02", "--set", "episode.max_ticks=100")
"""Realtime at 50 Hz, with episodes of at most 2 s: robots that rejoin take part again soon."""
LINE = re.compile(r"^(\S+ \S+) world \w+ robot (\d+) (joined|failed)")


@functools.cache
def namespaces_unavailable() -> str | None:
    """Why this machine cannot make network namespaces, or None if it can."""
    if shutil.which("ip") is None:
        return "no `ip` command (iproute2)"
    probe = f"swprobe{os.getpid()}"
    made = subprocess.run(["ip", "netns", "add", probe], capture_output=True, text=True)
    if made.returncode != 0:
        return f"`ip netns add` is not permitted here (needs root or CAP_NET_ADMIN): {made.stderr.strip()}"
    subprocess.run(["ip", "netns", "delete", probe], capture_output=True)
    return None


def ip(*args: str) -> str:
    done = subprocess.run(["ip", *args], capture_output=True, text=True)
    assert done.returncode == 0, f"ip {' '.join(args)}: {done.stderr.strip()}"
    return done.stdout


@dataclasses.dataclass
class Swarm:
    """One swarm's processes over the hosts, and each host's run directory."""

    name: str
    dirs: dict[str, Path]
    up: subprocess.Popen
    """A's `swarm up --only world,qserver`."""
    robots: dict[str, subprocess.Popen]
    """Each robots' host's `swarm robots IDS`."""

    @property
    def world_log(self) -> Path:
        return self.dirs["A"] / "world.log"

    def robot_dir(self, robot: int) -> Path:
        return next(self.dirs[h] for h, ids in ROBOTS_ON.items() if robot in ids)

    def journal_rows(self, robot: int) -> int:
        """Batches robot `robot` has sent (or lost) so far: rows of its journal."""
        path = self.robot_dir(robot) / f"robot-{robot}-updates.csv"
        return max(0, len(path.read_text().splitlines()) - 1) if path.exists() else 0

    def episode_rows(self, robot: int) -> int:
        """Episodes robot `robot` has finished so far: rows of its episodes file."""
        path = self.robot_dir(robot) / f"robot-{robot}-episodes.csv"
        return max(0, len(path.read_text().splitlines()) - 1) if path.exists() else 0

    def robot_lines(self, robot: int, text: str) -> list[datetime]:
        """When robot `robot` logged a line containing `text`."""
        path = self.robot_dir(robot) / f"robot-{robot}.log"
        lines = path.read_text().splitlines() if path.exists() else []
        return [logged(line) for line in lines if text in line]

    def events(self) -> list[tuple[datetime, int, str]]:
        """The world's `robot N joined` / `robot N failed` lines: (when, robot, what)."""
        if not self.world_log.exists():
            return []
        return [
            (logged(m[0]), int(m[2]), m[3])
            for m in map(LINE.match, self.world_log.read_text().splitlines())
            if m
        ]


def logged(line: str) -> datetime:
    """The local time a log line was written (swarm/log.py: asctime, to the millisecond)."""
    return datetime.strptime(" ".join(line.split()[:2]), "%Y-%m-%d %H:%M:%S,%f")


class Hosts:
    """Three network namespaces A, B, C joined by veth pairs A-B and A-C, a router in each, and
    the swarms started in them; every process in its own process group."""

    def __init__(self, tmp_path: Path) -> None:
        tag = f"{os.getpid()}{uuid.uuid4().hex[:4]}"
        self.ns = {h: f"sw{tag}{h}" for h in "ABC"}
        self.procs = Procs(swarm_name())
        self.tmp = tmp_path
        self.routers: dict[str, subprocess.Popen] = {}
        self.made: list[str] = []

    # --- the network --------------------------------------------------------------------------

    def dev(self, host: str, other: str) -> str:
        """The name, inside `host`, of its end of the veth pair to `other`."""
        return f"v{host}{other}".lower()

    def build(self) -> None:
        for ns in self.ns.values():
            ip("netns", "add", ns)
            self.made.append(ns)
            ip("-n", ns, "link", "set", "lo", "up")
        for other, (a, b) in LINKS.items():
            here, there = self.dev("A", other), self.dev(other, "A")
            ip("link", "add", here, "netns", self.ns["A"], "type", "veth",
               "peer", "name", there, "netns", self.ns[other])  # fmt: skip
            ip("-n", self.ns["A"], "addr", "add", f"{a}/24", "dev", here)
            ip("-n", self.ns[other], "addr", "add", f"{b}/24", "dev", there)
            ip("-n", self.ns["A"], "link", "set", here, "up")
            ip("-n", self.ns[other], "link", "set", there, "up")

    def delete(self) -> None:
        for ns in self.made:
            subprocess.run(["ip", "netns", "delete", ns], capture_output=True)

    def link(self, other: str, up: bool) -> None:
        """Cut (or heal) the link between A and `other`: A's end of it down (or up)."""
        ip("-n", self.ns["A"], "link", "set", self.dev("A", other), "up" if up else "down")

    def tc(self, host: str, other: str, *args: str) -> None:
        done = subprocess.run(
            ["ip", "netns", "exec", self.ns[host], "tc", "qdisc", *args[:1], "dev",
             self.dev(host, other), *args[1:]],
            capture_output=True, text=True,
        )  # fmt: skip
        assert done.returncode == 0, f"tc qdisc {' '.join(args)}: {done.stderr.strip()}"

    def link_bytes(self, other: str) -> dict[str, int]:
        """Bytes A has sent (`to`) and received (`from`) over its link to `other` so far."""
        (dev,) = json.loads(
            ip("-n", self.ns["A"], "-s", "-j", "link", "show", self.dev("A", other))
        )
        return {"to": dev["stats64"]["tx"]["bytes"], "from": dev["stats64"]["rx"]["bytes"]}

    def drained(self, other: str) -> bool:
        """Whether the routers' TCP connection between A and `other` has nothing left to send
        either way (after a rate limit, a backed-off retransmission can hold it for seconds)."""
        a, b = LINKS[other]
        for host, peer in (("A", f"{b}:{PORT}"), (other, f"{a}:")):
            out = subprocess.run(
                ["ip", "netns", "exec", self.ns[host], "ss", "-Htn"], capture_output=True, text=True
            ).stdout
            # State Recv-Q Send-Q Local:Port Peer:Port
            if any(f[2] != "0" for f in map(str.split, out.splitlines()) if peer in f[4]):
                return False
        return True

    def linked(self) -> bool:
        """Whether A's router holds a TCP connection to B's and to C's."""
        out = subprocess.run(
            ["ip", "netns", "exec", self.ns["A"], "ss", "-Htn", "state", "established"],
            capture_output=True, text=True,
        ).stdout  # fmt: skip
        return all(f"{b}:{PORT}" in out for _, b in LINKS.values())

    # --- processes ----------------------------------------------------------------------------

    def start(self, host: str, *args: str, log: Path) -> subprocess.Popen:
        log.parent.mkdir(parents=True, exist_ok=True)
        with log.open("wb") as out:
            p = subprocess.Popen(
                ["ip", "netns", "exec", self.ns[host], *swarm_cmd(*args)],
                cwd=ROOT,
                stdin=subprocess.DEVNULL,
                stdout=out,
                stderr=subprocess.STDOUT,
                start_new_session=True,
            )
        self.procs.started.append(p)
        return p

    def start_routers(self) -> None:
        """A's router listens and connects to B's and C's, which listen. A's starts first: it
        must not give up on routers that are not up yet (host-router.json5 keeps trying)."""
        base = ("router", "--swarm", self.procs.swarm, "--zenoh-config", HOST_ROUTER)
        listen = [f for a, _ in LINKS.values() for f in ("--listen", f"tcp/{a}:{PORT}")]
        connect = [f for _, b in LINKS.values() for f in ("--connect", f"tcp/{b}:{PORT}")]
        self.routers["A"] = self.start("A", *base, "--listen", LOCAL, *listen, *connect,
                                       log=self.tmp / "router-A.out")  # fmt: skip
        for other, (_, b) in LINKS.items():
            self.routers[other] = self.start(
                other, *base, "--listen", LOCAL, "--listen", f"tcp/{b}:{PORT}",
                log=self.tmp / f"router-{other}.out",
            )  # fmt: skip
        wait_until(self.linked, "link from A's router to B's and C's", timeout=30)
        assert self.routers["A"].poll() is None, (self.tmp / "router-A.out").read_text()

    def start_swarm(self, label: str, *world_args: str) -> Swarm:
        """The commands of docs/DEPLOY.md: on A, `swarm up --only world,qserver` joining A's
        router; on B and C, `swarm robots IDS` joining theirs; each host its own run dir."""
        name = f"{self.procs.swarm}{label}"
        dirs = {h: self.tmp / label / h for h in "ABC"}
        common = ("--swarm", name, "--connect", LOCAL, "--zenoh-mode", "client", "--quiet")
        up = self.start(
            "A", "up", str(SCENARIO), "--robots", str(N_ROBOTS), *world_args,
            "--only", "world,qserver", *common, "--run-dir", str(dirs["A"]),
            log=dirs["A"] / "up.out",
        )  # fmt: skip
        robots = {
            h: self.start(
                h,
                "robots",
                ",".join(map(str, ids)),
                *common,
                "--run-dir",
                str(dirs[h]),
                log=dirs[h] / "robots.out",
            )
            for h, ids in ROBOTS_ON.items()
        }
        return Swarm(name, dirs, up, robots)

    def finish(
        self,
        swarm: Swarm,
        stop_world: bool = False,
        timeout: float = 60,
        then: Callable[[], None] | None = None,
    ) -> None:
        """The world ends (at its end, or now: SIGTERM to the world process itself, which then
        ends as at its last tick), `then` runs, and every launcher must exit 0: A's once the
        robots' launchers have stopped their robots on the world's finish, and its Q service
        after them."""
        if stop_world:
            (world,) = [
                p for p in psutil.Process(swarm.up.pid).children(recursive=True)
                if p.cmdline()[3:4] == ["world"]
            ]  # fmt: skip
            world.send_signal(signal.SIGTERM)
        world_json = swarm.dirs["A"] / "world.json"
        wait_until(world_json.exists, "the world's end (world.json)", timeout=timeout)
        if then is not None:
            then()
        assert swarm.up.wait(timeout=60) == 0, (swarm.dirs["A"] / "up.out").read_text()
        for h, p in swarm.robots.items():
            assert p.wait(timeout=30) == 0, (swarm.dirs[h] / "robots.out").read_text()

    def stop_routers(self) -> None:
        for p in self.routers.values():
            with contextlib.suppress(ProcessLookupError):
                p.send_signal(signal.SIGTERM)
        for p in self.routers.values():
            with contextlib.suppress(subprocess.TimeoutExpired):
                p.wait(timeout=10)


@pytest.fixture
def hosts(request, tmp_path):
    """The three hosts with their routers linked; torn down (processes killed by process group,
    namespaces deleted) however the test ends."""
    reason = namespaces_unavailable()
    if reason is not None:
        pytest.skip(reason)
    h = Hosts(tmp_path)
    try:
        h.build()
        h.start_routers()
        yield h
        h.stop_routers()
    finally:
        left = h.procs.cleanup()
        h.delete()
    if getattr(request.node, "rep_call", None) is not None and request.node.rep_call.passed:
        assert left == [], f"processes left running after the test: {left}"
    assert not set(h.made) & set(ip("netns", "list").split()), "namespaces left behind"


def accounting(swarm: Swarm) -> dict[str, dict[str, int]]:
    """Per robot: transitions sent, applied by the Q service, counted as dropped, and what it
    still held unacknowledged at exit; and the Q service's duplicates and the robot's resends."""
    q = read_json(swarm.dirs["A"] / "qserver.json")["robots"]
    rows = {}
    for r in range(N_ROBOTS):
        mine = read_json(swarm.robot_dir(r) / f"robot-{r}.json")
        rows[str(r)] = {
            "sent": mine["updates_sent"],
            "applied": q.get(str(r), {}).get("updates_applied", 0),
            "dropped": mine["updates_dropped"],
            "unacked": mine["unacked"],
            "resends": mine["resends"],
            "duplicates": q.get(str(r), {}).get("duplicates", 0),
        }
    return rows


def assert_balanced(rows: dict[str, dict[str, int]]) -> None:
    for robot, a in rows.items():
        assert a["sent"] > 0, (robot, a)
        assert a["sent"] == a["applied"] + a["dropped"], (robot, a)
        assert a["unacked"] == 0, (robot, a)


def on_time(swarm: Swarm) -> dict:
    w = read_json(swarm.world_log.parent / "world.json")
    return {
        k: w[k]
        for k in ("ticks", "run_s", "robot_steps", "late_ticks", "overruns", "missed_commands",
                  "failures", "joins", "command_latency_ms")
    }  # fmt: skip


# --- the tests ----------------------------------------------------------------------------------


def test_a_host_router_keeps_trying_the_other_hosts_and_other_processes_give_up():
    """host-router.json5's connect policy survives the CLI's flags; every other process still
    gives up on an unreachable endpoint within seconds, with a clear error."""
    far = ("tcp/10.201.1.2:7447",)
    router = make_config(ZenohArgs("router", far, ("tcp/127.0.0.1:0",), HOST_ROUTER))
    assert json.loads(router.get_json("connect/timeout_ms")) == -1
    assert json.loads(router.get_json("connect/exit_on_failure")) is False
    assert json.loads(router.get_json("transport/link/tx/lease")) == 2000
    client = make_config(ZenohArgs("client", far, ()))
    assert json.loads(client.get_json("connect/timeout_ms")) == 5000
    assert json.loads(client.get_json("connect/exit_on_failure")) is True


def test_lockstep_over_three_hosts_equals_the_in_process_run(hosts):
    """The same seed gives the same episodes, table and robot counters as the in-process swarm
    (which tests/test_inprocess.py holds equal to `swarm up` on one host)."""
    ticks, seed = 600, 7
    swarm = hosts.start_swarm("lock", "--seed", str(seed), "--ticks", str(ticks))
    hosts.finish(swarm, timeout=90)
    run = run_lockstep(
        load_scenario(SCENARIO).with_robots(N_ROBOTS).replace(seed=seed), ticks=ticks
    )

    with np.load(swarm.dirs["A"] / "qtable.npz") as z:
        saved = dict(zip(z["ids"].tolist(), z["values"], strict=True))
    assert set(saved) == set(run.service.tables)
    for tid, values in run.service.tables.items():
        assert np.array_equal(saved[tid], values), tid
    with (swarm.dirs["A"] / "episodes.csv").open() as f:
        rows = list(csv.DictReader(f))
    expected = [{k: str(v) for k, v in dataclasses.asdict(r).items()} for r in run.records]
    assert rows == expected and rows
    for learner in run.learners:
        mine = read_json(swarm.robot_dir(learner.robot) / f"robot-{learner.robot}.json")
        for key in ("ticks", "episodes", "reached", "collisions", "updates_sent", "explored",
                    "reward_sum"):  # fmt: skip
            assert mine[key] == getattr(learner.stats, key), (learner.robot, key)
    q = read_json(swarm.dirs["A"] / "qserver.json")
    assert q["updates_applied"] == run.service.totals()["updates_applied"]
    world = read_json(swarm.dirs["A"] / "world.json")
    assert world["late_commands"] == 0 and world["ticks"] == ticks
    print(json.dumps({"hosts_lockstep": {
        "ticks": ticks, "seed": seed, "episode_rows": len(rows),
        "updates_applied": q["updates_applied"], "run_s": world["run_s"], "identical": True,
    }}))  # fmt: skip


def test_realtime_over_three_hosts_acts_and_balances_its_accounts(hosts):
    swarm = hosts.start_swarm("rt", *REALTIME, "--ticks", "300")
    hosts.finish(swarm)
    world = read_json(swarm.dirs["A"] / "world.json")
    assert world["ticks"] == 300 and world["robot_steps"] > 0 and world["episodes"] >= 1
    assert world["failures"] == 0
    for r in range(N_ROBOTS):
        mine = read_json(swarm.robot_dir(r) / f"robot-{r}.json")
        finished = mine["reached"] + mine["collisions"] + mine["timeouts"]
        assert mine["ticks"] > 0 and finished >= 1, (r, mine)
    rows = accounting(swarm)
    assert_balanced(rows)
    print(json.dumps({"hosts_realtime": {"world": on_time(swarm), "accounting": rows}}))


def test_a_cut_link_fails_the_robots_behind_it_and_healing_it_brings_them_back(hosts):
    """A-B link down: the world marks robots 0 and 1 failed once the routers' 2 s lease runs
    out, robots 2 and 3 (on C) go on; link up: A's router reconnects, 0 and 1 rejoin and act
    again, and no update is lost or applied twice (sent = applied + counted drops)."""
    behind, beyond = ROBOTS_ON["B"], ROBOTS_ON["C"]
    swarm = hosts.start_swarm("cut", *REALTIME, "--ticks", "20000")  # stopped below
    wait_until(lambda: all(swarm.episode_rows(r) >= 1 for r in range(N_ROBOTS)),
               "an episode of every robot", timeout=60)  # fmt: skip

    cut = datetime.now()
    hosts.link("B", up=False)
    try:
        before = {r: swarm.journal_rows(r) for r in beyond}
        wait_until(
            lambda: {r for _, r, what in swarm.events() if what == "failed"} >= set(behind),
            "failure of robots 0 and 1 in world.log", timeout=20,
        )  # fmt: skip
        # B's side of the cut: its robots lose the world and the Q service (B's router drops
        # A's when its own lease runs out), and learn on their replicas meanwhile
        wait_until(lambda: all(swarm.robot_lines(r, "Q service gone") for r in behind),
                   "robots 0 and 1 losing the Q service", timeout=20)  # fmt: skip
        # the swarm goes on beyond the cut: robots on C send new batches meanwhile
        wait_until(lambda: all(swarm.journal_rows(r) > before[r] for r in beyond),
                   "batches of the robots on C during the cut", timeout=20)  # fmt: skip
    finally:
        heal = datetime.now()
        hosts.link("B", up=True)
    at_heal = {r: swarm.episode_rows(r) for r in behind}

    def rejoined() -> bool:
        joins = [(r, t) for t, r, what in swarm.events() if what == "joined" and t >= heal]
        return {r for r, _ in joins} >= set(behind)

    wait_until(rejoined, "robots 0 and 1 joining again in world.log", timeout=20)
    wait_until(
        lambda: all(any(t >= heal for t in swarm.robot_lines(r, "Q service up")) for r in behind),
        "robots 0 and 1 seeing the Q service again", timeout=20,
    )  # fmt: skip
    wait_until(lambda: all(swarm.episode_rows(r) > at_heal[r] for r in behind),
               "an episode of robots 0 and 1 after the heal", timeout=30)  # fmt: skip
    hosts.finish(swarm, stop_world=True)

    events = swarm.events()
    failed = {r: t for t, r, what in events if what == "failed"}
    joined = {r: t for t, r, what in events if what == "joined" and t >= heal}
    assert set(failed) == set(behind), events  # no robot on C failed

    def since(t: datetime, then: datetime) -> float:
        return round((t - then).total_seconds(), 3)

    figures = {
        str(r): {
            "world_saw_it_fail_s": since(failed[r], cut),
            "it_saw_the_q_service_gone_s": since(swarm.robot_lines(r, "Q service gone")[0], cut),
            "world_saw_it_join_s": since(joined[r], heal),
            "it_saw_the_q_service_up_s": since(
                next(t for t in swarm.robot_lines(r, "Q service up") if t >= heal), heal
            ),
        }
        for r in behind
    }
    world = on_time(swarm)
    assert world["failures"] == len(behind) and world["joins"] == N_ROBOTS + len(behind)
    rows = accounting(swarm)
    assert_balanced(rows)
    print(json.dumps({"hosts_cut": {
        "cut_for_s": round((heal - cut).total_seconds(), 3), "robots": figures,
        "accounting": rows, "world": world,
    }}))  # fmt: skip


TBF = tuple(os.environ.get("SWARM_TEST_TBF", "rate 128kbit burst 4kb latency 100ms").split())
"""The rate limit of the A-B link, both ways (`tc qdisc add dev VETH root tbf ...`): about half
what the swarm below sends from A to B without it (some 30 kB/s). SWARM_TEST_TBF changes it."""


def test_a_rate_limited_link_is_measured_for_its_effect_on_ticks_on_time(hosts):
    """The same realtime run without and with `tbf` on the A-B link: the world's late ticks,
    overruns and missed commands, each robot's command latency (by host) and the bytes each link
    carried, printed, not asserted. The limit is lifted once the world has ended, so the
    robots' last acknowledgements are not held up behind it."""
    figures = {}
    for label, limited in (("free", False), ("tbf", True)):
        if limited:
            hosts.tc("A", "B", "add", "root", "tbf", *TBF)
            hosts.tc("B", "A", "add", "root", "tbf", *TBF)
        start = {h: hosts.link_bytes(h) for h in ROBOTS_ON}
        swarm = hosts.start_swarm(label, *REALTIME, "--ticks", "400", "--seed", "3")

        def lift(limited: bool = limited) -> None:
            if limited:
                hosts.tc("A", "B", "del", "root")
                hosts.tc("B", "A", "del", "root")
                wait_until(lambda: hosts.drained("B"), "the A-B link drained", timeout=30)

        hosts.finish(swarm, then=lift)
        world = on_time(swarm)
        assert world["ticks"] == 400 and world["robot_steps"] > 0
        assert_balanced(accounting(swarm))
        latency = world.pop("command_latency_ms")
        world["command_latency_ms"] = {
            h: {r: latency.get(str(r)) for r in ids} for h, ids in ROBOTS_ON.items()
        }
        world["link_bytes"] = {
            f"A-{h}": {d: n - start[h][d] for d, n in hosts.link_bytes(h).items()}
            for h in ROBOTS_ON
        }
        figures[label] = world
    print(json.dumps({"hosts_tbf": {"tbf_qdisc": " ".join(TBF), **figures}}))
