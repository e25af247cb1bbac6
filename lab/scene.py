"""`swarm scene expand|show`: a scenario as the swarm will run it, so nothing a scene file
abbreviates is hidden.

    swarm scene expand deploy/scenarios/circle16.toml            # every field, as TOML
    swarm scene show deploy/scenarios/circle16.toml [--png OUT]  # arena, obstacles, robots

`expand` prints the scenario as TOML that loads back equal: every field with its value, each
`[[formations]]` table as the `[[robots]]` it stands for (a `[random]` scene keeps its section,
which draws the same robots again from the seed; they follow as comments). `show` draws the
arena, walls, static obstacles, moving obstacles' paths, each robot's start (body, heading, IR
sectors, jitter envelope) and goal (tolerance, jitter envelope) into a PNG, headless.
"""

from __future__ import annotations

import argparse
import math
import re
import textwrap
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

from swarm.args import Command, add_scenario_args, scenario_from_args
from swarm.config import CircleObstacle, Scenario
from swarm.geometry import Outlined
from swarm.geometry import outline as corners

if TYPE_CHECKING:
    from matplotlib.artist import Artist
    from matplotlib.axes import Axes

CIRCLE_SIDES = 64
"""Sides of the polygon a circular obstacle is drawn as."""
LABELLED_ROBOTS = 40
"""Robots are numbered on the drawing up to this many (beyond, the numbers hide the scene)."""


def add_scene_args(p: argparse.ArgumentParser) -> None:
    """The scenario and what may change it, as `swarm up` takes them."""
    add_scenario_args(p, None)


# --- expand -------------------------------------------------------------------------------------


NUMBER_ARRAY = re.compile(r"\[\n((?:[ ]+-?[0-9][0-9.e+-]*,\n)+)[ ]*\]")
"""An array of numbers as tomli_w writes it, one number a line."""


def expanded_toml(scenario: Scenario) -> str:
    """The scenario as TOML that `load_scenario` turns back into it, every field written out."""
    import tomli_w

    text = tomli_w.dumps(scenario.to_dict())
    # A point or a list of angles reads better on one line: `start = [5.0, 3.0]`.
    text = NUMBER_ARRAY.sub(lambda m: "[" + " ".join(m.group(1).split()).rstrip(",") + "]", text)
    lines = [
        f"# {scenario.name}, as `swarm scene expand` writes it: every field, and each formation",
        "# as the robots it stands for.",
        text,
    ]
    if scenario.random is not None:
        lines.append(f"# [random] draws these robots from seed {scenario.seed}:")
        lines += [
            f"# robots[{i}]: start = [{r.start[0]}, {r.start[1]}], goal = [{r.goal[0]}, {r.goal[1]}]"
            for i, r in enumerate(scenario.robots)
        ]
    return "\n".join(lines) + "\n"


def run_expand(ns: argparse.Namespace) -> int:
    print(expanded_toml(scenario_from_args(ns)), end="")
    return 0


EXPAND = Command(
    "expand",
    "print the scenario as TOML, every field written out and formations expanded into robots",
    add_scene_args,
    run_expand,
)


# --- show ---------------------------------------------------------------------------------------


def outline(obstacle: CircleObstacle | Outlined) -> np.ndarray:
    """A static obstacle's outline, a closed polygon (k x 2) in metres: the one place the drawing
    learns an obstacle's shape. A circle is a polygon of CIRCLE_SIDES; every other kind is the
    outline swarm.geometry gives the world, the sensors and ORCA."""
    if isinstance(obstacle, CircleObstacle):
        a = np.linspace(0.0, 2 * math.pi, CIRCLE_SIDES, endpoint=False)
        return np.asarray(obstacle.center) + obstacle.radius * np.column_stack(
            [np.cos(a), np.sin(a)]
        )
    return corners(obstacle)


def start_heading(scenario: Scenario, i: int) -> float:
    """Robot i's start heading in radians: its own, or facing its goal (as the world places it)."""
    r = scenario.robots[i]
    if r.heading_deg is not None:
        return math.radians(r.heading_deg)
    return math.atan2(r.goal[1] - r.start[1], r.goal[0] - r.start[0])


def draw(scenario: Scenario, png: Path) -> None:
    """Draw the scene into `png` with matplotlib's Agg canvas (no display, no pyplot state)."""
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    w, h = scenario.arena.width, scenario.arena.height
    fig = Figure(figsize=(6.5 * min(max(w / h, 0.6), 1.8) + 3.2, 6.8), dpi=110)
    FigureCanvasAgg(fig)
    ax = fig.subplots()
    handles = _draw_scene(ax, scenario)
    ax.set_xlim(-0.15, w + 0.15)
    ax.set_ylim(-0.15, h + 0.15)
    ax.set_aspect("equal")
    ax.set_xticks(np.arange(0.0, w + 1e-9, 1.0))
    ax.set_yticks(np.arange(0.0, h + 1e-9, 1.0))
    ax.grid(color="0.92", linewidth=0.6, zorder=0)
    ax.set_xlabel("x (m)")
    ax.set_ylabel("y (m)")
    robots = f"{scenario.n_robots} robot{'s' if scenario.n_robots > 1 else ''}"
    title = f"{scenario.name}: {robots}, {w:g} x {h:g} m, seed {scenario.seed}"
    ax.set_title(title + "\n" + textwrap.fill(scenario.description, 80), fontsize=9, loc="left")
    ax.legend(
        handles=handles, loc="upper left", bbox_to_anchor=(1.02, 1.0), fontsize=8, frameon=False
    )
    png.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(png, bbox_inches="tight", metadata={"Software": None})


def _draw_scene(ax: Axes, s: Scenario) -> list[Artist]:
    """Everything of the scene on `ax`; returns the legend's entries."""
    from matplotlib.lines import Line2D
    from matplotlib.patches import Circle, Patch, Polygon, Rectangle

    w, h = s.arena.width, s.arena.height
    ax.add_patch(Rectangle((0, 0), w, h, fill=False, edgecolor="0.15", linewidth=3, zorder=5))
    for o in s.obstacles:
        ax.add_patch(Polygon(outline(o), facecolor="0.55", edgecolor="0.25", zorder=3))
    for m in s.moving_obstacles:
        path = np.asarray(m.waypoints)
        ax.plot(*path.T, color="tab:orange", linestyle="--", linewidth=1.2, zorder=3)
        for p in path:
            ax.add_patch(Circle(p, m.radius, fill=False, edgecolor="tab:orange", zorder=3))
        ax.add_patch(Circle(path[0], m.radius, color="tab:orange", alpha=0.6, zorder=3))
        ax.text(*path[0], f"{m.speed:g} m/s", ha="center", va="center", fontsize=6, zorder=4)
    for i in range(s.n_robots):
        _draw_robot(ax, s, i, f"C{i % 10}")
    r, ep = s.robot, s.episode
    sectors = f"{len(r.sensor_angles_deg)} IR sectors of ±{r.sensor_half_width_deg:g}°"
    start = dict(color="C0", marker="o", linestyle="", markersize=8)
    goal = dict(color="C0", marker="o", fillstyle="none", linestyle="")
    moving = dict(color="tab:orange", linestyle="--", marker="o", fillstyle="none")
    entries: list[Artist] = [Line2D([], [], color="0.15", linewidth=3, label="walls")]
    if s.obstacles:
        entries.append(Patch(facecolor="0.55", edgecolor="0.25", label="static obstacle"))
    if s.moving_obstacles:
        entries.append(Line2D([], [], **moving, label="moving obstacle (speed), path, waypoints"))
    entries += [
        Line2D([], [], **start, label=f"start: body (radius {r.radius:g} m), number"),
        Line2D([], [], color="black", linewidth=1.4, label=_heading_label(ep.heading_jitter_deg)),
        Patch(color="C0", alpha=0.15, label=f"{sectors}, {r.ir_range:g} m beyond the body"),
        Line2D([], [], color="C0", marker="x", linestyle=":", label="goal, and the way to it"),
        Line2D([], [], **goal, label=f"goal tolerance ({ep.goal_tolerance:g} m)"),
    ]
    if ep.start_jitter > 0:
        jitter = f"start and goal jitter (±{ep.start_jitter:g} m in x and y)"
        entries.append(Patch(fill=False, edgecolor="C0", linestyle="--", label=jitter))
    return entries


def _heading_label(jitter_deg: float) -> str:
    return f"start heading (±{jitter_deg:g}° jitter)" if jitter_deg > 0 else "start heading"


def _draw_robot(ax: Axes, s: Scenario, i: int, colour: str) -> None:
    """Robot i: its IR sectors, body and heading at its start, its way to its goal, its goal's
    tolerance, and the jitter envelope of both."""
    from matplotlib.patches import Circle, Rectangle, Wedge

    r, ep, spec = s.robot, s.episode, s.robots[i]
    heading = start_heading(s, i)
    for angle in r.sensor_angles_deg:
        mid = math.degrees(heading) + angle
        half = r.sensor_half_width_deg
        reach = r.radius + r.ir_range
        wedge = Wedge(spec.start, reach, mid - half, mid + half, width=r.ir_range)
        wedge.set(color=colour, alpha=0.09, linewidth=0, zorder=1)
        ax.add_patch(wedge)
    ax.plot(*np.array([spec.start, spec.goal]).T, color=colour, linestyle=":", alpha=0.5)
    j = ep.start_jitter
    if j > 0:
        for x, y in (spec.start, spec.goal):
            square = Rectangle((x - j, y - j), 2 * j, 2 * j, fill=False, edgecolor=colour)
            square.set(linestyle="--", linewidth=0.7, zorder=2)
            ax.add_patch(square)
    ax.add_patch(Circle(spec.start, r.radius, color=colour, alpha=0.85, zorder=4))
    spread = ep.heading_jitter_deg
    for dh in (-spread, 0.0, spread) if spread > 0 else (0.0,):
        a = heading + math.radians(dh)
        tip = np.asarray(spec.start) + 2.2 * r.radius * np.array([math.cos(a), math.sin(a)])
        width = 1.4 if dh == 0 else 0.6
        ax.plot(*np.array([spec.start, tip]).T, color="black", linewidth=width, zorder=5)
    tolerance = Circle(spec.goal, ep.goal_tolerance, fill=False, edgecolor=colour, zorder=6)
    ax.add_patch(tolerance)
    ax.plot(*spec.goal, marker="x", color=colour, markersize=5, zorder=6)
    if s.n_robots <= LABELLED_ROBOTS:
        ax.text(*spec.start, str(i), ha="center", va="center", fontsize=6, color="w", zorder=6)
        ax.annotate(
            str(i), spec.goal, xytext=(4, 4), textcoords="offset points", fontsize=6, color=colour
        )


def run_show(ns: argparse.Namespace) -> int:
    scenario = scenario_from_args(ns)
    png = ns.png or Path(f"{scenario.name}.png")
    draw(scenario, png)
    print(png)
    return 0


def add_show_args(p: argparse.ArgumentParser) -> None:
    add_scene_args(p)
    p.add_argument(
        "--png", type=Path, metavar="OUT", help="where the PNG goes (default: ./NAME.png)"
    )


SHOW = Command("show", "draw the scene into a PNG", add_show_args, run_show)


# --- swarm scene --------------------------------------------------------------------------------

SUBCOMMANDS = (EXPAND, SHOW)


def add_args(p: argparse.ArgumentParser) -> None:
    sub = p.add_subparsers(dest="scene_command", required=True, metavar="SUBCOMMAND")
    for c in SUBCOMMANDS:
        c.add_args(sub.add_parser(c.name, help=c.help, description=c.description))


def run(ns: argparse.Namespace) -> int:
    return next(c for c in SUBCOMMANDS if c.name == ns.scene_command).run(ns)


SCENE = Command(
    "scene", "see a scenario as the swarm runs it: expand (TOML), show (PNG)", add_args, run
)
