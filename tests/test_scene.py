"""Scene files: round trips and validation errors that name the field."""
import json
import math

import pytest

from engine import SceneError, load_scene, scene_from_dict
from engine.catalog import scene_dict
from engine.scene import save_scene


def base():
    return {"format": "impulse-scene/1", "name": "t", "dt": 1 / 60, "iterations": 10,
            "gravity": [0, -10], "bodies": [{"size": [100, 20], "mass": None, "position": [0, -10]},
                                            {"size": [1, 1], "mass": 1.0, "position": [0, 1]}],
            "joints": []}


@pytest.mark.parametrize("mutate,field", [
    (lambda d: d["bodies"][1].update(mass=-1.0), "bodies[1].mass"),
    (lambda d: d["bodies"][1].update(mass=0), "bodies[1].mass"),
    (lambda d: d["bodies"][1].update(size=[1, 0]), "bodies[1].size[1]"),
    (lambda d: d["bodies"][1].update(size=[1]), "bodies[1].size"),
    (lambda d: d["bodies"][1].update(position=[math.nan, 0]), "bodies[1].position[0]"),
    (lambda d: d["bodies"][1].update(velocity=[0, math.inf]), "bodies[1].velocity[1]"),
    (lambda d: d["bodies"][1].update(colour="red"), "bodies[1].colour"),
    (lambda d: d["bodies"][1].pop("size"), "bodies[1].size"),
    (lambda d: d["bodies"][1].update(friction="high"), "bodies[1].friction"),
    (lambda d: d.update(dt=0), "dt"),
    (lambda d: d.update(iterations=2.5), "iterations"),
    (lambda d: d.update(gravity=[0, "down"]), "gravity[1]"),
    (lambda d: d.update(warm_starting="yes"), "warm_starting"),
    (lambda d: d.update(extra=1), "extra"),
    (lambda d: d.update(format="impulse-scene/2"), "format"),
    (lambda d: d.update(bodies=[]), "bodies"),
    (lambda d: d.update(joints=[{"body1": 0, "body2": 7, "anchor": [0, 0]}]), "joints[0].body2"),
    (lambda d: d.update(joints=[{"body1": -1, "body2": 1, "anchor": [0, 0]}]), "joints[0].body1"),
    (lambda d: d.update(joints=[{"body1": 0, "body2": 1}]), "joints[0].anchor"),
    (lambda d: d.update(joints=[{"body1": 1, "body2": 1, "anchor": [0, 0]}]), "joints[0].body2"),
    (lambda d: d.update(solver={"method": "magic"}), "solver.method"),
])
def test_validation_names_the_field(mutate, field):
    data = base()
    mutate(data)
    with pytest.raises(SceneError) as info:
        scene_from_dict(data)
    assert info.value.field == field
    assert field in str(info.value)


def test_round_trip_json_and_gzip(tmp_path):
    scene = load_scene("dominos")
    for name in ("s.json", "s.json.gz"):
        save_scene(scene, tmp_path / name)
        assert load_scene(str(tmp_path / name)) == scene


def test_saved_scene_is_the_documented_format(tmp_path):
    save_scene(load_scene("pendulum"), tmp_path / "p.json", frames=[])
    data = json.loads((tmp_path / "p.json").read_text())
    assert data["format"] == "impulse-scene/1"
    assert data["joints"][0] == {"body1": 0, "body2": 1, "anchor": [0.0, 11.0], "softness": 0.0, "bias_factor": 0.2}
    assert data["steps"] == 0 and data["frames"] == []


def test_catalog_parameters_are_validated():
    with pytest.raises(SceneError) as info:
        scene_dict("bomb_box", {"mass": 3})
    assert info.value.field == "params.mass"
    with pytest.raises(SceneError) as info:
        scene_dict("bomb_box", {"x": float("nan")})
    assert info.value.field == "params.x"
    with pytest.raises(SceneError) as info:
        scene_dict("pyramid", {"rows": 10_000})
    assert info.value.field == "params.rows"


def test_catalog_names_with_suffixes():
    assert len(load_scene("pyramid_20").bodies) == 1 + 20 * 21 // 2
    assert len(load_scene("tall_stack_30").bodies) == 31
    assert load_scene("bomb_box_-25").bodies[2].position == (-2.5, 15.0)
    assert load_scene("bomb_box", {"x": 1.0, "spin": 3.0}).bodies[2].angular_velocity == 3.0
    with pytest.raises(SceneError):
        load_scene("no_such_scene")
