"""The whole `box2d-lite` step in one numba call (the method's own solves), and the collide phase
in one call for every other solver: the same kernels in the same order as the separate calls, so
the same results, without their dispatch (docs/DESIGN.md, one kernel call per step).

`collide_phase` (broad phase -> collide -> forces -> pre-step) returns the arbiters' store and its
views; Box2DLiteMethod.whole_step runs it before another solver's solve, and a WholeStepSolver's
kernel calls it inside, from Box2DLiteMethod.step_inputs' tuples (`unpack` names them).
"""
import inspect
from collections import namedtuple

import numba
import numpy as np

from engine.arbiters import prestep_contacts, update_arbiters
from engine.body_block import body_arrays
from engine.broadphase import cached_pairs, rotations
from engine.integrate import integrate_forces, integrate_velocities
from engine.joints import joints_from_flat, prestep_joints
from engine.solvers.passes import masked_passes

# What the collide phase reads, as three plain tuples (a namedtuple argument costs numba's
# dispatch about 2 us more per call): the world's body block (engine/body_block.py) and the last
# step's arbiter store, the joint store (World.flat_joints), and the step's constants.
# Box2DLiteMethod.step_inputs builds (arrays, joints, constants) in these orders; `unpack` names
# them inside a kernel. box2d-lite's contacts have no margin: zeros, made inside.
StepArrays = namedtuple("StepArrays", ["body_block", "old_store", "fat", "pair_cache"])
StepConstants = namedtuple("StepConstants", ["dt", "gx", "gy", "bias_factor", "allowed_penetration",
                                             "warm_starting", "accumulate_impulses", "position_correction"])
# All of them by name, with the bodies as one Bodies and the joints as one Joints, as the kernels read them:
# collide_phase's arguments, in its order (`collide_phase(*step)`).
Step = namedtuple("Step", ["bodies", "half", "friction", "margin", "old_store", "fat", "pair_cache", "joints",
                           *StepConstants._fields])


@numba.njit(cache=True)
def unpack(t):
    """Step from Box2DLiteMethod.step_inputs' (arrays, joints, constants), inside a kernel."""
    arrays, joints, constants = t
    block, old_store, fat, pair_cache = arrays
    bodies, half, friction = body_arrays(block)
    return Step(bodies, half, friction, np.zeros(half.shape[0]), old_store, fat, pair_cache,
                joints_from_flat(joints), *constants)


@numba.njit(cache=True)
def collide_phase(bodies, half, friction, margin, old_store, fat, pair_cache, joints, dt, gx, gy, bias_factor,
                  allowed_penetration, warm_starting, accumulate_impulses, position_correction):
    """Broad phase -> collide -> forces -> pre-step of contacts and joints, as World.collide and
    World.prestep do without sleeping; returns this step's arbiter store and its views.
    The candidate pairs come from the pair cache (fat, pair_cache: broadphase.cached_pairs), which
    it updates."""
    # Each rotation's cosine and sine once, for the bounds and the narrow phase.
    cos, sin = rotations(bodies.angle)
    pairs = cached_pairs(bodies.pos, cos, sin, half, bodies.inv_mass, margin, fat, pair_cache, bodies.vel, dt, gx,
                         gy)
    store, arb = update_arbiters(pairs, bodies.pos, cos, sin, half, friction, margin, old_store, warm_starting)
    prestep_phase(arb, joints, bodies, dt, gx, gy, bias_factor, allowed_penetration, accumulate_impulses,
                  position_correction, warm_starting)
    return store, arb


@numba.njit(cache=True)
def prestep_phase(arb, joints, bodies, dt, gx, gy, bias_factor, allowed_penetration, accumulate_impulses,
                  position_correction, warm_starting, body_awake=None, arbiter_awake=None, joint_awake=None):
    """Forces -> pre-step of contacts and joints, in one call (World.prestep's too); the masks
    leave sleeping bodies, arbiters and joints as they are (None: all awake)."""
    inv_dt = 1.0 / dt
    integrate_forces(bodies, dt, gx, gy, body_awake)
    prestep_contacts(arb, bodies, inv_dt, bias_factor, allowed_penetration, accumulate_impulses, arbiter_awake)
    prestep_joints(joints, bodies, inv_dt, position_correction, warm_starting, joint_awake)


assert tuple(inspect.signature(collide_phase.py_func).parameters) == Step._fields


@numba.njit(cache=True, nogil=True)
def collide(t):
    """collide_phase called from Python, with Box2DLiteMethod.step_inputs: the arbiter store."""
    store, _ = collide_phase(*unpack(t))
    return store


@numba.njit(cache=True, nogil=True)
def whole_step(block, old_store, fat, pair_cache, joint_store, constants, iterations, plan):
    """One step from the last step's arbiter store (engine/arbiters.py); returns this step's, then
    masked_passes' counts (arbiter passes, arbiters frozen, passes, arbiters uncertified).

    `constants` are StepConstants' values; `plan` is masked_passes' (passes.PLAIN, or a solver's
    pass_plan). (The arrays as arguments, not step_inputs' tuples: unpacking a tuple of arrays
    inside costs a reference count per array.)
    """
    dt, gx, gy, bias_factor, allowed_penetration, warm_starting, accumulate_impulses, position_correction = constants
    jt = joints_from_flat(joint_store)
    bodies, half, friction = body_arrays(block)
    store, arb = collide_phase(bodies, half, friction, np.zeros(half.shape[0]), old_store, fat, pair_cache, jt, dt,
                               gx, gy, bias_factor, allowed_penetration, warm_starting, accumulate_impulses,
                               position_correction)
    counts = (0, 0, 0, 0)
    # No passes, no schedule or packing for them (the same results: nothing would be solved).
    if iterations > 0 or plan[0] != 0:
        counts = masked_passes(arb, jt, bodies, iterations, accumulate_impulses, np.ones(arb.body1.shape[0], np.bool_),
                               np.ones(jt.body1.shape[0], np.bool_), plan)
    integrate_velocities(bodies, dt)
    return store, counts[0], counts[1], counts[2], counts[3]
