"""Checkpoints of the score base: atomic replace on save, refuse a damaged file on load."""

from __future__ import annotations

import glob
import json
import os
import zipfile
from pathlib import Path

import numpy as np

from qserver.merge import QService
from swarm.config import ConfigError, Scenario


class CheckpointError(ConfigError):
    """A checkpoint that cannot be used; the message names the file and the reason (a ConfigError,
    so `swarm qserver` prints it and exits 2 instead of dying with a traceback)."""


def snapshot(service: QService) -> dict[str, np.ndarray]:
    """Everything a checkpoint holds, copied, so that writing it may take its time elsewhere."""
    ids = sorted(service.tables)
    robots = sorted(service.seqs)
    meta = {
        "scenario": service.scenario.name,
        "encoder": service.scenario.learning.encoder,
        "sharing": service.scenario.learning.sharing,
    }
    return {
        "ids": np.array(ids, dtype=np.int64),
        "values": np.stack([service.tables[t] for t in ids]),
        "visits": np.stack([service.visits[t] for t in ids]),
        "versions": np.array([service.versions[t] for t in ids], dtype=np.int64),
        "seq_robots": np.array(robots, dtype=np.int64),
        "seq_marks": np.array([service.seqs[r].watermark for r in robots], dtype=np.int64),
        "seq_above": np.array(
            [(r, q) for r in robots for q in sorted(service.seqs[r].above)], dtype=np.int64
        ).reshape(-1, 2),
        "meta": np.array(json.dumps(meta)),
        "counters": np.array(json.dumps(service.counters())),
    }


def write(arrays: dict[str, np.ndarray], path: Path) -> None:
    """Write to a temporary file, fsync, rename over `path`, fsync the directory: a crash leaves
    the old or the new, and a power cut after the return cannot bring the old one back."""
    path.parent.mkdir(parents=True, exist_ok=True)
    remove_strays(path)
    tmp = path.with_name(f".{path.name}.{os.getpid()}.tmp")
    with tmp.open("wb") as f:
        np.savez(f, **arrays)
        f.flush()
        os.fsync(f.fileno())
    os.replace(tmp, path)
    fd = os.open(path.parent, os.O_RDONLY)
    try:
        os.fsync(fd)
    finally:
        os.close(fd)


def remove_strays(path: Path) -> None:
    """Delete the temporary files of writers that died mid-write: a restarted service has another
    pid, so without this every crash during a write would leave one more behind."""
    prefix = f".{path.name}."
    for stray in path.parent.glob(f"{glob.escape(prefix)}*.tmp"):
        pid = stray.name[len(prefix) : -len(".tmp")]
        if pid.isdigit() and not _alive(int(pid)):
            stray.unlink(missing_ok=True)


def _alive(pid: int) -> bool:
    """Signal 0 checks that the process exists without touching it."""
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        pass  # it exists, and belongs to someone else
    return True


def _damaged(path: Path, exc: Exception) -> CheckpointError:
    return CheckpointError(
        f"{path}: damaged or not a Q-table checkpoint ({type(exc).__name__}: {exc}); refusing to start"
    )


def save(service: QService, path: Path) -> None:
    write(snapshot(service), path)


def load(service: QService, path: Path, resume: bool) -> None:
    """Restore tables and versions into `service` (whose shape must match); with `resume` (the same
    run restarting) also the robots' sequence watermarks, so resent batches are not applied twice."""
    if path.is_file() and not zipfile.is_zipfile(path):
        raise CheckpointError(
            f"{path}: damaged or not a Q-table checkpoint (no .npz file); refusing to start"
        )
    try:
        with np.load(path, allow_pickle=False) as z:
            ids, values, versions = z["ids"], z["values"], z["versions"]
            robots, marks, above = z["seq_robots"], z["seq_marks"], z["seq_above"]
            counters = json.loads(str(z["counters"])) if "counters" in z.files else {}
            visits = z["visits"] if "visits" in z.files else np.zeros(values.shape, np.int64)
            meta = json.loads(str(z["meta"])) if "meta" in z.files else {}
    except FileNotFoundError:
        raise
    except (OSError, ValueError, KeyError, zipfile.BadZipFile, EOFError) as exc:
        raise _damaged(path, exc) from None
    encoder = service.scenario.learning.encoder
    if not isinstance(meta, dict) or meta.get("encoder", encoder) != encoder:
        theirs = meta.get("encoder") if isinstance(meta, dict) else meta
        raise CheckpointError(
            f"{path}: a table of encoder {theirs!r}, the scenario's is {encoder!r}; refusing to start"
        )
    want = sorted(service.tables)
    if sorted(ids.tolist()) != want:
        raise CheckpointError(
            f"{path}: holds tables {ids.tolist()}, the scenario needs {want} ({service.scenario.learning.sharing})"
        )
    shape = next(iter(service.tables.values())).shape
    if values.shape[1:] != shape:
        raise CheckpointError(
            f"{path}: tables of shape {values.shape[1:]}, the scenario needs {shape} (encoder, learning.actions)"
        )
    if not np.all(np.isfinite(values)):
        raise CheckpointError(f"{path}: holds non-finite values; refusing to start")
    if visits.shape != values.shape or visits.dtype.kind not in "iu" or np.any(visits < 0):
        raise CheckpointError(f"{path}: damaged visit counts; refusing to start")
    if not isinstance(counters, dict) or not all(isinstance(c, dict) for c in counters.values()):
        raise CheckpointError(f"{path}: damaged counters; refusing to start")
    try:
        service.restore(
            {t: values[i] for i, t in enumerate(ids.tolist())},
            {t: int(versions[i]) for i, t in enumerate(ids.tolist())},
            dict(zip(robots.tolist(), marks.tolist(), strict=True)) if resume else {},
            [tuple(p) for p in above.tolist()] if resume else [],
            {int(r): c for r, c in counters.items()} if resume else None,
        )
    except (IndexError, TypeError, ValueError) as exc:  # arrays that do not fit together
        raise _damaged(path, exc) from None
    if resume:  # a table's visits set its step sizes in the run it belongs to
        for i, t in enumerate(ids.tolist()):
            service.visits[t][:] = visits[i]


def tables_of(scenario: Scenario, path: Path) -> tuple[dict[int, np.ndarray], int]:
    """The tables of the checkpoint (or snapshot) at `path` as a Q service of `scenario` loads
    them to start from (`swarm eval --table`: `load`, not resuming), by table id, and the
    transitions merged into them (the `updates_applied` of its counters, every robot's)."""
    service = QService(scenario)
    load(service, path, resume=False)
    with np.load(path, allow_pickle=False) as z:
        counters = json.loads(str(z["counters"])) if "counters" in z.files else {}
    try:
        applied = sum(int(c.get("updates_applied", 0)) for c in counters.values())
    except (TypeError, ValueError) as exc:
        raise _damaged(path, exc) from None
    return {t: v.copy() for t, v in service.tables.items()}, applied
