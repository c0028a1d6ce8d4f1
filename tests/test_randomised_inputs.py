"""Findings of the seeded robustness audit (docs/notes/2026-12-17-session-12-robustness.md): each
test is an input that a scene's validation lets through and that once hung, crashed or corrupted
something, checked against the real engine or the real app."""
import sqlite3
import subprocess
import sys
import textwrap

import numpy as np
import pytest

from conftest import ROOT
from engine import World
from engine.scene import SceneError, scene_from_dict
from learner.buffer import Cases, DeferralBuffer
from learner.defaults import default_model_dir
from learner.factory import make_solver
from learner.model import load_model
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


def three_cases():
    """Three deferred cases of a plausible shape (five features, distinct in float16)."""
    features = np.array([[0.0, 0.5, 1.0, 1.5, 2.0], [1.0, 0.5, 1.0, 1.5, 2.0], [2.0, 0.5, 1.0, 1.5, 2.0]])
    return Cases(features=features, pk=np.ones((3, 4)), label=np.full((3, 4), 2.0), scale=np.ones(3),
                 m_eff=np.full(3, 10.0), count=np.full(3, 2), friction=np.full(3, 0.2),
                 reason=np.array(["uncertain"] * 3, dtype=object), g_dt=1 / 6, method="box2d-lite",
                 feature_spec="k2-nb1-v1", scene="s", model_version="v1")


def all_finite(loaded):
    return all(np.isfinite(loaded[key]).all() for key in ("features", "pk", "label", "scale", "m_eff", "friction"))


def test_non_finite_cases_are_left_out_and_do_not_fail_the_batch(tmp_path):
    # A NaN went to SQLite as NULL, which the table refuses: the whole commit failed (every world's
    # cases in its group), the service answered 503 and the world retried the same cases for ever.
    cases = three_cases()
    cases.scale[1] = np.nan
    cases.features[2, 3] = 1e39  # finite here, infinite as the float32 the buffer stores
    buffer = DeferralBuffer(tmp_path / "b.sqlite")
    assert buffer.append(cases) == 1
    loaded = buffer.load("box2d-lite", "k2-nb1-v1")
    assert loaded["features"].shape == (1, 5) and all_finite(loaded)
    buffer.close()


def test_non_finite_rows_a_buffer_already_holds_are_not_loaded(tmp_path):
    buffer = DeferralBuffer(tmp_path / "b.sqlite")
    assert buffer.append(three_cases()) == 3
    # As an older buffer may hold them: one row's features made infinite behind the buffer's back.
    blob = np.array([0.0, np.inf, 1.0, 1.5, 2.0], dtype=np.float32).tobytes()
    with sqlite3.connect(tmp_path / "b.sqlite") as db:
        db.execute("UPDATE cases SET features = ? WHERE id = (SELECT MIN(id) FROM cases)", (blob,))
    loaded = buffer.load("box2d-lite", "k2-nb1-v1")
    assert loaded["id"].shape == (2,) and all_finite(loaded)
    assert buffer.size() == 3  # still stored: only kept out of training
    buffer.close()


def test_a_hybrid_world_hit_at_an_absurd_speed_stores_only_finite_cases(tmp_path):
    # A valid scene (a box falling at 10^200 m/s onto the ground) whose deferred cases carried
    # an infinite tolerance scale and features into the buffer, and so into the next retrain.
    doc = {"bodies": [GROUND, {"size": [1, 1], "mass": 1, "position": [0, 0.4], "velocity": [0, -1e200]}]}
    scene = scene_from_dict(doc)
    buffer = DeferralBuffer(tmp_path / "b.sqlite")
    model = load_model(default_model_dir("box2d-lite"))
    world = World(scene, solver=make_solver("hybrid", scene, model=model, buffer=buffer, scene_label="fast"))
    deferred = sum(world.step()["deferred"] for _ in range(30))
    world.solver.flush()
    loaded = buffer.load(model.method, model.spec.key)
    assert deferred > 0 and buffer.size() == loaded["id"].shape[0] and all_finite(loaded)
    buffer.close()


def long_lever_joint(method, sleep=False):
    """A heavy 5 mm box pinned to a static box 740 km away: the joint's 2x2 effective mass,
    k11 k22 - k12^2, rounds to exactly zero (every term is about 10^28, their difference 10^10)."""
    return {"bodies": [{"size": [1, 1], "mass": None}, {"size": [0.005, 0.005], "mass": 1000, "position": [240891, 696853]}],
            "joints": [{"body1": 0, "body2": 1, "anchor": [0, 0]}], "gravity": [0, 0],
            "solver": {"method": method, **({"sleep": True} if sleep else {})}}


@pytest.mark.parametrize("method", ["box2d-lite", "soft-step"])
@pytest.mark.parametrize("sleep, separate", [(False, False), (False, True), (True, False)])
def test_a_joint_whose_effective_mass_rounds_to_singular_leaves_the_world_non_finite(method, sleep, separate):
    # numba raised ZeroDivisionError from the joint kernel (half way through a step); the C++
    # original divides by zero as IEEE does, and the world then says it is no longer finite.
    world = World(scene_from_dict(long_lever_joint(method, sleep)))
    world.separate_calls = separate
    world.step(2)
    assert world.step_count == 2 and not world.is_finite()


def test_a_singular_joint_over_http_is_a_200_then_a_409(tmp_path):
    with service_client(tmp_path) as client:
        for method in ("box2d-lite", "soft-step"):
            world = client.post("/v1/worlds", json={"spec": long_lever_joint(method), "solver": "analytic"})
            assert world.status_code == 201, world.text
            url = world.headers["location"]
            r = client.post(f"{url}/step", json={"steps": 3})
            assert r.status_code == 200, r.text
            assert r.json()["finite"] is False and r.json()["step"] == 3
            assert client.post(f"{url}/step", json={"steps": 1}).json()["error"] == "non_finite_state"
