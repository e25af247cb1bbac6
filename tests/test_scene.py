"""`swarm scene expand|show`: every shipped scenario expands to TOML that loads back equal, and
draws into a PNG."""

import json
import math
import re
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from cli.main import main
from lab.scene import expanded_toml, outline
from swarm import geometry
from swarm.config import BoxObstacle, CircleObstacle, load_scenario

ROOT = Path(__file__).parent.parent
SCENARIOS = sorted((ROOT / "deploy" / "scenarios").glob("*.toml"))
PNG_HEADER = b"\x89PNG\r\n\x1a\n"


def expand(capsys, *argv: str) -> str:
    assert main(["scene", "expand", *argv]) == 0
    return capsys.readouterr().out


@pytest.mark.parametrize("path", SCENARIOS, ids=lambda p: p.stem)
def test_expand_loads_back_equal(tmp_path, capsys, path):
    out = tmp_path / f"{path.stem}.toml"
    out.write_text(expand(capsys, str(path)))
    assert load_scenario(out) == load_scenario(path)
    assert "formations" not in out.read_text()


def test_expand_writes_every_robot_and_field(tmp_path, capsys):
    text = expand(capsys, str(ROOT / "deploy" / "scenarios" / "circle16.toml"))
    assert text.count("[[robots]]") == 16
    assert "start = [5.0, 3.0]\ngoal = [1.0, 3.0]\n" in text  # robot 0, on one line each
    assert "alpha = 0.4" in text and "[clock]" in text  # the defaults too


def test_expand_takes_set_and_robots(tmp_path, capsys):
    path = ROOT / "deploy" / "scenarios" / "circle16.toml"
    out = tmp_path / "e.toml"
    out.write_text(expand(capsys, str(path), "--robots", "5", "--set", "arena.width=7.0"))
    s = load_scenario(out)
    assert s.n_robots == 5 and s.arena.width == 7.0
    assert s.robots == load_scenario(path).robots[:5]


def test_expand_of_a_random_scene_shows_its_draw():
    """[random] stays (loading draws the same robots again); the draw follows, as comments."""
    s = load_scenario(ROOT / "deploy" / "scenarios" / "random.toml")
    text = expanded_toml(s)
    assert "[random]" in text and "[[robots]]" not in text
    first = s.robots[0]
    assert f"# robots[0]: start = [{first.start[0]}, {first.start[1]}]" in text


@pytest.mark.parametrize("path", SCENARIOS, ids=lambda p: p.stem)
def test_show_writes_a_png(tmp_path, capsys, path):
    png = tmp_path / "out" / "scene.png"
    assert main(["scene", "show", str(path), "--png", str(png)]) == 0
    assert capsys.readouterr().out.strip() == str(png)
    data = png.read_bytes()
    assert len(data) > 0 and data.startswith(PNG_HEADER)
    assert data[12:16] == b"IHDR" and int.from_bytes(data[16:20]) > 100  # width in pixels


def test_show_names_the_png_after_the_scenario(tmp_path, capsys, monkeypatch):
    monkeypatch.chdir(tmp_path)
    path = ROOT / "deploy" / "scenarios" / "random.toml"
    assert main(["scene", "show", str(path), "--robots", "30"]) == 0
    assert capsys.readouterr().out.strip() == "random.png"
    assert (tmp_path / "random.png").read_bytes().startswith(PNG_HEADER)


def test_a_bad_scene_is_one_line_and_exit_code_2(tmp_path, capsys):
    bad = tmp_path / "bad.toml"
    bad.write_text(
        "name = 'b'\n[[formations]]\nkind = 'circle'\nn = 0\ncenter = [1.0, 1.0]\nradius = 0.5\n"
    )
    assert main(["scene", "show", str(bad), "--png", str(tmp_path / "b.png")]) == 2
    assert f"error: {bad}: formations[0].n: expected at least one robot" in capsys.readouterr().err
    assert not (tmp_path / "b.png").exists()
    with pytest.raises(SystemExit) as exit_:
        main(["scene"])
    assert exit_.value.code == 2


def test_every_shipped_scenario_is_drawn_in_the_docs():
    for path in SCENARIOS:
        assert (ROOT / "docs" / "scenes" / f"{load_scenario(path).name}.png").is_file(), path


def test_the_docs_formations_load(tmp_path):
    """Every `toml` example of docs/SCENES.md is a formation that expands in a 6 x 6 m arena."""
    doc = (ROOT / "docs" / "SCENES.md").read_text(encoding="utf-8")
    examples = re.findall(r"```toml\n(.*?)```", doc, re.S)
    assert len(examples) == 4
    for text in examples:
        path = tmp_path / "doc.toml"
        path.write_text(f"name = 'doc'\n{text}[arena]\nwidth = 6.0\nheight = 6.0\n")
        assert load_scenario(path).n_robots > 1


def test_every_static_obstacle_is_drawn_by_its_outline():
    """A circle as a polygon round it; any other kind as swarm.geometry outlines it."""
    circle = outline(CircleObstacle(center=(1.0, 2.0), radius=0.5))
    assert np.allclose(np.hypot(*(circle - (1.0, 2.0)).T), 0.5) and len(circle) >= 32
    box = BoxObstacle(center=(1.0, 1.0), size=(0.4, 0.2), angle_deg=30.0)
    assert np.array_equal(outline(box), geometry.outline(box))
    assert math.isclose(np.ptp(outline(BoxObstacle((0.0, 0.0), (0.4, 0.2)))[:, 0]), 0.4)


@pytest.mark.integration
def test_a_wall_and_a_circle_of_sixteen_run_in_the_swarm_and_in_orca(procs, tmp_path):
    """circle16_wall.toml (a segment wall, a circle formation of 16): `swarm up`, `swarm eval`
    of its table and the ORCA baseline all run it, and see the same sixteen robots."""
    scene = str(ROOT / "deploy" / "scenarios" / "circle16_wall.toml")
    up = procs.run("up", scene, "--episodes", "1", *procs.own(tmp_path / "up"), "--quiet")
    assert up.returncode == 0, up.stderr
    ev = procs.run(
        "eval", scene, "--table", str(tmp_path / "up" / "qtable.npz"), "--episodes", "1",
        *procs.own(tmp_path / "eval"), "--quiet",
    )  # fmt: skip
    assert ev.returncode == 0, ev.stderr
    summary = json.loads((tmp_path / "eval" / "summary.json").read_text(encoding="utf-8"))
    assert summary["n_robots"] == 16 and summary["eval"]["robot_episodes"] == 16
    orca = subprocess.run(
        [sys.executable, "-m", "lab.orca", scene, "--episodes", "1", "--seeds", "0"],
        capture_output=True, text=True, timeout=300, cwd=ROOT,
    )  # fmt: skip
    assert orca.returncode == 0, orca.stderr
    assert json.loads(orca.stdout)["runs"][0]["robot_episodes"] == 16
