"""The certified solve: passes until every arbiter meets the certificate, reported honestly."""
import numpy as np
import pytest

from engine import World
from engine.integrate import integrate_velocities
from engine.catalog import scene_dict
from engine.scene import SceneError, scene_from_dict
from engine.solvers.box2d_lite import iterate
from engine.solvers.certified import (CERTIFICATE, certificate_limits, certificate_scale, certified_passes,
                                      residuals)


def certified_scene(name, params=None, **options):
    data = scene_dict(name, params)
    data["solver"] = {"method": "box2d-lite", "certify": True, **options}
    return scene_from_dict(data)


def failing(world):
    """How many arbiters fail the certificate in the world's current state."""
    arb = world.arbiters
    g_dt = certificate_scale(*world.gravity.tolist(), world.dt)
    limit = certificate_limits(arb, world.inv_mass, g_dt, CERTIFICATE)
    return int((residuals(arb, np.ones(arb.body1.shape[0], np.bool_), world.bodies) >= limit).sum())


def solve_state_after_prestep(world, steps):
    """The world after `steps` steps and the next step's collide and pre-step (separate calls)."""
    world.separate_calls = True
    world.step(steps)
    world.collide()
    world.prestep()


def test_every_step_ends_certified_or_says_how_many_are_not():
    world = World(certified_scene("bomb_pyramid", {"x": -1.7}))
    world.separate_calls = True
    passes = []
    for _ in range(80):
        # The separate calls' step, split to look between the solve and the integration.
        world.collide()
        world.prestep()
        stats = world.solver.solve(world)
        assert stats["uncertified"] == failing(world)
        passes.append(stats["passes"])
        integrate_velocities(world.bodies, world.dt)
        world.step_count += 1
    # The bomb lands inside these steps: some steps need far more than the scene's 10 passes.
    assert max(passes) > 30


def test_the_lane_certificate_counts_what_the_residuals_count():
    # A state in mid-impact, a few plain passes in: many arbiters fail, and both counts agree.
    world = World(certified_scene("bomb_pyramid", {"x": 0.9}))
    solve_state_after_prestep(world, 45)
    arb = world.arbiters
    awake = np.ones(arb.body1.shape[0], np.bool_)
    iterate(arb, world.joints, world.bodies, 3, True, awake, world.joint_awake)
    before = failing(world)
    assert before > 0
    g_dt = certificate_scale(*world.gravity.tolist(), world.dt)
    state = world.solve_state()
    # No passes at all: the count is the residuals' count of the state as it is.
    passes, uncertified = certified_passes(arb, world.joints, world.bodies, awake, world.joint_awake, g_dt, 0)
    assert (passes, uncertified) == (0, before)
    world.set_solve_state(state)
    passes, uncertified = certified_passes(arb, world.joints, world.bodies, awake, world.joint_awake, g_dt, 1000)
    assert uncertified == failing(world) == 0 and 0 < passes < 1000


def test_the_cap_is_honoured_and_reported():
    world = World(certified_scene("bomb_pyramid", {"x": 0.9}, max_iterations=3))
    for _ in range(60):
        stats = world.step()
        assert stats["passes"] <= 3
    assert world.last_stats["uncertified"] > 0


def test_one_call_and_separate_calls_are_bit_for_bit():
    one = World(certified_scene("bomb_stack", {"x": -4.3}))
    two = World(certified_scene("bomb_stack", {"x": -4.3}))
    two.separate_calls = True
    for _ in range(90):
        a, b = one.step(), two.step()
        assert a == b
    assert np.array_equal(one.pos, two.pos) and np.array_equal(one.vel, two.vel)
    assert np.array_equal(one.arbiters.pn, two.arbiters.pn)


def test_a_resting_pyramid_stays_at_rest_and_costs_few_passes():
    world = World(certified_scene("pyramid_11"))
    world.step(300)
    passes = [world.step()["passes"] for _ in range(60)]
    assert np.abs(world.vel).max() < 1e-3
    assert np.mean(passes) < 10  # fewer than the plain solve's 10: the warm start is already certified


def test_joints_get_at_least_the_scenes_passes():
    # A pendulum has no contacts: the certificate has nothing to judge, the joint still holds.
    plain = World(scene_from_dict(scene_dict("pendulum")))
    world = World(certified_scene("pendulum"))
    plain.step(120)
    world.step(120)
    assert world.last_stats["passes"] == world.iterations
    assert np.array_equal(world.pos, plain.pos)


def test_zero_gravity_still_certifies():
    data = scene_dict("bomb_box", {"x": 0.5})
    data["gravity"] = [0.0, 0.0]
    data["bodies"][1]["velocity"] = [0.0, -5.0]
    data["solver"] = {"method": "box2d-lite", "certify": True}
    world = World(scene_from_dict(data))
    for _ in range(200):
        stats = world.step()
        assert stats["uncertified"] == 0


@pytest.mark.parametrize("solver, field", [
    ({"certify": True, "adaptive": True}, "solver.certify"),
    ({"max_iterations": 50}, "solver.max_iterations"),
    ({"certify": True, "max_iterations": 0}, "solver.max_iterations"),
])
def test_bad_certify_options_name_their_field(solver, field):
    data = scene_dict("bomb_box")
    data["solver"] = {"method": "box2d-lite", **solver}
    with pytest.raises(SceneError) as err:
        scene_from_dict(data)
    assert err.value.field == field


def test_certify_needs_accumulated_impulses():
    data = scene_dict("bomb_box")
    data["accumulate_impulses"] = False
    data["solver"] = {"method": "box2d-lite", "certify": True}
    with pytest.raises(SceneError) as err:
        scene_from_dict(data)
    assert err.value.field == "solver.certify"


def test_a_hybrid_world_over_a_certified_scene_is_the_certified_solve():
    from learner.defaults import default_model_dir
    from learner.factory import make_solver
    from learner.model import load_model

    scene = certified_scene("bomb_pyramid", {"x": 3.6})
    analytic = World(scene)
    hybrid = World(scene, solver=make_solver("hybrid", scene, load_model(default_model_dir())))
    for _ in range(70):
        a, h = analytic.step(), hybrid.step()
        assert (h["passes"], h["uncertified"]) == (a["passes"], a["uncertified"])
        assert h["deferred"] == h["deferral_reasons"]["no_model"] == h["arbiters"]
    assert np.array_equal(analytic.pos, hybrid.pos) and np.array_equal(analytic.vel, hybrid.vel)
