"""The whole `box2d-lite` step in one numba call, for the method's own analytic solves.

A step made of separate kernel calls pays numba's dispatch for each: typing and unboxing the
arbiter and joint namedtuples on the way in and boxing a fresh arbiter store on the way out
cost more than the broad phase, collide and pre-step arithmetic of a small scene. Here the
step's phases (broad phase -> collide -> forces -> pre-step -> plain or adaptive passes ->
integrate velocities) are the same kernels called in the same order from inside one kernel, so
the results are bit for bit those of the step made of separate calls; only the dispatch goes.

World.step takes this path when the scene does not sleep and the solver is exactly the plain
`Box2DLiteSolver` or the `AdaptiveSolver`; any other solver (a learned one, a wrapper that
times or records the solve) gets the separate calls and its seam.
"""
import numba
import numpy as np

from engine.arbiters import from_flat, prestep_contacts, update_arbiters_flat
from engine.broadphase import overlapping_pairs
from engine.integrate import integrate_forces, integrate_velocities
from engine.joints import prestep_joints
from engine.solvers.adaptive import iterate_adaptive
from engine.solvers.box2d_lite import iterate


@numba.njit(cache=True)
def whole_step(pos, angle, vel, angvel, half, inv_mass, inv_inertia, friction, margin, old_fl, old_it, jt,
               dt, gx, gy, bias_factor, allowed_penetration, warm_starting, accumulate_impulses,
               position_correction, iterations, adaptive, min_iterations, tolerance_factor,
               gravity_dt, check_every, rejoin, relative_tolerance):
    """One step from the last step's arbiters in flat storage (engine/arbiters.py); returns
    this step's the same way, then the arbiter passes and the arbiters frozen at the end.

    `adaptive` (with accumulated impulses) runs iterate_adaptive, else the plain passes.
    """
    old = from_flat(old_fl, old_it)
    pairs = overlapping_pairs(pos, angle, half, inv_mass, margin)
    fl, it = update_arbiters_flat(pairs, pos, angle, half, friction, margin, old, warm_starting)
    arb = from_flat(fl, it)
    inv_dt = 1.0 / dt
    integrate_forces(vel, inv_mass, dt, gx, gy)
    prestep_contacts(arb, pos, vel, angvel, inv_mass, inv_inertia, inv_dt, bias_factor,
                     allowed_penetration, accumulate_impulses)
    prestep_joints(jt, pos, angle, vel, angvel, inv_mass, inv_inertia, inv_dt, position_correction,
                   warm_starting)
    n_arb = arb.body1.shape[0]
    solve_mask = np.ones(n_arb, np.bool_)
    joint_mask = np.ones(jt.body1.shape[0], np.bool_)
    frozen = 0
    if adaptive and accumulate_impulses:
        passes, frozen, _ = iterate_adaptive(arb, jt, vel, angvel, inv_mass, inv_inertia,
                                             min(min_iterations, iterations), iterations,
                                             tolerance_factor, gravity_dt, solve_mask, joint_mask,
                                             check_every, rejoin, relative_tolerance)
    else:
        iterate(arb, jt, vel, angvel, inv_mass, inv_inertia, iterations, accumulate_impulses,
                solve_mask, joint_mask)
        passes = n_arb * iterations
    integrate_velocities(pos, angle, vel, angvel, dt)
    return fl, it, passes, frozen
