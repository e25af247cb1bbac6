"""`swarm up`: start router, world, Q service and robots as separate OS processes, show progress,
stop them all, and write summary.json.

All children share one process group of their own (not the launcher's, so Ctrl-C reaches only
the launcher, which then stops them in order); a final SIGKILL of that group leaves nothing
behind, and each child also dies with the launcher (PR_SET_PDEATHSIG). Robots are forked
from `launch.forkserver` (in the same group), unless `--exec-robots`.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import logging
import math
import shlex
import signal
import socket
import threading
import time
import uuid
from collections import deque
from dataclasses import dataclass, field
from datetime import UTC, datetime
from pathlib import Path

import zenoh
from rich.markup import escape

from launch.injector import Injector, QServiceWatch, Scheduled, describe, load_schedule
from launch.summary import eval_block, report, write_summary
from launch.supervisor import Child, Launcher, LaunchError, console
from qserver import store
from qserver.merge import QService
from robots.policy import load_policy
from swarm import evaluation
from swarm.args import (
    PARTS,
    override,
    scenario_from_args,
    serve_ports,
    stop_condition,
    web_viewer_url,
)
from swarm.codec import decode, encode
from swarm.config import ConfigError, Scenario
from swarm.faults import PROCESS_ACTIONS, FaultError, Target
from swarm.keys import Keys
from swarm.log import elapsed_and_eta, last_words
from swarm.protocol import Episode, Fault, ProtocolError, QStats, Tick
from swarm.runtime import fetch_scenario, liveliness_put, write_json
from swarm.transport import (
    DEFAULT_ENDPOINT,
    DEFAULT_SECURE_ENDPOINT,
    Secure,
    TransportError,
    ZenohArgs,
    check_credentials,
    check_tls_endpoints,
    make_config,
    open_session,
    robot_identity,
)

log = logging.getLogger("swarm")

ROUTER_START_S = 20.0
"""How long the launcher waits for the router it started to accept connections."""
VIZ_START_S = 60.0
"""How long the launcher waits for the viewer to subscribe before it starts the swarm."""
HOLD_MERGE_S = 10.0
"""How long a scheduled process fault waits for the Q service to merge the tick before it."""
QSERVER_START_S = 30.0
"""How long the world is held for a restarted Q service to serve (within the world's HOLD_S)."""
WINDOW = 50
"""Episodes in the moving window of the progress rates."""


@dataclass
class Progress:
    """What the terminal shows, fed by the world's episode messages and the Q service's stats."""

    episodes: int = 0
    tick: int = 0
    """The world tick the last episode ended at."""
    started: float = field(default_factory=time.monotonic)
    outcomes: deque = field(default_factory=lambda: deque(maxlen=WINDOW))
    q_applied: int = 0
    q_rate: float = 0.0
    _last_q: tuple[float, int] | None = None

    def on_episode(self, e: Episode) -> None:
        self.episodes += 1
        self.tick = e.tick
        n = max(1, e.reached + e.collisions + e.timeouts + e.failed)
        self.outcomes.append((e.reached / n, e.collisions / n))

    def on_qstats(self, q: QStats) -> None:
        now = time.monotonic()
        if self._last_q is not None and now > self._last_q[0]:
            self.q_rate = (q.updates_applied - self._last_q[1]) / (now - self._last_q[0])
        self._last_q = (now, q.updates_applied)
        self.q_applied = q.updates_applied

    def line(self, episodes: int, ticks: int) -> str:
        """The progress line of a run that stops after `episodes` episodes or `ticks` ticks
        (0: no limit), whichever it reaches first."""
        succ = sum(s for s, _ in self.outcomes) / len(self.outcomes) if self.outcomes else 0.0
        coll = sum(c for _, c in self.outcomes) / len(self.outcomes) if self.outcomes else 0.0
        of = f"/{episodes}" if episodes else ""
        share = max(
            self.episodes / episodes if episodes else 0.0, self.tick / ticks if ticks else 0.0
        )
        return (
            f"episodes {self.episodes}{of}  success {succ:6.1%}  collisions {coll:6.1%} "
            f"(last {len(self.outcomes)})  Q updates {self.q_applied} ({self.q_rate:,.0f}/s)  "
            + elapsed_and_eta(time.monotonic() - self.started, share, 1.0 if share else 0.0)
        )


def default_run_dir(scenario: Scenario, kind: str) -> Path:
    stamp = datetime.now(UTC).strftime("%Y%m%dT%H%M%SZ")
    what = kind if kind in ("eval", "robots") else scenario.clock.mode
    return Path("runs") / f"{scenario.name}-{what}-{stamp}"


def the_worlds_scenario(ns: argparse.Namespace) -> Scenario:
    """`swarm robots`: the scenario the swarm's world serves, as its robots will fetch it."""
    if ns.secure is not None:
        check_credentials(ns.secure, ["launcher"])
    with connect_observer(None, ns.connect, ns.secure) as session:
        return fetch_scenario(session, Keys(ns.swarm), ns.wait, log)


def transport(ns: argparse.Namespace, ids: list[int]) -> tuple[str, str]:
    """The router's endpoint (the one this launcher starts, or `--connect`'s) and the other
    processes' zenoh mode, checked before anything starts; with --secure, that every
    credential the processes this launcher starts need is there (robots `ids`)."""
    given = ns.connect or ns.listen
    if ns.secure is None:
        return given or DEFAULT_ENDPOINT, ns.zenoh_mode or "peer"
    if ns.zenoh_mode == "peer":
        raise ConfigError(
            "--zenoh-mode peer: with --secure every process is a client of the router (its "
            "access control acts only on what passes through it)"
        )
    endpoint = given or DEFAULT_SECURE_ENDPOINT
    check_tls_endpoints((endpoint,))
    roles = ["launcher", *(p for p in ("router", "world", "qserver") if p in ns.only)]
    roles += ["viewer"] if ns.viz else []
    check_credentials(ns.secure, roles + [robot_identity(i) for i in ids])
    return endpoint, "client"


def check_parts(ns: argparse.Namespace) -> None:
    """`--only`, `--connect` and `--robot-ids` together, before anything starts."""
    if "router" in ns.only and ns.connect is not None:
        raise ConfigError(
            "--connect: this launcher starts no router then; leave router out of --only"
        )
    if "router" not in ns.only and ns.connect is None:
        raise ConfigError("--only without router: give --connect ENDPOINT, the router to join")
    if ns.robot_ids is not None and "robots" not in ns.only:
        raise ConfigError("--robot-ids: --only starts no robots")
    needs_world = [
        flag
        for flag, given in (
            ("--faults", ns.faults),
            ("--eval-every", getattr(ns, "eval_every", None)),
            ("--snapshot-every", getattr(ns, "snapshot_every", None)),
        )
        if given
    ]
    if needs_world and not {"world", "qserver"} <= ns.only:
        raise ConfigError(f"{needs_world[0]}: needs the world and the Q service in --only")


def commands(
    ns: argparse.Namespace,
    scenario: Scenario,
    run_dir: Path,
    endpoint: str,
    qserver_args: tuple[str, ...] = (),
    hold_ticks: list[int] | None = None,
) -> list[Child]:
    common = ["--swarm", ns.swarm, "--connect", endpoint]
    router = ["router", "--swarm", ns.swarm, "--listen", endpoint]
    if ns.zenoh_config is not None:
        common += ["--zenoh-config", str(ns.zenoh_config.resolve())]
    if ns.secure is not None:
        common += ["--secure", str(ns.secure.resolve())]
        router += ["--secure", str(ns.secure.resolve()), "--robots", str(scenario.n_robots)]
    viewer = [*common, "--mode", "client"]  # outside the peers' mesh (viz/command.py)
    common += ["--mode", ns.zenoh_mode]
    world = ["world", str(ns.scenario), "--run-dir", str(run_dir), *common]
    policy = [] if ns.policy is None else ["--policy", policy_arg(ns.policy)]
    if hold_ticks:
        world += ["--hold-at", ",".join(map(str, hold_ticks))]
    for *_, text in ns.overrides:
        world += ["--set", text]
    for flag, value in (
        ("--robots", ns.robots),
        ("--clock", ns.clock),
        ("--seed", ns.seed),
        ("--ticks", ns.ticks),
        ("--episodes", ns.episodes),
    ):
        if value is not None:
            world += [flag, str(value)]
    specs = [
        ("router", router),
        ("world", world),
        ("qserver", ["qserver", "--run-dir", str(run_dir), *common, *qserver_args]),
        *(
            (f"robot-{i}", ["robot", str(i), "--run-dir", str(run_dir), *common, *policy])
            for i in range(scenario.n_robots)
        ),
    ]
    if ns.viz:
        viz = ["viz", "--run-dir", str(run_dir), *viewer, "--recording-id", recording_id(run_dir)]
        specs.insert(1, ("viz", viz + [a for sink in ns.viz for a in ("--viz", str(sink))]))
    ids = robots_of(ns, scenario)
    wanted = {*(p for p in ns.only if p != "robots"), "viz", *(f"robot-{i}" for i in ids)}
    return [Child(name, argv, run_dir / f"{name}.out") for name, argv in specs if name in wanted]


def robots_of(ns: argparse.Namespace, scenario: Scenario) -> list[int]:
    """The robots this launcher starts: `--robot-ids`, or all of them with robots in `--only`."""
    if "robots" not in ns.only:
        return []
    if ns.robot_ids is None:
        return list(range(scenario.n_robots))
    beyond = sorted(i for i in ns.robot_ids if i >= scenario.n_robots)
    if beyond:
        raise ConfigError(
            f"--robot-ids: robot {beyond[0]} is not in {scenario.name} "
            f"(robots 0-{scenario.n_robots - 1})"
        )
    return sorted(ns.robot_ids)


def policy_arg(spec: str) -> str:
    """`--policy` as the robots take it: an ONNX file by its absolute path."""
    return str(Path(spec).resolve()) if spec.endswith(".onnx") else spec


def recording_id(run_dir: Path) -> str:
    """The rerun recording id of a run: every process that logs for it uses this one."""
    return f"{run_dir.name}-{uuid.uuid5(uuid.NAMESPACE_URL, str(run_dir.resolve())).hex[:8]}"


def check_port_free(endpoint: str) -> None:
    """Refuse at once a tcp endpoint someone already listens on (else we would join their router)."""
    proto, _, address = endpoint.partition("/")
    host, _, port = address.rpartition(":")
    if proto not in ("tcp", "tls") or not port.isdigit():
        return
    with socket.socket(socket.AF_INET6 if ":" in host.strip("[]") else socket.AF_INET) as s:
        # As a listener binds: the connections of a run that just ended, in TIME_WAIT, do not
        # stop it, and only a live listener on the port does.
        s.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        try:
            s.bind((host.strip("[]"), int(port)))
        except OSError as exc:
            raise TransportError(f"cannot listen on {endpoint}: {exc.strerror.lower()}") from None


def connect_observer(router: Child | None, endpoint: str, secure: Path | None):
    """The launcher's own session, once the router accepts it; a router it started that died
    says why."""
    z = ZenohArgs("client", (endpoint,), (), connect_timeout_s=ROUTER_START_S)
    if secure is not None:
        z = dataclasses.replace(z, secure=Secure(secure.resolve(), "launcher"))
    try:
        return open_session(z)
    except TransportError:
        if router is not None and router.proc is not None and router.proc.poll() is not None:
            raise TransportError(f"the router did not start: {last_words(router.log)}") from None
        raise


def wait_for_viz(launcher: Launcher, session, keys: Keys, viz: Child) -> None:
    """Block until the viewer's liveliness token appears: its subscriptions are then in place,
    so it sees the run from the first tick."""
    sub = session.liveliness().declare_subscriber(
        keys.alive("viz"), launcher.inbox.handler("viz"), history=True
    )
    deadline = time.monotonic() + VIZ_START_S
    try:
        while (left := deadline - time.monotonic()) > 0:
            item = launcher.inbox.get(left)
            if item is None:
                break
            tag, payload = item
            if tag == "viz" and liveliness_put(payload):
                return
            if tag == "exit":
                child, _ = payload
                raise LaunchError(
                    f"{child.name} exited before the swarm started: {last_words(child.log)}"
                )
        raise LaunchError(f"the viewer did not come up within {VIZ_START_S:g} s; see {viz.log}")
    finally:
        sub.undeclare()


def evaluate(ns: argparse.Namespace) -> int:
    """`swarm eval`: the same swarm, greedy on a frozen table, with jittered starts and goals."""
    if ns.table is None and ns.policy is None:
        raise ConfigError("give --table (the table to evaluate) or --policy")
    if ns.table is not None and not ns.table.is_file():
        raise ConfigError(f"{ns.table}: --table: no such file")
    if ns.jitter < 0 or ns.heading_jitter < 0:
        raise ConfigError("--jitter and --heading-jitter must be >= 0")
    settings = evaluation.greedy_settings(ns.jitter, ns.heading_jitter)
    ns.overrides = [
        *ns.overrides,
        *(
            override(f"{section}.{name}={json.dumps(value)}")
            for section, fields in settings.items()
            for name, value in fields.items()
        ),
    ]
    if ns.ticks is None and ns.episodes is None:
        ns.episodes = evaluation.EPISODES
    # The table as the Q service will load it, before any process starts: a file that is no
    # table, or one of another encoder or sharing, is one clear line and exit code 2.
    if ns.table is None:
        return up(ns, kind="eval")
    store.load(QService(scenario_from_args(ns)), ns.table, resume=False)
    return up(ns, qserver_args=("--table", str(ns.table.resolve())), kind="eval")


def up(ns: argparse.Namespace, qserver_args: tuple[str, ...] = (), kind: str = "up") -> int:
    """Start the swarm's processes (those `--only` names; all by default), show progress until
    the world finishes (or, without the world here, until it has been gone `--linger` seconds),
    stop them in order, and write the summary."""
    # Ctrl-C and SIGTERM both stop the swarm in order and write the summary, even when the
    # launcher was started in the background (where a shell makes it ignore SIGINT).
    signal.signal(signal.SIGINT, signal.default_int_handler)
    signal.signal(signal.SIGTERM, signal.default_int_handler)
    check_parts(ns)
    scenario = scenario_from_args(ns) if ns.scenario is not None else the_worlds_scenario(ns)
    ticks, episodes = stop_condition(ns, scenario)
    here = robots_of(ns, scenario)
    endpoint, ns.zenoh_mode = transport(ns, here)
    if ns.zenoh_config is not None:  # every process would fail on it: say so once, before any
        secure = None if ns.secure is None else Secure(ns.secure.resolve(), "launcher")
        z = ZenohArgs(ns.zenoh_mode, (endpoint,), (), str(ns.zenoh_config), secure=secure)
        make_config(z)
    schedule = load_schedule(ns.faults, scenario.n_robots) if ns.faults else []
    if ns.policy is not None:  # every robot would fail on it: say so once, before any starts
        load_policy(ns.policy, scenario)
    if "router" in ns.only:
        check_port_free(endpoint)  # after the checks of what was given, which say more
    eval_every = getattr(ns, "eval_every", None)  # `swarm up` only
    every = eval_every or getattr(ns, "snapshot_every", None)
    if every:
        qserver_args = (*qserver_args, "--snapshot-every", str(every))
    run_dir = ns.run_dir or default_run_dir(scenario, kind)
    run_dir.mkdir(parents=True, exist_ok=True)
    write_json(run_dir / "scenario.json", scenario.to_dict())
    faults = Faults(schedule, run_dir, scenario.n_robots)
    children = commands(ns, scenario, run_dir, endpoint, qserver_args, faults.hold_ticks)
    part = "" if ns.only == frozenset(PARTS) else f" (here: {', '.join(c.name for c in children)})"
    console.print(
        f"[bold]swarm {ns.swarm!r}: {scenario.name}, {scenario.n_robots} robots, "
        f"{scenario.clock.mode}[/bold]{escape(part)} -> {run_dir}"
    )
    console.print("processes (run each in its own terminal to launch by hand):")
    for c in children:
        console.print("  swarm " + shlex.join(c.argv), markup=False, soft_wrap=True)
    for sink in ns.viz:
        if sink.kind == "serve":
            console.print(f"web viewer: {web_viewer_url(*serve_ports(sink))}", markup=False)
    launcher = Launcher(children)
    failed: list[str] = []
    interrupted = False
    viz = [c for c in children if c.name == "viz"]
    router = next((c for c in children if c.name == "router"), None)
    linger = None if "world" in ns.only else ns.linger
    try:
        if router is not None:
            launcher.start(router)
        if not ns.exec_robots and "robots" in ns.only:
            launcher.start_fork_server(ns.swarm, run_dir / "forkserver.out")
        with connect_observer(router, endpoint, ns.secure) as session:
            keys = Keys(ns.swarm)
            for c in viz:
                launcher.start(c)
                wait_for_viz(launcher, session, keys, c)
            for c in children:
                if c.proc is None:
                    launcher.start(c)
            interrupted = watch(
                launcher, session, keys, ticks, episodes, ns.quiet, failed, faults, linger
            )
            # Robots first, so their last updates reach the Q service and get acknowledged;
            # the viewer last, so it draws everything up to the final table.
            launcher.stop(["world"])
            launcher.stop([c.name for c in children if c.name.startswith("robot-")])
            elsewhere = set(range(scenario.n_robots)) - set(here)
            if "world" in ns.only and "qserver" in ns.only and elsewhere and not interrupted:
                finish_elsewhere(session, keys, elsewhere, ns.linger)
            launcher.stop(["qserver"])
            launcher.stop(["viz"])
        launcher.stop(["router"])
    except LaunchError as exc:
        console.print(f"[red]error: {exc}[/red]", markup=True)
        failed.append("viz")
        launcher.stop([c.name for c in children])
    except KeyboardInterrupt:
        interrupted = True
        launcher.stop(["world"])
        launcher.stop([c.name for c in children if c.name != "router"])
        launcher.stop(["router"])
    finally:
        launcher.kill_group()
    for c in children:
        code = c.proc.returncode if c.proc is not None else None
        injected = c.proc is not None and c.proc.pid in c.injected
        # Stopped by our SIGTERM before it could handle it (a process still starting): no failure.
        stopped = c.stopped_by_us and code == -signal.SIGTERM
        if c.killed or (
            code not in (0, None) and not (injected or stopped) and c.name not in failed
        ):
            failed.append(c.name)
    points = None
    if eval_every and not interrupted:
        points = greedy_points(run_dir, scenario, ns, launcher.child("qserver"))
    summary = write_summary(
        run_dir,
        scenario,
        children,
        eval_block(run_dir, scenario) if kind == "eval" else None,
        points,
    )
    report(summary, failed, run_dir)
    if interrupted:
        return 130
    return 1 if failed else 0


def finish_elsewhere(session, keys: Keys, robots: set[int], timeout_s: float) -> None:
    """The world finished and the robots run elsewhere: say so (the `alive/finished` token,
    which their launchers stop them on), and keep the Q service until they are gone, so that
    their last batches are merged and acknowledged; at most `timeout_s`."""
    up: set[int] = set()
    gone = threading.Event()

    def on_robot(sample: zenoh.Sample) -> None:
        robot = keys.robot_of(str(sample.key_expr))
        if robot in robots:
            (up.add if liveliness_put(sample) else up.discard)(robot)
            if not up:
                gone.set()

    watcher = session.liveliness().declare_subscriber(
        keys.alive("robot", "*"), zenoh.handlers.Callback(on_robot, indirect=False), history=True
    )
    token = session.liveliness().declare_token(keys.alive("finished"))
    try:
        if not gone.wait(timeout_s):
            console.print(
                f"[yellow]robots {sorted(up)} still up {timeout_s:g} s after the world "
                "finished: stopping the Q service[/yellow]"
            )
    finally:
        token.undeclare()
        watcher.undeclare()


def greedy_points(run_dir: Path, scenario: Scenario, ns: argparse.Namespace, q: Child) -> list:
    """`--eval-every`: the greedy curve of the run's snapshots, as summary.json rows. The Q
    service's final checkpoint stands for the tables after the last episode when it wrote no
    snapshot of them, if it exited cleanly (it saved them after its last merge)."""
    from launch import curve  # the in-process cores, only for a run that evaluates

    world = run_dir / "world.json"
    try:
        finished = json.loads(world.read_text(encoding="utf-8"))["episodes"]
    except (OSError, ValueError, KeyError, TypeError):
        finished = None
    clean = q.proc is not None and q.proc.returncode == 0 and not q.killed
    final = run_dir / "qtable.npz" if clean else None
    episodes = ns.eval_episodes or evaluation.CURVE_EPISODES
    return [p.row() for p in curve.greedy_curve(run_dir, scenario, episodes, finished, final)]


@dataclass
class Faults:
    """What `swarm up` knows about injection: the schedule and where faults are logged."""

    schedule: list[Scheduled]
    run_dir: Path
    n_robots: int

    @property
    def hold_ticks(self) -> list[int]:
        return sorted({s.at_tick for s in self.schedule if s.at_tick is not None})


def watch(
    launcher: Launcher,
    session,
    keys: Keys,
    ticks: int,
    episodes: int,
    quiet: bool,
    failed: list[str],
    faults: Faults,
    linger: float | None = None,
) -> bool:
    """Show progress and carry out faults until the world finishes; True if interrupted.
    Records unexpected deaths in `failed`. With `linger` (the world runs elsewhere), until the
    world has been gone that many seconds after it was seen, or every robot here has ended."""
    progress = Progress()
    inbox = launcher.inbox
    injector = Injector(
        session, keys, faults.n_robots, faults.run_dir, launcher.signal_process, launcher.restart
    )

    def on_tick(sample) -> None:
        injector.last_tick = sample

    qservice = QServiceWatch()
    decls = [
        session.declare_subscriber(keys.episode, inbox.handler("episode")),
        session.declare_subscriber(keys.qstats, inbox.handler("qstats")),
        session.declare_subscriber(keys.tick, zenoh.handlers.Callback(on_tick, indirect=False)),
        session.declare_queryable(keys.launcher, inbox.handler("inject")),
    ]
    ours = {c.name for c in launcher.children}
    if "world" in ours:  # the world asks its own launcher to hold
        decls.append(session.declare_queryable(keys.hold, inbox.handler("hold")))
    else:  # the world's launcher says when the world finished (`finish_elsewhere`)
        for role in ("world", "finished"):
            decls.append(
                session.liveliness().declare_subscriber(
                    keys.alive(role), inbox.handler(role), history=True
                )
            )
    gone_since: float | None = None
    robots_left = {c for c in ours if c.startswith("robot-")}
    if any(s.at_tick is not None and s.fault.action in PROCESS_ACTIONS for s in faults.schedule):
        # Only then: decoding every delta costs the launcher a little CPU each tick.
        callback = zenoh.handlers.Callback(qservice.on_delta, indirect=False)
        decls.append(session.declare_subscriber(keys.delta("*"), callback))
        callback = zenoh.handlers.Callback(qservice.on_alive, indirect=False)
        decls.append(session.liveliness().declare_subscriber(keys.alive("qserver"), callback))
    timed = deque(s for s in faults.schedule if s.at_s is not None)
    by_tick: dict[int, list[Fault]] = {}
    for s in faults.schedule:
        if s.at_tick is not None:
            by_tick.setdefault(s.at_tick, []).append(s.fault)
    period = 0.5 if console.is_terminal else 5.0
    next_print = math.inf if quiet else time.monotonic() + period
    try:
        while True:
            due = injector.started + timed[0].at_s if timed else math.inf
            if linger is not None and gone_since is not None:
                if time.monotonic() >= gone_since + linger:
                    console.print(f"the world has been gone {linger:g} s: stopping", markup=False)
                    break
                due = min(due, gone_since + linger)
            wake = min(next_print, due)
            item = inbox.get(None if wake == math.inf else wake - time.monotonic())
            while timed and time.monotonic() >= injector.started + timed[0].at_s:
                scheduled_fault(injector, timed.popleft().fault)
            if item is not None:
                tag, payload = item
                if tag == "world":
                    gone_since = None if liveliness_put(payload) else time.monotonic()
                elif tag == "finished" and liveliness_put(payload):
                    console.print("the world finished: stopping", markup=False)
                    break
                elif tag == "exit":
                    child, proc = payload
                    if proc is not child.proc or proc.pid in child.injected:
                        continue  # an earlier life, or a death we injected
                    robots_left.discard(child.name)
                    if child.name == "world":
                        if proc.returncode != 0:
                            failed.append("world")
                        break
                    if child.stopped_by_us:
                        continue
                    if child.name == "router":
                        # Peers that know each other keep talking; the rest rejoin a new router.
                        console.print(
                            f"[yellow]the router exited with code {proc.returncode}: restarting it; see {child.log}[/yellow]"
                        )
                        launcher.restart("router")
                        continue
                    console.print(
                        f"[red]{child.name} exited unexpectedly with code {proc.returncode}: "
                        f"{escape(last_words(child.log))} (see {child.log})[/red]",
                        soft_wrap=True,
                    )
                    failed.append(child.name)
                    if child.name == "qserver" or (linger is not None and not robots_left):
                        break
                elif tag == "inject":
                    answer_inject(injector, payload, ours)
                elif tag == "hold":
                    q = launcher.child("qserver").proc
                    merging = q is not None and q.poll() is None
                    answer_hold(injector, payload, by_tick, qservice, merging)
                elif tag in ("episode", "qstats"):
                    try:
                        msg = decode(
                            payload.payload.to_bytes(), Episode if tag == "episode" else QStats
                        )
                    except ProtocolError:
                        continue
                    progress.on_episode(msg) if tag == "episode" else progress.on_qstats(msg)
            if time.monotonic() >= next_print:
                end = "\r" if console.is_terminal else "\n"
                console.file.write(progress.line(episodes, ticks) + end)
                console.file.flush()
                next_print = time.monotonic() + period
    except KeyboardInterrupt:
        return True
    finally:
        for d in decls:
            d.undeclare()
        injector.close()
        if not quiet:
            console.file.write(progress.line(episodes, ticks) + "\n")
    return False


def scheduled_fault(injector: Injector, fault: Fault, tick: int | None = None) -> None:
    try:
        result = injector.inject(fault, "schedule", tick)
        console.print(f"fault: {describe(fault)}: {result}", markup=False)
    except FaultError as exc:
        console.print(f"[red]fault {describe(fault)} failed: {exc}[/red]")


def answer_inject(injector: Injector, query: zenoh.Query, ours: set[str]) -> None:
    """`swarm inject`: carry out the fault in the query; the reply says what happened. A fault
    on a process another host's launcher started is that launcher's to answer: no reply."""
    try:
        if query.payload is None:
            raise FaultError("no fault in the query")
        fault = decode(query.payload.to_bytes(), Fault)
        target = Target.parse(fault.target)
        elsewhere = target.robot is None or target.robot < injector.n_robots
        if target.process not in ours and elsewhere:
            return  # the swarm's, but not this launcher's: the one that started it answers
        result = injector.inject(fault, "inject")
        console.print(f"fault: {describe(fault)}: {result}", markup=False)
        query.reply(query.key_expr, result.encode())
    except (ProtocolError, FaultError) as exc:
        query.reply_err(f"refused: {exc}".encode())
    finally:
        query.drop()


def answer_hold(
    injector: Injector,
    query: zenoh.Query,
    by_tick: dict[int, list[Fault]],
    qservice: QServiceWatch,
    merging: bool,
) -> None:
    """The world holds at a scheduled tick until its faults are carried out; the reply names
    the robots killed, which the world marks failed at this very tick (lockstep replays).
    `merging` is False while the Q service is not running (killed by an earlier fault): there
    is no merge to wait for then. A restarted Q service is waited for until it serves."""
    try:
        held = decode(query.payload.to_bytes(), Tick) if query.payload is not None else None
    except ProtocolError:
        held = None
    killed = []
    if held is not None:
        due = by_tick.pop(held.tick, [])
        if (
            merging
            and any(f.action in PROCESS_ACTIONS for f in due)
            and not qservice.wait_for(held.tick - 1, HOLD_MERGE_S)
        ):
            console.print(
                f"[yellow]tick {held.tick}: the Q service has not merged the tick before[/yellow]"
            )
        lives, restarted = qservice.lives, False
        for fault in due:
            scheduled_fault(injector, fault, held.tick)
            target = Target.parse(fault.target)
            if fault.action in ("kill", "restart") and target.robot is not None:
                killed.append(target.robot)
            restarted |= fault.action == "restart" and target.process == "qserver"
        if restarted and not qservice.wait_for_life(lives, QSERVER_START_S):
            console.print(
                f"[yellow]tick {held.tick}: the restarted Q service did not come up within "
                f"{QSERVER_START_S:g} s; the world goes on without it[/yellow]"
            )
        query.reply(query.key_expr, encode(Tick(held.tick, held.episode, tuple(killed))))
    else:
        query.reply_err(b"refused: expected a Tick")
    query.drop()
