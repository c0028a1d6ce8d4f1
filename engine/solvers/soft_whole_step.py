"""The whole `soft-step` step in one numba call with the method's own solve: broad phase (the pair
cache) -> collide -> the substeps chosen -> the Stage -> the substep loop -> the sweep, the same
kernels in the same order as World.collide and SoftStepMethod.advance, so the same results,
without their dispatch (docs/DESIGN.md, one kernel call per step)."""
import numba
import numpy as np

from engine.arbiters import update_arbiters
from engine.body_block import body_arrays
from engine.broadphase import cached_pairs, rotations
from engine.joints import joints_from_flat
from engine.solvers.soft_stages import build_stage, run_substeps, speculative_margins
from engine.solvers.soft_substeps import (BLOCK_SOLVE, SPECULATIVE_DISTANCE, SPEED_MARGIN, SWEEP, USE_BIAS,
                                          choose_substeps, substep_settings)
from engine.solvers.soft_sweep import sweep_fast_bodies


@numba.njit(cache=True, nogil=True)
def whole_step(block, old_store, fat, pair_cache, joint_store, dt, gx, gy, warm_starting, constants, need,
               substeps):
    """One step from the last step's arbiter store; `constants` are the scene's options
    (soft_substeps.soft_constants), `need` and `substeps` what the method carries from the last
    step. Returns (this step's arbiter store, need, substeps, arbiter passes, arbiters frozen)."""
    jt = joints_from_flat(joint_store)
    bodies, half, friction = body_arrays(block)
    g = np.hypot(gx, gy)
    # Half the speculative distance per body, plus (speed_margin) its reach in one step.
    reach_dt = dt if constants[SPEED_MARGIN] != 0.0 else 0.0
    margin = speculative_margins(bodies.vel, bodies.angvel, half, bodies.inv_mass, 0.5 * constants[SPECULATIVE_DISTANCE],
                                 reach_dt, g * dt)
    cos, sin = rotations(bodies.angle)
    pairs = cached_pairs(bodies.pos, cos, sin, half, bodies.inv_mass, margin, fat, pair_cache, bodies.vel, dt, gx, gy)
    store, arb = update_arbiters(pairs, bodies.pos, cos, sin, half, friction, margin, old_store, warm_starting)
    if not warm_starting:
        jt.p[:] = 0.0
    need, substeps = choose_substeps(arb, jt, half, bodies.angle, bodies.inv_mass, bodies.inv_inertia, g, constants,
                                     need, substeps, dt)
    awake = np.ones(arb.body1.shape[0], np.bool_)
    stage, passes, relax_passes = build_stage(arb, bodies.pos, bodies.angle, bodies.inv_mass, bodies.inv_inertia,
                                              awake, constants, substep_settings(constants, substeps, dt), g)
    total_passes, total_frozen = run_substeps(arb, jt, stage, bodies.pos, bodies.angle, bodies.vel, bodies.angvel,
                                              bodies.inv_mass, bodies.inv_inertia, gx, gy, substeps,
                                              constants[USE_BIAS] != 0.0, passes, relax_passes,
                                              constants[BLOCK_SOLVE] != 0.0, np.ones(bodies.pos.shape[0], np.bool_),
                                              awake, np.ones(jt.body1.shape[0], np.bool_))
    if constants[SWEEP] != 0.0:
        sweep_fast_bodies(stage.pos0, stage.angle0, bodies.pos, bodies.angle, half, bodies.inv_mass, arb.body1,
                          arb.body2, arb.count)
    return store, need, substeps, total_passes, total_frozen
