"""A study: a sweep of training runs and greedy evaluations, several seeds per cell, read from
its file and multiplied out into cells (`swarm study STUDY.toml` runs them: lab/sweep.py).

A study file names a base scenario, the seeds, the training and evaluation episodes, and axes
whose values multiply into cells (`field = "learning.sharing"`, or `field = "robots"`). Cells
run in lockstep, in parallel on `--jobs` processes, with the in-process runner (identical to the
multi-process swarm, see lab/inprocess.py) or, with `runner = "swarm"`, as real `swarm up` and
`swarm eval` process trees. The report says which runner produced each cell.
"""

from __future__ import annotations

import itertools
import re
import tomllib
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Literal

from swarm.config import (
    SECTIONS,
    ConfigError,
    Scenario,
    build_dataclass,
    load_scenario,
)
from swarm.evaluation import HEADING_JITTER_DEG


@dataclass(frozen=True)
class Axis:
    """One swept setting."""

    field: str
    """`SECTION.FIELD` of the scenario; `robots` (the number of robots); `scenario` (scenario
    files, relative to the study file); or `preset` (tables of `SECTION = {FIELD = value}`, to
    change several settings at once, e.g. the paper's reference configuration)."""
    values: tuple[Any, ...]
    """Its values, in TOML types."""
    labels: tuple[str, ...] = ()
    """What the report calls each value (by default `field=value`)."""

    def column(self, i: int) -> Any:
        """The value of the results table's column for this axis."""
        if self.labels or self.field in ("scenario", "preset"):
            return self.label(i)
        return self.values[i]

    def label(self, i: int) -> str:
        if self.labels:
            return self.labels[i]
        if self.field == "scenario":
            return Path(self.values[i]).stem
        return f"{self.field.rpartition('.')[2]}={self.values[i]}"


@dataclass(frozen=True)
class Sizes:
    """How many runs a study makes and how long each is: the file's, its [quick] ones, or
    what `swarm study` flags say (they win over both)."""

    seeds: tuple[int, ...]
    episodes: int
    eval_episodes: int
    eval_every: int = 0
    checkpoint_episodes: int = 0


@dataclass(frozen=True)
class Quick:
    """What --quick shrinks."""

    seeds: tuple[int, ...] = (0, 1)
    """Seeds of every cell."""
    episodes: int = 20
    """Training episodes."""
    eval_episodes: int = 5
    """Greedy evaluation episodes."""
    eval_every: int = 5
    """Training episodes between greedy checkpoints (if the study has them)."""
    checkpoint_episodes: int = 2
    """Greedy episodes per checkpoint."""


@dataclass(frozen=True)
class Study:
    """A sweep: the base scenario, what varies, and how long each run trains and evaluates."""

    name: str
    """Short name, used in the run directory name."""
    scenario: str
    """Base scenario file, relative to the study file."""
    seeds: tuple[int, ...] = (0, 1, 2, 3)
    """Seeds of every cell."""
    episodes: int = 400
    """Training episodes per run."""
    eval_episodes: int = 100
    """Greedy evaluation episodes per run (frozen table, jittered starts)."""
    window: int = 50
    """Episodes in the moving window of the learning curves."""
    target: float = 0.9
    """Success rate whose first crossing (moving window) counts as learnt; also the greedy
    threshold of the checkpoints' episodes to target."""
    eval_every: int = 0
    """Training episodes between greedy checkpoints: the tables are copied before training,
    every this many episodes and at the end, and each copy is evaluated greedily for
    `checkpoint_episodes` episodes (lab/checkpoints.py); 0: no checkpoints."""
    checkpoint_episodes: int = 20
    """Greedy episodes per checkpoint (the evaluation's jitter, the same seed at each)."""
    jitter: float = 0.1
    """Start and goal jitter of the evaluation, metres (at least the scenario's own)."""
    heading_jitter: float = HEADING_JITTER_DEG
    """Start heading jitter of the evaluation, degrees (at least the scenario's own)."""
    runner: Literal["inprocess", "swarm"] = "inprocess"
    """In one process (fast, identical), or as real process trees."""
    description: str = ""
    """What the study asks."""
    cross_eval: tuple[str, ...] = ()
    """Scenario files (relative to the study file) in which every shared-table run's trained
    table is also evaluated greedily, with the run's robot, learning and map settings: how far
    what was learnt carries over to other environments."""
    quick: Quick = field(default_factory=Quick)
    """The --quick sizes."""

    def sizes(
        self,
        quick: bool,
        seeds: tuple[int, ...] | None = None,
        episodes: int | None = None,
        eval_episodes: int | None = None,
        eval_every: int | None = None,
    ) -> Sizes:
        """The file's sizes, or its [quick] ones, each replaced by the flag that gives one
        (checkpoints only where the study, or the flag, asks for them)."""
        own = self.quick if quick else self
        every = (own.eval_every if self.eval_every else 0) if eval_every is None else eval_every
        return Sizes(
            own.seeds if seeds is None else seeds,
            own.episodes if episodes is None else episodes,
            own.eval_episodes if eval_episodes is None else eval_episodes,
            every,
            own.checkpoint_episodes if every else 0,
        )


@dataclass(frozen=True)
class Cell:
    """One run: a setting of every axis and a seed."""

    label: str
    base: str
    settings: tuple[tuple[str, Any], ...]
    columns: tuple[tuple[str, Any], ...]
    """Per axis, what the results table says of this cell."""
    seed: int
    scenario: dict
    episodes: int
    eval_episodes: int
    window: int
    target: float
    jitter: float
    heading_jitter: float
    runner: str
    table: str
    """Where the trained table is saved (a qtable.npz, for `swarm eval` elsewhere)."""
    eval_every: int = 0
    """Training episodes between greedy checkpoints (0: none)."""
    checkpoint_episodes: int = 0
    """Greedy episodes per checkpoint."""
    cross_eval: tuple[str, ...] = ()
    """Absolute paths of the scenarios to evaluate the table in as well."""


def load_study(path: Path) -> tuple[Study, tuple[Axis, ...]]:
    try:
        raw = tomllib.loads(path.read_text(encoding="utf-8"))
    except FileNotFoundError:
        raise ConfigError(f"{path}: no such study file") from None
    except tomllib.TOMLDecodeError as exc:
        raise ConfigError(f"{path}: not valid TOML: {exc}") from None
    raw.setdefault("name", path.stem)
    axes_raw = raw.pop("axes", [])
    study = build_dataclass(Study, raw, str(path), "")
    for where, sizes in (("", study), ("quick.", study.quick)):
        for name, least in (("eval_every", 0), ("checkpoint_episodes", 1)):
            if getattr(sizes, name) < least:
                raise ConfigError(
                    f"{path}: {where}{name}: expected an integer >= {least}, got "
                    f"{getattr(sizes, name)}"
                )
    for j, other in enumerate(study.cross_eval):
        if not (path.parent / other).is_file():
            raise ConfigError(f"{path}: cross_eval[{j}]: no scenario file {other!r}")
    if not isinstance(axes_raw, list):
        raise ConfigError(f"{path}: axes: expected an array of tables")
    axes = []
    for i, a in enumerate(axes_raw):
        where = f"{path}: axes[{i}]"
        if not isinstance(a, dict) or not {"field", "values"} <= set(a) <= {
            "field",
            "values",
            "labels",
        }:
            raise ConfigError(f"{where}: expected a table with field, values and maybe labels")
        name, values, labels = a["field"], a["values"], a.get("labels", [])
        if name not in ("robots", "scenario", "preset") and name.partition(".")[0] not in SECTIONS:
            raise ConfigError(
                f"{where}.field: expected SECTION.FIELD, robots, scenario or preset, got {name!r}"
            )
        if not isinstance(values, list) or not values:
            raise ConfigError(f"{where}.values: expected a non-empty array")
        if labels and (
            not isinstance(labels, list)
            or len(labels) != len(values)
            or not all(isinstance(x, str) for x in labels)
        ):
            raise ConfigError(f"{where}.labels: expected {len(values)} strings, one per value")
        for j, v in enumerate(values):
            if name == "scenario" and not (isinstance(v, str) and (path.parent / v).is_file()):
                raise ConfigError(f"{where}.values[{j}]: no scenario file {v!r}")
            if name == "preset" and not (
                isinstance(v, dict)
                and all(k in SECTIONS and isinstance(t, dict) for k, t in v.items())
            ):
                raise ConfigError(
                    f"{where}.values[{j}]: expected a table of SECTION = {{FIELD = value}}"
                )
        axes.append(Axis(name, tuple(values), tuple(labels)))
    return study, tuple(axes)


def flat_settings(settings: tuple[tuple[str, Any], ...]) -> list[tuple[str, Any]]:
    """A cell's settings as (`SECTION.FIELD` or `robots`, value), presets spelled out; the
    scenario file is the cell's base instead."""
    out = []
    for name, value in settings:
        if name == "preset":
            out += [(f"{sec}.{k}", v) for sec, table in value.items() for k, v in table.items()]
        elif name != "scenario":
            out.append((name, value))
    return out


def scenario_for(
    base: Path, settings: tuple[tuple[str, Any], ...], seed: int, source: str
) -> Scenario:
    robots = dict(settings).get("robots")
    scenario = load_scenario(base, robots=robots)
    for name, value in flat_settings(settings):
        if name != "robots":
            section, _, key = name.partition(".")
            scenario = scenario.replace(source=f"{source}: {name}", **{section: {key: value}})
    return scenario.replace(seed=seed)


def cells(
    study: Study, axes: tuple[Axis, ...], base: Path, sizes: Sizes, source: str, tables: Path
) -> list[Cell]:
    out = []
    for combo in itertools.product(*(range(len(a.values)) for a in axes)):
        settings = tuple((a.field, a.values[i]) for a, i in zip(axes, combo, strict=True))
        label = ", ".join(a.label(i) for a, i in zip(axes, combo, strict=True)) or "base"
        columns = tuple((a.field, a.column(i)) for a, i in zip(axes, combo, strict=True))
        cell_base = base
        for name, value in settings:
            if name == "scenario":
                cell_base = (Path(source).parent / value).resolve()
        for seed in sizes.seeds:
            scenario = scenario_for(cell_base, settings, seed, source)
            out.append(
                Cell(
                    label,
                    str(cell_base),
                    settings,
                    columns,
                    seed,
                    scenario.to_dict(),
                    sizes.episodes,
                    sizes.eval_episodes,
                    study.window,
                    study.target,
                    study.jitter,
                    study.heading_jitter,
                    study.runner,
                    str(
                        tables
                        / f"{re.sub(r'[^A-Za-z0-9._-]+', '-', label.replace(', ', '_'))}-seed{seed}.npz"
                    ),
                    sizes.eval_every,
                    sizes.checkpoint_episodes,
                    tuple(str((Path(source).parent / p).resolve()) for p in study.cross_eval),
                )
            )
    return out
