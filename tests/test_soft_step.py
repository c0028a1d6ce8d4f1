"""The soft-step method: option validation, the solver seam, conservation, speculative contacts."""
import dataclasses
import numpy as np
import pytest

from engine.options import SoftStepOptions
from engine import SceneError, World, load_scene, scene_from_dict
from engine.catalog import scene_dict
from engine.solvers import soft_step
from engine.solvers.soft_step import SoftStepMethod, SoftStepSolver


def soft_scene(name, **options):
    data = scene_dict(name)
    data["solver"] = {"method": "soft-step", **options}
    return scene_from_dict(data)


@pytest.mark.parametrize("options, field", [
    ({"substeps": 0}, "solver.substeps"),
    ({"substeps": 2.5}, "solver.substeps"),
    ({"substeps": "4"}, "solver.substeps"),
    ({"contact_hertz": -1.0}, "solver.contact_hertz"),
    ({"joint_damping_ratio": float("nan")}, "solver.joint_damping_ratio"),
    ({"block_solve": "yes"}, "solver.block_solve"),
    ({"relax_iterations": -1}, "solver.relax_iterations"),
    ({"max_push_speed": 0.0}, "solver.max_push_speed"),
    ({"bogus": 1}, "solver.bogus"),
])
def test_bad_options_name_their_field(options, field):
    with pytest.raises(SceneError) as err:
        soft_scene("single_box", **options)
    assert err.value.field == field


def test_box2d_lite_takes_no_soft_step_options():
    data = scene_dict("single_box")
    data["solver"] = {"method": "box2d-lite", "substeps": 4}
    with pytest.raises(SceneError) as err:
        scene_from_dict(data)
    assert err.value.field == "solver.substeps"


def test_options_survive_a_round_trip_and_reach_the_method():
    scene = soft_scene("single_box", substeps=8, block_solve=False)
    again = scene_from_dict(scene.to_dict())
    assert again.solver == SoftStepOptions(substeps=8, block_solve=False)
    world = World(again)
    assert isinstance(world.method, SoftStepMethod)
    assert world.method.substeps == 8 and world.method.h == pytest.approx(again.dt / 8)


def test_options_are_typed_and_a_null_spring_rate_means_the_methods_own():
    scene = soft_scene("single_box", contact_hertz=None, joint_hertz=30, substeps=4)
    assert scene.solver.joint_hertz == 30.0 and isinstance(scene.solver.joint_hertz, float)
    assert scene.solver.contact_hertz is None
    # Defaults given explicitly are not written back: the block says only what differs.
    assert scene.to_dict()["solver"] == {"method": "soft-step", "joint_hertz": 30.0}
    with pytest.raises(SceneError) as err:
        soft_scene("single_box", substeps=None)
    assert err.value.field == "solver.substeps"


def test_a_solver_block_given_as_a_mapping_is_validated_into_typed_options():
    scene = dataclasses.replace(soft_scene("single_box"), solver={"method": "soft-step", "substeps": 6})
    assert scene.solver == SoftStepOptions(substeps=6)
    with pytest.raises(SceneError) as err:
        dataclasses.replace(scene, solver={"method": "soft-step", "substeps": 0})
    assert err.value.field == "solver.substeps"


class DelegatingSolver:
    """Not the analytic solver's type, so the method takes the Python substep loop."""

    name = "delegating"

    def __init__(self):
        self.calls = 0

    def solve(self, world):
        self.calls += 1
        soft_step.solve_contacts(world)
        return {"solves": 1}


@pytest.mark.parametrize("name", ["bomb_stack_25", "dominos", "heavy_on_light_1000"])
def test_the_solver_seam_reproduces_the_fused_kernel_bit_for_bit(name):
    fused = World(soft_scene(name))
    solver = DelegatingSolver()
    seam = World(soft_scene(name), solver=solver)
    total = 0
    for _ in range(90):
        fused.step()
        stats = seam.step()
        assert np.array_equal(fused.pos, seam.pos) and np.array_equal(fused.angvel, seam.angvel)
        assert fused.method.substeps == seam.method.substeps >= SoftStepOptions().substeps
        total += seam.method.substeps
        assert stats == {"solves": seam.method.substeps}  # summed over the substeps
    assert solver.calls == total


class SkipFirstArbiter:
    """Solves every arbiter but the first, which keeps the impulses it had before the call."""

    name = "skip"

    def solve(self, world):
        mask = np.ones(world.arbiters.body1.shape[0], dtype=np.bool_)
        if mask.size:
            mask[0] = False
            self.before = world.arbiters.pn[0].copy()
        soft_step.solve_contacts(world, mask)
        if mask.size:
            assert np.array_equal(world.arbiters.pn[0], self.before)
        return None


def test_arbiters_outside_the_mask_keep_their_impulses():
    world = World(soft_scene("pyramid_4"), solver=SkipFirstArbiter())
    world.step(30)
    assert world.is_finite()


def test_momentum_is_conserved_without_gravity():
    data = scene_dict("bomb_box_-25")
    data["gravity"] = [0.0, 0.0]
    data["bodies"] = data["bodies"][1:]  # no static ground: nothing outside to push against
    data["bodies"][0]["velocity"] = [0.5, 0.0]
    data["solver"] = {"method": "soft-step"}
    world = World(scene_from_dict(data))
    mass = 1.0 / world.inv_mass
    before = (mass[:, None] * world.vel).sum(axis=0)
    touched = 0
    for _ in range(240):
        world.step()
        touched += world.contact_count
    assert touched > 0
    np.testing.assert_allclose((mass[:, None] * world.vel).sum(axis=0), before, atol=1e-9)


def test_a_box_comes_to_rest_on_the_ground_within_the_slop():
    world = World(soft_scene("single_box"))
    world.step(240)
    assert world.pos[1, 1] == pytest.approx(0.5, abs=2 * SoftStepOptions().linear_slop)
    assert abs(world.vel[1]).max() < 1e-6


def test_speculative_margins_cover_a_fast_body_s_reach():
    world = World(load_scene("bullet_200"))  # box2d-lite: no margins at all
    assert not world.method.contact_margins(world).any()
    soft = World(soft_scene("bullet_200"))
    margin = soft.method.contact_margins(soft)
    assert margin[2] >= 200.0 * soft.dt  # the bullet reaches 3.3 m within one step
    assert margin[0] == pytest.approx(0.5 * SoftStepOptions().speculative_distance)
    soft.collide()  # 4.4 m away: already a speculative contact, positive separation
    assert soft.arbiters.count.sum() >= 2 and soft.arbiters.separation.max() > 0.0


def test_without_speed_margins_and_the_sweep_the_bullet_tunnels():
    """The speed-widened margin and the sweep each stop it (the criterion can fail)."""
    from bench.hard_cases import HardCase, evaluate_case

    case = HardCase("bullet_200", "bullet")
    checks, _ = evaluate_case(case, "soft-step", {"speed_margin": False, "sweep": False}, seconds=1.0)
    assert not checks["no_tunnel"]
    for options in ({"speed_margin": False}, {"sweep": False}):
        checks, _ = evaluate_case(case, "soft-step", options, seconds=1.0)
        assert checks["no_tunnel"], options


def test_the_analytic_solver_is_the_method_default():
    world = World(soft_scene("single_box"))
    assert type(world.solver) is SoftStepSolver and world.solver.name == "analytic"


def test_soft_step_sleeps_and_a_bomb_wakes_the_island():
    data = scene_dict("tall_stack_3")
    data["solver"] = {"method": "soft-step", "sleep": True}
    world = World(scene_from_dict(data))
    for _ in range(600):
        world.step()
        if not world.sleep.any_awake:
            break
    assert world.sleep.sleeping_bodies == 3
    resting = world.pos.copy()
    world.step(30)  # asleep: nothing moves, nothing is solved
    assert np.array_equal(world.pos, resting)
    world.set_body(3, velocity=[3.0, 0.0])  # a push wakes the island
    world.step()
    assert world.sleep.any_awake and not np.array_equal(world.pos, resting)


def test_adaptive_options_are_checked_and_name_the_field():
    with pytest.raises(SceneError) as err:
        soft_scene("single_box", adaptive=True, adaptive_tolerance_factor=-1.0)
    assert err.value.field == "solver.adaptive_tolerance_factor"
    with pytest.raises(SceneError) as err:
        soft_scene("single_box", adaptive_min_iterations=2)  # a threshold without its switch
    assert err.value.field == "solver.adaptive_min_iterations"


def test_adaptive_iterations_with_a_zero_tolerance_are_the_plain_method_bit_for_bit():
    plain = World(soft_scene("pyramid_5"))
    zero = World(soft_scene("pyramid_5", adaptive=True, adaptive_tolerance_factor=0.0))
    for _ in range(120):
        assert "frozen" not in plain.step()  # the plain method reports no freezing
        assert zero.step()["frozen"] == 0
    for a, b in ((plain.pos, zero.pos), (plain.angle, zero.angle), (plain.vel, zero.vel)):
        assert np.array_equal(a, b)


def test_adaptive_iterations_freeze_the_converged_contacts_of_a_resting_stack():
    # Every substep's biased and relax solves freeze what has converged: a settled 20-box
    # column runs about 0.7 of the contact passes and stays where the plain method keeps it.
    plain = World(soft_scene("tall_stack_20"))
    adaptive = World(soft_scene("tall_stack_20", adaptive=True))
    every = World(soft_scene("tall_stack_20", adaptive=True, adaptive_tolerance_factor=0.0))
    passes = all_passes = frozen = 0
    for _ in range(300):
        plain.step()
        stats = adaptive.step()
        passes += stats["arbiter_passes"]
        frozen += stats["frozen"]
        all_passes += every.step()["arbiter_passes"]
    assert frozen > 0 and passes < 0.8 * all_passes
    assert np.abs(adaptive.pos - plain.pos).max() < 1e-6


def test_block_and_sequential_solves_hold_a_resting_box_alike():
    """A centred box at rest: both carry its weight, split evenly over the two points."""
    for block in (True, False):
        world = World(soft_scene("single_box", block_solve=block))
        world.step(240)
        pn = world.arbiters.pn[0]
        weight_per_substep = 200.0 * 10.0 * world.method.h
        assert pn.sum() == pytest.approx(weight_per_substep, rel=1e-3)
        assert pn[0] == pytest.approx(pn[1], rel=1e-3)
