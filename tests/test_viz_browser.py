"""The served web viewer really draws a live swarm: headless Chromium renders the robots."""

from __future__ import annotations

import os
import signal
import socket
from pathlib import Path

import pytest

from swarm.config import load_scenario
from tests import webviewer
from tests.helpers import SCENARIOS, wait_until
from viz.view import robot_colours

pytestmark = [
    pytest.mark.integration,
    pytest.mark.browser,
    pytest.mark.skipif(webviewer.missing() is not None, reason=str(webviewer.missing())),
]


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def wait_for_line(path: Path, needle: str, timeout: float) -> str:
    """The first line of a growing log file (another process's) that contains `needle`."""

    def line() -> str | None:
        text = path.read_text(encoding="utf-8", errors="replace") if path.exists() else ""
        return next((x for x in text.splitlines() if needle in x), None)

    wait_until(lambda: line() is not None, f"{needle!r} in {path}", timeout)
    return line()


@pytest.mark.timeout(300)
def test_served_web_viewer_draws_the_robots(procs, tmp_path):
    scenario = SCENARIOS / "crossing3.toml"
    n = load_scenario(scenario).n_robots
    web, grpc = free_port(), free_port()
    up = procs.start(
        "up",
        str(scenario),
        "--mode",
        "realtime",
        "--ticks",
        "100000",
        *procs.own(tmp_path),
        "--viz",
        f"serve={web}:{grpc}",
        log=tmp_path / "up.out",
    )
    # The viewer process runs niced (viz/node.py NICE): on a loaded machine it starts last.
    line = wait_for_line(tmp_path / "viz.out", "web viewer at", 120)
    url = line.split("web viewer at ", 1)[1].strip()
    assert url.startswith(f"http://127.0.0.1:{web}/?url=")
    shot = tmp_path / "viewer.png"
    # Under the whole suite on 2 cores the niced viewer has shown "48 s latency" and no data
    # after 90 s (in one full run of this session and one of the last): it gets 150 s to draw.
    counts = webviewer.capture_rendered(
        url, shot, robot_colours(n), timeout_s=150, size=(1200, 800)
    )
    assert min(counts) >= 30, f"robot colours in the screenshot {shot}: {counts} pixels"
    os.kill(up.pid, signal.SIGINT)
    assert up.wait(timeout=40) == 130
