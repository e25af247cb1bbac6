"""What a study leaves: results.csv, curves.csv, the plots and report.md."""

from __future__ import annotations

import csv
import statistics
from collections.abc import Iterable
from pathlib import Path

from lab.study import Axis, Study
from swarm import metrics
from swarm.protocol import Hit


def write_outputs(
    study: Study, axes: tuple[Axis, ...], rows: list[dict], run_dir: Path, study_path: Path
) -> None:
    fields = [k for k in dict.fromkeys(k for r in rows for k in r) if k != "curve"]
    with (run_dir / "results.csv").open("w", newline="", encoding="utf-8") as f:
        w = csv.DictWriter(f, fieldnames=fields)
        w.writeheader()
        for r in rows:
            w.writerow({k: r.get(k, "") for k in fields})
    with (run_dir / "curves.csv").open("w", newline="", encoding="utf-8") as f:
        w = csv.writer(f)
        w.writerow(
            ["label", "seed", "episode", "success", "collision", "timeout", "success_window"]
        )
        for r in rows:
            window = metrics.moving_mean([e["reached"] for e in r["curve"]], study.window)
            for i, (e, m) in enumerate(zip(r["curve"], window, strict=True)):
                w.writerow(
                    [
                        r["label"],
                        r["seed"],
                        i,
                        e["reached"],
                        e["collision"],
                        e["timeout"],
                        round(m, 4),
                    ]
                )
    plot_curves(rows, study.window, run_dir / "curves.png")
    plot_final(rows, run_dir / "greedy.png")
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


def _fmt(s: dict, pct: bool = True) -> str:
    if s["median"] is None:
        return "–"
    f = (lambda v: f"{v:.0%}") if pct else (lambda v: f"{v:g}")
    return f"{f(s['median'])} [{f(s['min'])}–{f(s['max'])}]"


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
            f"{_fmt(metrics.spread(r['greedy_collision'] for r in g))} | {_fmt(ep, pct=False)} ({ep['n']}/{len(g)}) | "
            f"{_median(r['sim_s_to_target'] for r in g)} / {_median(r['wall_s_to_target'] for r in g)} | "
            f"{metrics.spread(r['wall_s'] for r in g)['median']:.1f} | {stale} | {sum(r['updates_dropped'] for r in g)} / {sum(r['updates_lost'] for r in g)} |"
        )
    out += partners(rows)
    out += speedups(axes, rows)
    out += generalisation(study, rows)
    out += ["", "![learning curves](curves.png)", "", "![greedy evaluation](greedy.png)", ""]
    return "\n".join(out)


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
    """Greedy success / collision of each cell's tables in each `cross_eval` scenario."""
    names = [Path(p).stem for p in study.cross_eval]
    if not names:
        return []
    lines = [
        "",
        "## Greedy evaluation in other scenarios",
        "",
        "Each shared-table run's table, evaluated greedily in each scenario with the run's robot "
        "and learning settings (independent tables are not: their robots differ). Success / "
        "collision, medians over seeds with [min–max].",
        "",
        f"| cell | {' | '.join(names)} |",
        f"|---|{'---|' * len(names)}",
    ]
    for label, g in by_label(rows).items():
        got = []
        for name in names:
            success = metrics.spread(r.get(f"cross_{name}_success") for r in g)
            collision = metrics.spread(r.get(f"cross_{name}_collision") for r in g)
            got.append("–" if success["n"] == 0 else f"{_fmt(success)} / {_fmt(collision)}")
        lines.append(f"| {label} | {' | '.join(got)} |")
    return lines


def speedups(axes: tuple[Axis, ...], rows: list[dict]) -> list[str]:
    """Episodes-to-target of independent tables over that of the shared one, per other setting."""
    if not any(a.field == "learning.sharing" for a in axes):
        return []
    lines = [
        "",
        "## Speed-up of sharing",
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
