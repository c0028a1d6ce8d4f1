"""The lane pass under any mask is Box2D-Lite's plain loop, bit for bit: every masked arbiter in
index order, each contact point in turn, then every masked joint, pass after pass."""
import dataclasses

import numpy as np
import pytest

from engine import World, load_scene
from engine.joints import apply_joint_impulse
from engine.solvers.box2d_lite import iterate, point_impulses


def plain_passes(arb, jt, bodies, iterations, accumulate, solve_mask, joint_mask):
    """The C++ order written out in Python floats (IEEE doubles, the same operations in the same
    order as the kernel's scalar arithmetic)."""
    vel, angvel = bodies.vel, bodies.angvel
    for _ in range(iterations):
        for a in range(arb.body1.shape[0]):
            if not solve_mask[a]:
                continue
            b1, b2 = int(arb.body1[a]), int(arb.body2[a])
            v = (vel[b1, 0], vel[b1, 1], angvel[b1], vel[b2, 0], vel[b2, 1], angvel[b2])
            for c in range(arb.count[a]):
                out = point_impulses.py_func(
                    *v, bodies.inv_mass[b1], bodies.inv_inertia[b1], bodies.inv_mass[b2], bodies.inv_inertia[b2],
                    arb.normal[a, 0], arb.normal[a, 1], arb.r1[a, c, 0], arb.r1[a, c, 1], arb.r2[a, c, 0],
                    arb.r2[a, c, 1], arb.mass_n[a, c], arb.mass_t[a, c], arb.bias[a, c], arb.pn[a, c], arb.pt[a, c],
                    arb.friction[a], accumulate)
                v = out[:6]
                arb.pn[a, c], arb.pt[a, c] = out[6], out[7]
            vel[b1, 0], vel[b1, 1], angvel[b1], vel[b2, 0], vel[b2, 1], angvel[b2] = v
        for j in range(jt.body1.shape[0]):
            if joint_mask[j]:
                apply_joint_impulse(jt, j, bodies)


def prestepped(scene, steps):
    """A world after `steps` steps, collided and pre-stepped for the next solve."""
    world = World(scene)
    world.step(steps)
    world.separate_calls = True
    world.collide()
    world.prestep()
    return world


def snapshot(world):
    arb, jt = world.arbiters, world.joints
    return [a.copy() for a in (world.vel, world.angvel, arb.pn, arb.pt, jt.p)]


def restore(world, saved):
    arb, jt = world.arbiters, world.joints
    for target, value in zip((world.vel, world.angvel, arb.pn, arb.pt, jt.p), saved):
        target[...] = value


@pytest.mark.parametrize("name, steps", [("bomb_pyramid", 90), ("pyramid_11", 200), ("bridge", 60),
                                         ("multi_pendulum", 40)])
@pytest.mark.parametrize("accumulate", [True, False])
def test_lane_passes_equal_the_plain_loop_under_random_masks(name, steps, accumulate):
    scene = dataclasses.replace(load_scene(name), accumulate_impulses=accumulate)
    world = prestepped(scene, steps)
    arb, jt, bodies = world.arbiters, world.joints, world.bodies
    n_arb, n_joint = arb.body1.shape[0], jt.body1.shape[0]
    assert n_arb + n_joint > 0
    rng = np.random.default_rng(11)
    masks = [(np.ones(n_arb, bool), np.ones(n_joint, bool)), (np.zeros(n_arb, bool), np.ones(n_joint, bool))]
    masks += [(rng.random(n_arb) < share, rng.random(n_joint) < share) for share in (0.2, 0.5, 0.9)]
    saved = snapshot(world)
    for solve_mask, joint_mask in masks:
        restore(world, saved)
        iterate(arb, jt, bodies, 10, accumulate, solve_mask, joint_mask)
        lanes = snapshot(world)
        restore(world, saved)
        plain_passes(arb, jt, bodies, 10, accumulate, solve_mask, joint_mask)
        plain = snapshot(world)
        for got, want in zip(lanes, plain):
            assert np.array_equal(got, want)
        # The passes did something, so equal results are not two untouched copies.
        assert not np.array_equal(plain[0], saved[0]) or not (solve_mask.any() or joint_mask.any())
