"""A process that yields the CPU (`swarm.runtime.yield_cpu`, what a realtime robot does) runs
every thread at the lowest priority: those started before, the caller's and those started after."""

from __future__ import annotations

import json
import subprocess
import sys

CHILD = """
import json, os, threading
from swarm.runtime import LOW_PRIORITY, yield_cpu
before = threading.Event(); stop = threading.Event()
threading.Thread(target=lambda: (before.set(), stop.wait())).start()
before.wait()
yield_cpu()
threading.Thread(target=stop.wait).start()
tids = [int(t) for t in os.listdir("/proc/self/task")]
print(json.dumps({"low": LOW_PRIORITY, "nice": [os.getpriority(os.PRIO_PROCESS, t) for t in tids]}))
stop.set()
"""


def test_every_thread_yields_those_started_before_and_after():
    out = subprocess.run([sys.executable, "-c", CHILD], capture_output=True, text=True, timeout=60)
    assert out.returncode == 0, out.stderr
    got = json.loads(out.stdout)
    assert len(got["nice"]) == 3 and set(got["nice"]) == {got["low"]}
