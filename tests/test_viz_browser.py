"""The served web viewer really draws a live swarm: headless Chromium renders the robots."""

from __future__ import annotations

import os
import signal
import socket
import time
from pathlib import Path

import pytest

from swarm.config import load_scenario
from tests import webviewer
from tests.conftest import SCENARIOS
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


def wait_for_line(path: Path, needle: str, deadline: float) -> str:
    """The first line of a growing log file that contains `needle`."""
    while time.monotonic() < deadline:
        if path.exists():
            for line in path.read_text(encoding="utf-8", errors="replace").splitlines():
                if needle in line:
                    return line
        time.sleep(0.2)  # polling a file another process writes; the deadline bounds it
    raise AssertionError(f"{path} never said {needle!r}")


@pytest.mark.timeout(170)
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
    line = wait_for_line(tmp_path / "viz.out", "web viewer at", time.monotonic() + 60)
    url = line.split("web viewer at ", 1)[1].strip()
    assert url.startswith(f"http://127.0.0.1:{web}/?url=")
    shot = tmp_path / "viewer.png"
    counts = webviewer.capture_rendered(url, shot, robot_colours(n), timeout_s=90, size=(1200, 800))
    assert min(counts) >= 30, f"robot colours in the screenshot {shot}: {counts} pixels"
    os.kill(up.pid, signal.SIGINT)
    assert up.wait(timeout=40) == 130
