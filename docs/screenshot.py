"""Take the viewer screenshot the docs show: a live realtime run served to the rerun web viewer,
rendered in headless Chromium (tests/webviewer.py), then the run is stopped.

    python docs/screenshot.py [--scenario deploy/scenarios/dynamic8.toml] [--after 40]
                              [--out docs/viewer.png]
"""

from __future__ import annotations

import argparse
import os
import signal
import subprocess
import sys
import tempfile
import time
import uuid
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

from swarm.config import load_scenario  # noqa: E402
from tests import webviewer  # noqa: E402
from tests.conftest import free_endpoint  # noqa: E402
from tests.test_viz_browser import free_port, wait_for_line  # noqa: E402
from viz.view import robot_colours  # noqa: E402


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--scenario", type=Path, default=ROOT / "deploy/scenarios/dynamic8.toml")
    ap.add_argument(
        "--after", type=float, default=40.0, help="seconds of live view before the shot"
    )
    ap.add_argument("--out", type=Path, default=ROOT / "docs/viewer.png")
    ns = ap.parse_args()
    if why := webviewer.missing():
        raise SystemExit(f"error: {why}")
    run_dir = Path(tempfile.mkdtemp(prefix="screenshot-"))
    web, grpc = free_port(), free_port()
    argv = [sys.executable, "-m", "cli", "up", str(ns.scenario), "--mode", "realtime"]
    argv += ["--ticks", "1000000", "--swarm", f"shot-{uuid.uuid4().hex[:8]}"]
    argv += ["--listen", free_endpoint(), "--run-dir", str(run_dir)]
    argv += ["--viz", f"serve={web}:{grpc}"]
    up = subprocess.Popen(argv, cwd=ROOT, stdout=subprocess.DEVNULL, start_new_session=True)
    try:
        line = wait_for_line(run_dir / "viz.out", "web viewer at", time.monotonic() + 60)
        colours = robot_colours(load_scenario(ns.scenario).n_robots)
        counts = webviewer.capture_rendered(
            line.split("web viewer at ", 1)[1].strip(),
            ns.out,
            colours,
            timeout_s=120,
            hold_s=ns.after,
        )
        print(f"{ns.out}: robot colour pixels {counts}")
    finally:
        up.send_signal(signal.SIGINT)
        try:
            up.wait(timeout=60)
        except subprocess.TimeoutExpired:  # its children die with it (PR_SET_PDEATHSIG)
            os.killpg(up.pid, signal.SIGKILL)
            up.wait()
    return 0


if __name__ == "__main__":
    sys.exit(main())
