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


def test_a_certified_replay_counts_each_steps_passes(tmp_path):
    out = tmp_path / "pyramid.json"
    result = subprocess.run([sys.executable, "-m", "cli.main", "replay", "bomb_stack", "--steps", "70", "--certify",
                             "--params", json.dumps({"x": 0.9}), "--out", str(out)],
                            capture_output=True, text=True, timeout=300)
    assert result.returncode == 0, result.stderr
    frames = read_json(out)["frames"]
    passes = [f["passes"] for f in frames]
    assert all(f["uncertified"] == 0 for f in frames)
    # At rest before the bomb lands the warm start is certified as it is; the impact needs more
    # passes than the scene's 10.
    assert min(passes) == 0 and max(passes) > 10


def test_replay_rejects_bad_scene_with_a_clear_error():
    result = subprocess.run([sys.executable, "-m", "cli.main", "replay", "nowhere_scene", "--steps", "5"],
                            capture_output=True, text=True, timeout=60)
    assert result.returncode == 2
    assert "scene" in result.stderr and "Traceback" not in result.stderr
