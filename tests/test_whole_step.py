"""The one-call step (engine/solvers/whole_step.py) is the step made of separate calls, bit for bit."""
import dataclasses

import numpy as np
import pytest

from engine import World, load_scene
from engine.solvers.adaptive import AdaptiveSolver
from engine.solvers.box2d_lite import Box2DLiteSolver


class PassThrough:
    """Any solver other than the method's own takes the separate calls and the solve seam."""

    name = "analytic"

    def __init__(self, inner):
        self.inner = inner
        self.calls = 0

    def solve(self, world):
        self.calls += 1
        return self.inner.solve(world)


def variants(name):
    scene = load_scene(name)
    return [scene, dataclasses.replace(scene, accumulate_impulses=False),
            dataclasses.replace(scene, warm_starting=False, position_correction=False)]


@pytest.mark.parametrize("name", ["bridge", "bomb_pyramid", "dominos"])
@pytest.mark.parametrize("make", [Box2DLiteSolver, lambda: Box2DLiteSolver(7), AdaptiveSolver,
                                  lambda: AdaptiveSolver(rejoin=False, check_every=2)],
                         ids=["plain", "plain 7", "adaptive", "adaptive no rejoin"])
def test_one_call_step_equals_the_separate_calls(name, make):
    for scene in variants(name):
        whole, separate = World(scene, solver=make()), World(scene, solver=PassThrough(make()))
        separate.separate_calls = True
        for _ in range(120):
            a, b = whole.step(), separate.step()
            assert a == b
            for x, y in ((whole.pos, separate.pos), (whole.angle, separate.angle),
                         (whole.vel, separate.vel), (whole.angvel, separate.angvel)):
                assert np.array_equal(x, y)
            for x, y in zip(whole.arbiters, separate.arbiters):
                assert np.array_equal(x, y)
            assert np.array_equal(whole.arbiter_awake, separate.arbiter_awake)
        assert separate.solver.calls == 120


@pytest.mark.parametrize("name", ["bridge", "bomb_pyramid"])
def test_the_one_call_collide_phase_equals_the_separate_calls(name):
    # A solver other than the method's own: collide and pre-step in one call, then its seam.
    for scene in variants(name):
        one, separate = (World(scene, solver=PassThrough(AdaptiveSolver())) for _ in range(2))
        separate.separate_calls = True
        for _ in range(120):
            assert one.step() == separate.step()
            for x, y in ((one.pos, separate.pos), (one.angle, separate.angle),
                         (one.vel, separate.vel), (one.angvel, separate.angvel)):
                assert np.array_equal(x, y)
            for x, y in zip(one.arbiters, separate.arbiters):
                assert np.array_equal(x, y)
        assert one.solver.calls == separate.solver.calls == 120


def test_a_wrapped_or_learned_solver_still_gets_its_seam():
    world = World(load_scene("pyramid_6"), solver=PassThrough(Box2DLiteSolver()))
    world.step(5)
    assert world.solver.calls == 5


def test_flat_arbiters_read_and_write_like_the_namedtuple():
    world = World(load_scene("pyramid_6"))
    world.step(30)
    count = world.contact_count
    assert count == int(world.arbiters.count.sum()) and world.arbiter_count == world.arbiters.body1.shape[0]
    # The views write through to the flat store the next one-call step starts from.
    separate = World(load_scene("pyramid_6"), solver=PassThrough(Box2DLiteSolver()))
    separate.step(30)
    for w in (world, separate):
        w.arbiters.pn[:] *= 0.5
        w.step(5)
    assert np.array_equal(world.pos, separate.pos)
    # A store set from outside is taken as it is.
    world.arbiters = type(world.arbiters)(*(a.copy() for a in separate.arbiters))
    world.step(5)
    separate.step(5)
    assert np.array_equal(world.pos, separate.pos)


def test_flat_views_on_both_sides_agree():
    from engine.arbiters import LAYOUT, from_flat, warm_starts_from_flat

    world = World(load_scene("bomb_pyramid"), solver=PassThrough(Box2DLiteSolver()))
    world.step(80)
    flat = LAYOUT.to_flat(world.arbiters)
    for store in (LAYOUT.views(flat), from_flat(flat)):
        for x, y in zip(store, world.arbiters):
            assert x.dtype == y.dtype and x.shape == y.shape and np.array_equal(x, y)
    # The warm-start merge's slimmer views read the same blocks.
    warm = warm_starts_from_flat(flat)
    for name in warm._fields:
        x, y = getattr(warm, name), getattr(world.arbiters, name)
        assert x.dtype == y.dtype and x.shape == y.shape and np.array_equal(x, y)


def test_flat_joint_views_on_both_sides_agree():
    from engine.joints import JOINT_LAYOUT, joints_from_flat

    world = World(load_scene("bridge"))
    world.step(30)
    flat = world.flat_joints()
    for store in (JOINT_LAYOUT.views(flat), joints_from_flat(flat)):
        for x, y in zip(store, world.joints):
            assert x.dtype == y.dtype and x.shape == y.shape and np.array_equal(x, y)


def test_the_body_block_views_on_both_sides_agree():
    from engine.body_block import body_arrays

    world = World(load_scene("bridge"))
    world.step(30)
    bodies, half, friction = body_arrays(world.body_block)
    for name in bodies._fields:
        x, y = getattr(bodies, name), getattr(world, name)
        assert x.dtype == y.dtype and x.shape == y.shape and np.array_equal(x, y)
        assert x.flags.c_contiguous and np.shares_memory(y, world.body_block)
    assert np.array_equal(half, world.half) and np.array_equal(friction, world.friction)
    # A write through the world's arrays, or an assignment to one, is what the next one-call
    # step reads; an assignment of the wrong shape is refused.
    world.vel[3] += 1.0
    assert np.array_equal(body_arrays(world.body_block)[0].vel, world.vel)
    world.angvel = np.full(world.n_bodies, 0.5)
    assert np.shares_memory(world.angvel, world.body_block) and np.all(body_arrays(world.body_block)[0].angvel == 0.5)
    with pytest.raises(ValueError):
        world.pos = np.zeros((world.n_bodies + 1, 2))


def test_the_step_inputs_are_in_their_named_orders():
    from engine.joints import JOINT_LAYOUT
    from engine.solvers.whole_step import StepArrays, StepConstants

    world = World(load_scene("pendulum"))
    world.step(3)
    arrays, joints, constants = world.method.step_inputs(world)
    arrays, joints, constants = StepArrays(*arrays), JOINT_LAYOUT.views(joints), StepConstants(*constants)
    assert arrays.body_block is world.body_block and constants.dt == world.dt
    assert arrays.old_store is world.flat_arbiters() and arrays.fat is world.method._fat
    assert np.shares_memory(joints.body1, world.joints.body1) and np.shares_memory(joints.p, world.joints.p)
    assert constants.position_correction == world.position_correction and constants.gy == world.gravity[1]
