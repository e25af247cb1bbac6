"""What a study leaves: results.csv and curves.csv, a run appended as it finishes (so a study
killed at any point keeps every run it finished, and `--resume` reads them back), then the
plots and report.md."""

from __future__ import annotations

import csv
import io
import math
import os
import re
import statistics
from collections.abc import Iterable
from pathlib import Path

import numpy as np

from lab import checkpoints, stats
from lab.study import Axis, Study
from swarm import metrics
from swarm.protocol import Hit

GREEDY_CURVES = "greedy_curves.csv"
"""Per greedy checkpoint of every run: the cell's columns, seed, then `Checkpoint.row()`."""
CURVE_FIELDS = ["label", "seed", "episode", "success", "collision", "timeout", "success_window"]
_INT = re.compile(r"-?\d+")


def append_run(run_dir: Path, row: dict, window: int) -> None:
    """A finished run's curve, then its row of results.csv, appended and flushed at once: a
    run whose row is there is whole (`read_runs`)."""
    _append(run_dir / "curves.csv", CURVE_FIELDS, _curve(row, window))
    if row["greedy_curve"]:
        greedy = list(row["greedy_curve"][0])
        _append(run_dir / GREEDY_CURVES, greedy, [list(p.values()) for p in row["greedy_curve"]])
    fields = _fields(row)
    _append(run_dir / "results.csv", fields, [[row[k] for k in fields]])


def read_runs(run_dir: Path) -> list[dict]:
    """The runs of results.csv, typed as `run_cell` made them (an empty cell is None), each with
    its curve from curves.csv; a line that a kill cut short is left out."""
    curves: dict[tuple[str, int], dict[int, dict[str, float]]] = {}
    for line in _read(run_dir / "curves.csv"):
        episodes = curves.setdefault((line["label"], int(line["seed"])), {})
        episodes[int(line["episode"])] = {
            "reached": float(line["success"]),
            "collision": float(line["collision"]),
            "timeout": float(line["timeout"]),
        }
    greedy: dict[tuple[str, int], list[dict]] = {}
    for line in _read(run_dir / GREEDY_CURVES):
        point = _typed(line)
        greedy.setdefault((point["label"], point["seed"]), []).append(point)
    rows = []
    for line in _read(run_dir / "results.csv"):
        row = _typed(line)
        key = (row["label"], row["seed"])
        row["curve"] = [e for _, e in sorted(curves[key].items())]
        row["greedy_curve"] = greedy.get(key, [])
        rows.append(row)
    return rows


def _typed(line: dict[str, str]) -> dict:
    """A CSV line's values as they were written (the label stays a string)."""
    return {k: v if k == "label" else _value(v) for k, v in line.items()}


def write_runs(run_dir: Path, rows: list[dict], window: int) -> None:
    """results.csv and curves.csv of exactly `rows`, in their order (none: no files), each
    replaced whole, the curves first (as `append_run` writes them)."""
    if not rows:
        for name in ("curves.csv", GREEDY_CURVES, "results.csv"):
            (run_dir / name).unlink(missing_ok=True)
        return
    fields = _fields(rows[0])
    _replace(run_dir / "curves.csv", CURVE_FIELDS, [x for r in rows for x in _curve(r, window)])
    points = [p for r in rows for p in r["greedy_curve"]]
    if points:
        header = list(points[0])
        _replace(run_dir / GREEDY_CURVES, header, [[p[k] for k in header] for p in points])
    _replace(run_dir / "results.csv", fields, [[r[k] for k in fields] for r in rows])


def _fields(row: dict) -> list[str]:
    return [k for k in row if k not in ("curve", "greedy_curve")]


def _curve(row: dict, window: int) -> list[list]:
    """curves.csv lines of a run: per training episode its rates and the moving success rate."""
    moving = metrics.moving_mean([e["reached"] for e in row["curve"]], window)
    return [
        [row["label"], row["seed"], i, e["reached"], e["collision"], e["timeout"], round(m, 4)]
        for i, (e, m) in enumerate(zip(row["curve"], moving, strict=True))
    ]


def _append(path: Path, header: list[str], lines: list[list]) -> None:
    """`lines` (after `header` if the file is new) in one write, flushed. A file whose header
    is another is refused: its columns would no longer be what they say."""
    buf = io.StringIO()
    w = csv.writer(buf)
    if not path.exists() or path.stat().st_size == 0:
        w.writerow(header)
    else:
        with path.open(newline="", encoding="utf-8") as f:
            theirs = next(csv.reader(f), [])
        if theirs != header:
            raise ValueError(
                f"{path}: its columns ({', '.join(theirs)}) are not this run's "
                f"({', '.join(header)}); refusing to append"
            )
    w.writerows(lines)
    with path.open("a", newline="", encoding="utf-8") as f:
        f.write(buf.getvalue())


def _replace(path: Path, header: list[str], lines: list[list]) -> None:
    tmp = path.with_name(f"{path.name}.tmp")
    with tmp.open("w", newline="", encoding="utf-8") as f:
        w = csv.writer(f)
        w.writerow(header)
        w.writerows(lines)
    os.replace(tmp, path)


def _read(path: Path) -> list[dict[str, str]]:
    try:
        text = path.read_text(encoding="utf-8")
    except FileNotFoundError:
        return []
    return list(csv.DictReader(io.StringIO(text[: text.rfind("\n") + 1])))


def _value(text: str) -> int | float | str | None:
    """A results.csv cell as the value it was written from."""
    if text == "":
        return None
    if _INT.fullmatch(text):
        return int(text)
    try:
        return float(text)
    except ValueError:
        return text


def write_outputs(
    study: Study, axes: tuple[Axis, ...], rows: list[dict], run_dir: Path, study_path: Path
) -> None:
    """results.csv and curves.csv in the order of `rows`, the plots and report.md."""
    write_runs(run_dir, rows, study.window)
    plot_curves(rows, study.window, run_dir / "curves.png")
    plot_final(rows, run_dir / "greedy.png")
    if any(r["greedy_curve"] for r in rows):
        plot_greedy(rows, run_dir / "greedy_curves.png")
    (run_dir / "report.md").write_text(report(study, axes, rows, study_path), encoding="utf-8")


def by_label(rows: list[dict]) -> dict[str, list[dict]]:
    out: dict[str, list[dict]] = {}
    for r in rows:
        out.setdefault(r["label"], []).append(r)
    return out


def plot_curves(rows: list[dict], window: int, path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(8, 4.5))
    for label, group in by_label(rows).items():
        curves = [metrics.moving_mean([e["reached"] for e in r["curve"]], window) for r in group]
        n = min(len(c) for c in curves)
        med = [statistics.median(c[i] for c in curves) for i in range(n)]
        lo = [min(c[i] for c in curves) for i in range(n)]
        hi = [max(c[i] for c in curves) for i in range(n)]
        (line,) = ax.plot(range(1, n + 1), med, label=f"{label} (median of {len(curves)})")
        ax.fill_between(range(1, n + 1), lo, hi, color=line.get_color(), alpha=0.15)
    ax.set_xlabel("training episode")
    ax.set_ylabel(f"success rate (moving window of {window})")
    ax.set_ylim(-0.02, 1.02)  # so that curves at 0 or 1 stay visible
    ax.grid(alpha=0.3)
    ax.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def plot_final(rows: list[dict], path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    groups = by_label(rows)
    fig, ax = plt.subplots(figsize=(max(5, 1.4 * len(groups)), 4))
    for i, group in enumerate(groups.values()):
        for j, key in enumerate(("greedy_success", "greedy_collision")):
            xs = [r[key] for r in group]
            x = i + (j - 0.5) * 0.35
            ax.bar(
                x,
                statistics.median(xs),
                width=0.33,
                color=("tab:green", "tab:red")[j],
                alpha=0.6,
                label=("success", "collision")[j] if i == 0 else None,
            )
            ax.scatter([x] * len(xs), xs, color="black", s=8, zorder=3)
    ax.set_xticks(range(len(groups)), list(groups), rotation=20, ha="right", fontsize=8)
    ax.set_ylabel("greedy evaluation rate (bars: median, dots: seeds)")
    ax.set_ylim(0, 1)
    ax.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def _fmt(s: dict, spec: str = ".0%") -> str:
    if s["median"] is None:
        return "–"
    return f"{s['median']:{spec}} [{s['min']:{spec}}–{s['max']:{spec}}]"


def _median(values: Iterable[float | None]) -> str:
    m = metrics.spread(values)["median"]
    return "–" if m is None else f"{m:.0f}"


def report(study: Study, axes: tuple[Axis, ...], rows: list[dict], study_path: Path) -> str:
    groups = by_label(rows)
    out = [
        f"# Study: {study.name}",
        "",
        study.description,
        "",
        f"Study file `{study_path}`, base scenario `{study.scenario}`; seeds {sorted({r['seed'] for r in rows})}; "
        f"{rows[0]['train_episodes']} training episodes and a greedy evaluation of the frozen table per run. "
        f"Values are medians over seeds with [min–max]. Episodes to {study.target:.0%}: first episode where the "
        f"success rate over the last {study.window} training episodes reaches it (– if never; n = seeds that did); "
        "seconds to it: simulated (world ticks until the end of that episode) and wall-clock (what the "
        "runner took to get there), medians over the seeds that did. "
        "Wall s: the whole run, training and evaluation.",
        "",
        "| cell | runner | greedy success | greedy collision | episodes to target (n) | seconds to target, simulated / wall | wall s | staleness p50/p95 | updates dropped (injected) / lost |",
        "|---|---|---|---|---|---|---|---|---|",
    ]
    for label, g in groups.items():
        ep = metrics.spread(r["episodes_to_target"] for r in g)
        stale = f"{metrics.spread(r['staleness_p50'] for r in g)['median']}/{metrics.spread(r['staleness_p95'] for r in g)['median']}"
        out.append(
            f"| {label} | {g[0]['runner']} | {_fmt(metrics.spread(r['greedy_success'] for r in g))} | "
            f"{_fmt(metrics.spread(r['greedy_collision'] for r in g))} | {_fmt(ep, 'g')} ({ep['n']}/{len(g)}) | "
            f"{_median(r['sim_s_to_target'] for r in g)} / {_median(r['wall_s_to_target'] for r in g)} | "
            f"{metrics.spread(r['wall_s'] for r in g)['median']:.1f} | {stale} | {sum(r['updates_dropped'] for r in g)} / {sum(r['updates_lost'] for r in g)} |"
        )
    out += figures(rows)
    out += partners(rows)
    out += greedy_learning(study, rows)
    out += greedy_speedups(study, axes, rows)
    out += greedy_effects(study, axes, rows)
    out += speedups(axes, rows)
    out += generalisation(study, rows)
    out += ["", "![learning curves](curves.png)", "", "![greedy evaluation](greedy.png)", ""]
    if any(r["greedy_curve"] for r in rows):
        out += ["![greedy learning curves](greedy_curves.png)", ""]
    return "\n".join(out)


FIGURES = (
    ("greedy_mean_time_to_goal", "time to goal, s", ".2f"),
    ("greedy_mean_extra_time", "extra time, s", ".2f"),
    ("greedy_mean_time_to_goal_all", "time to goal of all, s", ".2f"),
    ("greedy_mean_path_ratio", "path ratio", ".2f"),
    ("greedy_contact_free", "contact-free", ".0%"),
    ("greedy_min_separation", "min separation, m", ".3f"),
    ("greedy_mean_min_separation", "mean min separation, m", ".3f"),
)
"""The columns of the report's table of greedy figures: results.csv column, title, format."""


def figures(rows: list[dict]) -> list[str]:
    """The greedy evaluation's times, path ratio and separations, per cell."""
    lines = [
        "",
        "## Greedy evaluation: time, path and separation",
        "",
        "Per run over its greedy robot-episodes, as `swarm eval` reports them (README.md), then "
        "medians over seeds with [min–max]. Time to goal: of the robots that arrived. Extra "
        "time: theirs over the least time to come within the goal tolerance straight on at full "
        "speed. Time to goal of all: every robot, one that did not arrive counting as the "
        "episode's longest, `episode.max_ticks` ticks. Path ratio: path length over "
        "straight-line distance, of the arrivals. Contact-free: the share of robots whose "
        "episode ended without touching anything. Min separation: the smallest "
        "surface-to-surface distance between a robot and any other body (robot, obstacle, "
        "wall) in the run; mean: of each robot-episode's smallest.",
        "",
        f"| cell | {' | '.join(title for _, title, _ in FIGURES)} |",
        f"|---|{'---|' * len(FIGURES)}",
    ]
    for label, g in by_label(rows).items():
        got = [_fmt(metrics.spread(r[k] for r in g), spec) for k, _, spec in FIGURES]
        lines.append(f"| {label} | {' | '.join(got)} |")
    return lines


def greedy_points(rows: list[dict], column: str = "greedy_success") -> tuple[list[int], np.ndarray]:
    """The checkpoints' training episodes and `column` (seeds x checkpoints) of a cell's runs,
    over the checkpoint episodes they all have."""
    common = set.intersection(*({p["episode"] for p in r["greedy_curve"]} for r in rows))
    episodes = sorted(common)
    values = [
        [
            p[column]
            for p in sorted(r["greedy_curve"], key=lambda p: p["episode"])
            if p["episode"] in common
        ]
        for r in rows
    ]
    return episodes, np.array(values, dtype=float)


GREEDY_PANELS = (
    ("greedy_success", "episode", "greedy success", "training episodes"),
    ("greedy_collision", "episode", "greedy collision", "training episodes"),
    ("greedy_success", "transitions", "greedy success", "transitions merged (median over seeds)"),
)
"""The panels of greedy_curves.png: y column, x (training episodes, or the transitions merged
into the tables by then), and their titles."""


def plot_greedy(rows: list[dict], path: Path) -> None:
    """Greedy success and collision against training episodes, and success against transitions
    merged: per cell the mean over seeds and its bootstrap 95 % interval."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axs = plt.subplots(1, len(GREEDY_PANELS), figsize=(16, 4.5))
    for ax, (column, x_of, y_title, x_title) in zip(axs, GREEDY_PANELS, strict=True):
        for label, group in by_label(rows).items():
            if not all(r["greedy_curve"] for r in group):
                continue
            episodes, values = greedy_points(group, column)
            x = episodes if x_of == "episode" else np.median(greedy_points(group, x_of)[1], axis=0)
            means = [stats.mean(values[:, i]) for i in range(len(episodes))]
            (line,) = ax.plot(
                x, [m.value for m in means], marker=".", label=f"{label} ({len(group)} seeds)"
            )
            lo = [m.value if m.lo is None else m.lo for m in means]
            hi = [m.value if m.hi is None else m.hi for m in means]
            ax.fill_between(x, lo, hi, color=line.get_color(), alpha=0.15)
        ax.set_xlabel(x_title)
        ax.set_ylabel(f"{y_title} (mean over seeds, 95 % CI)")
        ax.set_ylim(-0.02, 1.02)
        ax.grid(alpha=0.3)
    axs[0].legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=100)
    plt.close(fig)


def transitions_at(curve: list[dict], episode: int | None) -> int | None:
    """The transitions merged by the checkpoint of a run's greedy curve at `episode` (None for
    None: a run that never held the target)."""
    return next((p["transitions"] for p in curve if p["episode"] == episode), None)


def greedy_learning(study: Study, rows: list[dict]) -> list[str]:
    """Per cell, what its greedy checkpoints say: episodes to the target held, the area under
    the curve, and whether the median curve stays up once there."""
    if not any(r["greedy_curve"] for r in rows):
        return []
    hold = checkpoints.HOLD
    lines = [
        "",
        "## Greedy learning curves",
        "",
        f"Each run's tables were copied every `eval_every` training episodes (and before the "
        f"first, and after the last), and each copy was evaluated greedily (frozen, the "
        f"evaluation's jitter, the same seed at every checkpoint); `greedy_curves.csv` has "
        f"every checkpoint. Episodes to target: the first checkpoint from which greedy success "
        f"is at least {study.target:.0%} there and at the {hold} checkpoints after it; median "
        f"over the seeds that did, with its bootstrap 95 % interval, and how many did. "
        f"Transitions to target: the transitions merged into the cell's tables (every robot's) "
        f"by that checkpoint, likewise: the experience it took. Area: "
        f"the area under the greedy success curve over training episodes, as a fraction "
        f"(mean over seeds [95 % CI]). Median curve: the median over seeds at each checkpoint; "
        f"where it first reaches {study.target:.0%}, and the lowest it falls to after that.",
        "",
        "| cell | greedy success at the last checkpoint | episodes to target (n) | transitions "
        "to target | area | median curve first at target | lowest after |",
        "|---|---|---|---|---|---|---|",
    ]
    for label, g in by_label(rows).items():
        if not all(r["greedy_curve"] for r in g):
            continue
        reached = [r["greedy_episodes_to_target"] for r in g]
        got = [e for e in reached if e is not None]
        to = stats.median(got).fmt(".0f") if got else "never"
        spent = [transitions_at(r["greedy_curve"], e) for r, e in zip(g, reached, strict=True)]
        spent = [t for t in spent if t is not None]
        experience = stats.median(spent).fmt(".0f") if spent else "never"
        episodes, success = greedy_points(g)
        med = np.median(success, axis=0)
        first = next((i for i, v in enumerate(med) if v >= study.target), None)
        after = "–" if first is None or first + 1 >= len(med) else f"{med[first + 1 :].min():.0%}"
        lines.append(
            f"| {label} | {stats.mean(success[:, -1]).fmt('.0%')} | {to} ({len(got)}/{len(g)}) | "
            f"{experience} | {stats.mean([r['greedy_auc'] for r in g]).fmt('.2f')} | "
            f"{'never' if first is None else episodes[first]} | {after} |"
        )
    return lines


def greedy_speedups(study: Study, axes: tuple[Axis, ...], rows: list[dict]) -> list[str]:
    """Shared against independent tables on the greedy curves, per setting of the other axes:
    the ratio of median episodes to target and the difference of areas, paired by seed."""
    if not any(a.field == "learning.sharing" for a in axes) or not all(
        r["greedy_curve"] for r in rows
    ):
        return []
    lines = [
        "",
        "## Speed-up of sharing, on the greedy curves",
        "",
        f"Speed-up: median episodes to greedy target ({study.target:.0%}, held) of independent "
        "tables over that of the shared table, with a bootstrap 95 % interval, resampled by "
        "seed (paired where both sides ran the same seeds). A run that never held the target "
        "counts as the earliest checkpoint from which it still could have, had it gone on "
        "(`greedy_episodes_at_least`): a lower bound of its episodes, so the speed-up is a lower "
        "bound where only independent runs miss, an upper bound where only shared ones do. Area "
        "difference: the mean over seeds of shared minus independent area under the greedy "
        "curve (paired likewise). Resolved: the interval excludes 1 (speed-up) or 0 (area).",
        "",
        "| setting | speed-up | shared reached (n) | independent reached (n) | verdict | area "
        "difference | verdict |",
        "|---|---|---|---|---|---|---|",
    ]
    others = [a.field for a in axes if a.field != "learning.sharing"]
    keyed: dict[tuple, dict[str, list[dict]]] = {}
    for r in rows:
        key = tuple((f, r.get(f)) for f in others)
        keyed.setdefault(key, {}).setdefault(r["learning.sharing"], []).append(r)
    for key, sides in keyed.items():
        shared, indep = sides.get("shared", []), sides.get("independent", [])
        if not shared or not indep:
            continue
        paired = [r["seed"] for r in shared] == [r["seed"] for r in indep]

        def censored(g: list[dict]) -> list[float]:
            return [r["greedy_episodes_at_least"] for r in g]

        speed = stats.ratio_of_medians(censored(indep), censored(shared), paired)
        area = stats.mean_difference(
            [r["greedy_auc"] for r in shared], [r["greedy_auc"] for r in indep], paired
        )
        n_ok = lambda g: sum(r["greedy_episodes_to_target"] is not None for r in g)  # noqa: E731
        lines.append(
            f"| {', '.join(f'{k}={v}' for k, v in key) or 'all'} | {_speed_up(speed)} | "
            f"{n_ok(shared)}/{len(shared)} | {n_ok(indep)}/{len(indep)} | "
            f"{stats.verdict(speed, 1.0, 'speed-up')} | {area.fmt('+.2f')} | "
            f"{stats.verdict(area, 0.0, 'area')} |"
        )
    return lines


def _speed_up(speed: stats.Estimate) -> str:
    """The speed-up, or in words why there is none: a median run that held the target from the
    untrained table (episode 0) took no training to get there."""
    if math.isnan(speed.value):
        return "none to measure: both medians held the target untrained (episode 0)"
    if math.isinf(speed.value):
        return "unbounded: the shared median held the target untrained (episode 0)"
    return speed.fmt()


NOT_COMPARED = ("scenario", "robots", "learning.sharing")
"""Axes `greedy_effects` does not compare along: other tasks, other swarm sizes, and sharing
(which `greedy_speedups` compares)."""


def greedy_effects(study: Study, axes: tuple[Axis, ...], rows: list[dict]) -> list[str]:
    """Along each compared axis, every cell against the cell with that axis' first value and
    the other axes alike (e.g. a delay against none), paired by seed: final greedy success and
    area differences and the episodes-to-target ratio, each with its bootstrap interval."""
    compared = [a for a in axes if a.field not in NOT_COMPARED and len(a.values) > 1]
    if not compared or not all(r["greedy_curve"] for r in rows):
        return []
    lines = [
        "",
        "## Effects on the greedy curves, against each axis' first value",
        "",
        "Each cell against the cell that differs from it only in the first value of one axis "
        "(the reference), paired by seed, with bootstrap 95 % intervals. Final success: the "
        "difference of the final greedy evaluations' success (cell minus reference). Area: the "
        "difference of the areas under the greedy curves. Episodes ratio: median episodes to "
        f"the held greedy target ({study.target:.0%}) of the cell over the reference's (runs that "
        "never held it counted at their lower bound, `greedy_episodes_at_least`); above 1: "
        "slower. Resolved: the interval excludes 0 (differences) or 1 (ratio).",
        "",
        "| cell | reference | final success | verdict | area | verdict | episodes ratio | verdict |",
        "|---|---|---|---|---|---|---|---|",
    ]
    groups = by_label(rows)
    for axis in compared:
        first = axis.column(0)
        for label, g in groups.items():
            if g[0].get(axis.field) == first:
                continue
            like = [
                ref
                for ref in groups.values()
                if ref[0].get(axis.field) == first
                and all(ref[0].get(a.field) == g[0].get(a.field) for a in axes if a is not axis)
            ]
            if not like:
                continue
            ref = {r["seed"]: r for r in like[0]}
            mine = [r for r in g if r["seed"] in ref]
            if not mine:
                continue
            cols = {
                k: ([r[k] for r in mine], [ref[r["seed"]][k] for r in mine])
                for k in ("greedy_success", "greedy_auc", "greedy_episodes_at_least")
            }
            final = stats.mean_difference(*cols["greedy_success"], True)
            area = stats.mean_difference(*cols["greedy_auc"], True)
            ratio = stats.ratio_of_medians(*cols["greedy_episodes_at_least"], True)
            lines.append(
                f"| {label} | {like[0][0]['label']} | {final.fmt('+.3f')} | "
                f"{stats.verdict(final, 0.0, 'success')} | {area.fmt('+.3f')} | "
                f"{stats.verdict(area, 0.0, 'area')} | {ratio.fmt()} | "
                f"{stats.verdict(ratio, 1.0, 'ratio')} |"
            )
    return lines


def partners(rows: list[dict]) -> list[str]:
    """What the greedy collisions were with, per cell (nothing if no cell collided)."""
    if not any(r["greedy_collision"] for r in rows):
        return []
    lines = [
        "",
        "## What the greedy collisions were with",
        "",
        "Share of greedy robot-episodes ending in a collision with each kind of thing (adding up "
        "to the greedy collision rate); medians over seeds with [min–max].",
        "",
        f"| cell | {' | '.join(h.replace('_', ' ') for h in Hit)} |",
        f"|---|{'---|' * len(Hit)}",
    ]
    for label, g in by_label(rows).items():
        got = [_fmt(metrics.spread(r[f"greedy_collision_{h}"] for r in g)) for h in Hit]
        lines.append(f"| {label} | {' | '.join(got)} |")
    return lines


def generalisation(study: Study, rows: list[dict]) -> list[str]:
    """Greedy success / collision / timeout of each cell's tables in each `cross_eval` scenario."""
    names = [Path(p).stem for p in study.cross_eval]
    if not names:
        return []
    lines = [
        "",
        "## Greedy evaluation in other scenarios",
        "",
        "Each shared-table run's table, evaluated greedily in each scenario with the run's robot, "
        "learning and map settings (independent tables are not: their robots differ). Success / "
        "collision / timeout, medians over seeds with [min–max].",
        "",
        f"| cell | {' | '.join(names)} |",
        f"|---|{'---|' * len(names)}",
    ]
    for label, g in by_label(rows).items():
        got = []
        for name in names:
            rates = [
                metrics.spread(r.get(f"cross_{name}_{outcome}") for r in g)
                for outcome in ("success", "collision", "timeout")
            ]
            got.append("–" if rates[0]["n"] == 0 else " / ".join(map(_fmt, rates)))
        lines.append(f"| {label} | {' | '.join(got)} |")
    return lines


def speedups(axes: tuple[Axis, ...], rows: list[dict]) -> list[str]:
    """Episodes-to-target of independent tables over that of the shared one, per other setting,
    read from the training success rate: only for a study without greedy checkpoints, whose
    `greedy_speedups` is the measure (the training rate counts exploration as failure)."""
    if not any(a.field == "learning.sharing" for a in axes) or all(r["greedy_curve"] for r in rows):
        return []
    lines = [
        "",
        "## Speed-up of sharing, on the training success rate",
        "",
        "Exploration counts as failure here, and a moving window lags: `eval_every` gives the "
        "greedy measure.",
        "",
        "| setting | independent / shared (median episodes to target) |",
        "|---|---|",
    ]
    others = [a.field for a in axes if a.field != "learning.sharing"]
    keyed: dict[tuple, dict[str, list]] = {}
    for r in rows:
        key = tuple((f, r.get(f)) for f in others)
        keyed.setdefault(key, {}).setdefault(r["learning.sharing"], []).append(
            r["episodes_to_target"]
        )
    for key, got in keyed.items():
        shared = metrics.spread(got.get("shared", []))["median"]
        indep = metrics.spread(got.get("independent", []))["median"]
        ratio = (
            f"{indep / shared:.2f}" if shared and indep else "– (a side never reached the target)"
        )
        lines.append(f"| {', '.join(f'{k}={v}' for k, v in key) or 'all'} | {ratio} |")
    return lines
