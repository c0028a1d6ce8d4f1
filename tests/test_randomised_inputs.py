"""Findings of the seeded robustness audit (docs/notes/2026-12-17-session-12-robustness.md): each
test is an input that a scene's validation lets through and that once hung, crashed or corrupted
something, checked against the real engine or the real app."""
import subprocess
import sys
import textwrap

import pytest

from conftest import ROOT
from engine import World
from engine.scene import SceneError, scene_from_dict
from service_helpers import service_client

# Far longer than any of these steps take (well under a second once compiled), so only a step
# that does not end can run into it.
HANG_LIMIT_S = 240


def run_child(code):
    """Run `code` in a fresh interpreter at the repository root; (returncode, stdout)."""
    done = subprocess.run([sys.executable, "-c", textwrap.dedent(code)], cwd=ROOT, capture_output=True, text=True,
                          timeout=HANG_LIMIT_S)
    assert done.returncode == 0, done.stderr[-2000:]
    return done.stdout


def test_a_soft_step_body_moving_millions_of_thicknesses_ends_its_step():
    # A blown-up state moves bodies at absurd speeds; soft-step's sweep sampled such a body's
    # path once per half thickness against every body near it (here 10^12 samples), so the step
    # never ended. The step must end, and leave the body where it moved.
    out = run_child("""
        from engine import World
        from engine.scene import scene_from_dict
        doc = {"bodies": [{"size": [0.01, 0.01], "mass": 1, "velocity": [1e12, 1e12]},
                          {"size": [1, 1], "mass": None, "position": [10, 12]}],
               "gravity": [0, 0], "solver": {"method": "soft-step", "speed_margin": False}}
        world = World(scene_from_dict(doc))
        world.step()
        print(world.pos[0, 0], world.pos[0, 1])
    """)
    x, y = map(float, out.split())
    assert x == y == pytest.approx(1e12 / 60.0, rel=1e-12)


GROUND = {"size": [100, 20], "mass": None, "position": [0, -10]}


def box_on_ground(size, mass):
    """A soft-step scene: one box of `size` and `mass` resting on the ground."""
    return {"bodies": [GROUND, {"size": [size, size], "mass": mass, "position": [0, 0.49 * size]}],
            "solver": {"method": "soft-step"}}


# Positive, finite masses and sizes whose inverse mass or inertia (m (w^2 + h^2) / 12) leaves the
# float range: the body was admitted, and soft-step's first contact divided by zero.
UNINVERTIBLE = [
    (1.0, 1e308, "mass"),     # the inertia overflows: no rotation at all
    (1e200, 1.0, "size"),     # the squares overflow
    (1e-170, 1.0, "size"),    # the squares underflow: an infinite inverse inertia
    (1.0, 1e-320, "mass"),    # a subnormal mass: an infinite inverse mass
]


@pytest.mark.parametrize("size, mass, key", UNINVERTIBLE)
def test_a_body_whose_inverse_mass_or_inertia_overflows_is_refused_naming_it(size, mass, key):
    with pytest.raises(SceneError) as refused:
        scene_from_dict(box_on_ground(size, mass))
    assert refused.value.field == f"bodies[1].{key}"


@pytest.mark.parametrize("size, mass", [(1e-3, 1e4), (1e3, 1e-3), (1e-3, 1e-3), (1e3, 1e4)])
def test_extreme_but_invertible_bodies_are_admitted_and_step_finitely(size, mass):
    world = World(scene_from_dict(box_on_ground(size, mass)))
    world.step(5)
    assert world.is_finite()


def test_an_uninvertible_body_over_http_is_a_422_and_no_world(tmp_path):
    with service_client(tmp_path) as client:
        for size, mass, key in UNINVERTIBLE:
            r = client.post("/v1/worlds", json={"spec": box_on_ground(size, mass), "solver": "analytic"})
            assert r.status_code == 422, r.text
            assert r.json()["field"] == f"spec.bodies[1].{key}"
        assert client.get("/v1/worlds").json()["worlds"] == []


@pytest.mark.parametrize("request_body, field", [
    ({"scene": "heavy_plank", "params": {"mass": -0.5}}, "params.mass"),     # each in range, a negative mass
    ({"scene": "hanging_chain", "params": {"links": 3, "load": 0}}, "params"),  # two given: either may be at fault
    ({"scene": "plates_0"}, "scene"),                                          # the suffix: thickness 0
    ({"scene": "bullet", "params": {"mass": 5e-324}}, "params.mass"),
])
def test_catalog_params_that_build_an_invalid_body_name_the_request_field(tmp_path, request_body, field):
    # The scene's own validation names a body (`bodies[3].mass`) that the request never mentioned.
    with service_client(tmp_path) as client:
        r = client.post("/v1/worlds", json={**request_body, "solver": "analytic"})
        assert r.status_code == 422, r.text
        body = r.json()
        assert body["field"] == field and body["error"] == "invalid_scene"
        assert "bodies[" in body["detail"]  # and says which body it would have built wrong
        assert client.get("/v1/worlds").json()["worlds"] == []


def test_a_catalog_name_whose_suffix_builds_an_invalid_scene_is_not_served(tmp_path):
    with service_client(tmp_path) as client:
        r = client.get("/v1/scenes/plates_0")
        assert r.status_code == 422 and r.json()["field"] == "name"
        assert client.get("/v1/scenes/plates_5").status_code == 200
