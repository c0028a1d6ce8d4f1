"""The engine against the recordings of the original C++ Box2D-Lite (float64 build).

Every position must match within 1e-6 m and every rotation within 1e-6 rad at every step up
to the scene's horizon (tests/data/REFERENCE.md); past it the scenes are chaotic.
"""
import numpy as np
import pytest

from conftest import IN_CI, REFERENCE_DIR, reference_files
from engine import World, load_scene
from engine.scene import read_json, scene_from_dict

# From the reference README's table: the last step at which the float32 and float64 builds agree.
HORIZON = {"single_box": 120, "pendulum": 300, "vertical_stack": 600, "pyramid_11": 95}


def horizon(name):
    if name in HORIZON:
        return HORIZON[name]
    if name.startswith("bomb_box"):
        return 138
    if name.startswith("bomb_stack"):
        return 11
    raise KeyError(name)


FILES = reference_files()
if IN_CI and not FILES:
    raise RuntimeError(f"no reference recordings under {REFERENCE_DIR}; CI requires them")


@pytest.mark.parametrize("path", FILES, ids=[p.name.split(".")[0] for p in FILES])
def test_matches_reference_within_horizon(path, reference_dir):
    data = read_json(path)
    world = World(scene_from_dict(data))
    last = horizon(data["name"])
    for frame in data["frames"][:last]:
        world.step()
        assert world.step_count == frame["step"]
        pos_err = np.abs(world.pos - np.array(frame["position"])).max()
        rot_err = np.abs(world.angle - np.array(frame["rotation"])).max()
        assert pos_err <= 1e-6, f"step {frame['step']}: position off by {pos_err:.3e} m"
        assert rot_err <= 1e-6, f"step {frame['step']}: rotation off by {rot_err:.3e} rad"
        assert world.contact_count == frame["contacts"], f"step {frame['step']}: contact count"


@pytest.mark.parametrize("name", ["single_box", "pendulum", "vertical_stack", "pyramid_11",
                                  "bomb_box_-25", "bomb_stack_50"])
def test_catalog_builds_the_recorded_scenes(name, reference_dir):
    recorded = read_json(reference_dir / f"{name}.json.gz")
    built = load_scene(name).to_dict()
    assert built["bodies"] == recorded["bodies"]
    assert built["joints"] == recorded["joints"]
    for key in ("dt", "iterations", "gravity", "accumulate_impulses", "warm_starting", "position_correction"):
        assert built[key] == recorded[key], key


@pytest.mark.parametrize("path", FILES, ids=[p.name.split(".")[0] for p in FILES])
def test_matches_reference_bit_for_bit_at_every_frame(path, reference_dir):
    """Beyond the 1e-6 bar: the port performs the C++ arithmetic in the same order, so on this
    platform every frame of every recording, past the horizon too, is reproduced exactly (a
    past-horizon difference here means an operation order changed, even if within tolerance)."""
    data = read_json(path)
    world = World(scene_from_dict(data))
    for frame in data["frames"]:
        world.step()
        assert world.pos.tolist() == frame["position"], f"step {frame['step']}"
        assert world.angle.tolist() == frame["rotation"], f"step {frame['step']}"
