"""Logging for every process, and a rate-limited reporter of rejected messages."""

from __future__ import annotations

import logging
import sys
import time
from collections import Counter
from datetime import timedelta
from pathlib import Path


def setup_logging(name: str, log_file: Path | None = None, level: str = "INFO") -> logging.Logger:
    """Log to stderr and, if given, to `log_file`, with the process name on every line."""
    fmt = logging.Formatter(f"%(asctime)s {name} %(levelname)s %(message)s")
    root = logging.getLogger()
    root.handlers.clear()
    root.setLevel(level)
    handlers: list[logging.Handler] = [logging.StreamHandler(sys.stderr)]
    if log_file is not None:
        log_file.parent.mkdir(parents=True, exist_ok=True)
        handlers.append(logging.FileHandler(log_file, encoding="utf-8"))
    for h in handlers:
        h.setFormatter(fmt)
        root.addHandler(h)
    return logging.getLogger(name)


class Rejections:
    """Counts dropped messages by sender and logs each sender at most once per `every_s` seconds."""

    def __init__(self, log: logging.Logger, every_s: float = 10.0) -> None:
        self.log = log
        self.every_s = every_s
        self.count: Counter[str] = Counter()
        self._last: dict[str, float] = {}

    def __call__(self, sender: str, reason: str) -> None:
        self.count[sender] += 1
        now = time.monotonic()
        if now - self._last.get(sender, -self.every_s) >= self.every_s:
            self._last[sender] = now
            self.log.warning(
                "dropped a message from %s (%d so far): %s", sender, self.count[sender], reason
            )


def last_words(path: Path) -> str:
    """Why a process that wrote `path` ended: its last `error:` line, else its last line (a
    traceback's last line names the exception), else 'no output'."""
    try:
        lines = path.read_text(encoding="utf-8", errors="replace").strip().splitlines()
    except OSError:
        return "no output"
    errors = [line for line in lines if line.startswith("error:")]
    return (errors or lines or ["no output"])[-1].strip()


def elapsed_and_eta(elapsed_s: float, done: float, total: float) -> str:
    """`elapsed 0:01:05, ETA 0:03:10` for `done` of `total` (ticks, episodes, runs) so far; the
    ETA assumes the rest goes at the rate so far, and is left out until there is a rate."""
    text = f"elapsed {timedelta(seconds=round(elapsed_s))}"
    if total > 0 and 0 < done < total:
        text += f", ETA {timedelta(seconds=round(elapsed_s * (total - done) / done))}"
    return text
