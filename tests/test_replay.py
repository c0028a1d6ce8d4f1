"""The replay command writes a trajectory in the scene format."""
import json
import subprocess
import sys

from engine import World, load_scene
from engine.scene import read_json


def test_replay_writes_one_frame_per_step(tmp_path):
    out = tmp_path / "bomb.json.gz"
    result = subprocess.run([sys.executable, "-m", "cli.main", "replay", "bomb_box", "--steps", "40",
                             "--params", json.dumps({"x": -2.5}), "--out", str(out)],
                            capture_output=True, text=True, timeout=120)
    assert result.returncode == 0, result.stderr
    data = read_json(out)
    assert data["format"] == "impulse-scene/1" and data["steps"] == 40 and len(data["frames"]) == 40
    world = World(load_scene("bomb_box", {"x": -2.5}))
    world.step(40)
    assert data["frames"][-1]["position"] == world.state()["position"]
    assert data["frames"][0]["step"] == 1 and "contacts" in data["frames"][0]


def test_replay_rejects_bad_scene_with_a_clear_error():
    result = subprocess.run([sys.executable, "-m", "cli.main", "replay", "nowhere_scene", "--steps", "5"],
                            capture_output=True, text=True, timeout=60)
    assert result.returncode == 2
    assert "scene" in result.stderr and "Traceback" not in result.stderr
