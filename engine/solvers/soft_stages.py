"""soft-step's stages, as numba kernels: the step's Stage after collide, then each substep's forces,
warm start, joints, contact solve (soft_lanes), integration and relax (docs/DESIGN.md, soft-step).

Every substep loop runs begin_stages -> its contact solve -> end_stages: the method's own loop in
one kernel (run_substeps), and the per-substep seam for any other solver (substep_begin, a
solver's solve, substep_end), which hand the impulses over in the arbiter store.
"""
from collections import namedtuple

import numba
import numpy as np

from engine.integrate import Bodies, apply_impulse, integrate_forces, integrate_velocities
from engine.islands import island_roots
from engine.solvers import soft_lanes
from engine.solvers.soft_substeps import (ADAPTIVE, ADAPTIVE_FACTOR, ADAPTIVE_MIN, ADAPTIVE_RELATIVE, BLOCK_SOLVE,
                                          HEAVY_ITERATIONS, HEAVY_MASS_RATIO, HEAVY_RELAX_ITERATIONS, ITERATIONS,
                                          JOINT_MASS_RATIO, RECOVERY_ITERATIONS, RECOVERY_RELAX_ITERATIONS,
                                          RELAX_ITERATIONS, USE_BIAS)

# Per-step stage data, also what a learned solver reads (docs/SOLVER-INTERFACE.md).
Stage = namedtuple(
    "Stage",
    [
        "pos0", "angle0",        # (n, 2), (n,) body poses at the start of the step
        "adjusted",              # (A, 2) separation minus the lever-arm offset along the normal
        "separation",            # (A, 2) current separation (positive: speculative)
        "bias_rate", "mass_scale", "impulse_scale",  # (A,) soft coefficients per arbiter
        "params",                # (3,) h, max_push, linear_slop
        "joint_soft",            # (3,) joint bias_rate, mass_scale, impulse_scale
        "adaptive",              # (5,) adaptive iterations (adaptive_parameters), [0] = 0: off
        "push",                  # (A,) each arbiter's push-out speed limit (island_push_limits)
        # The awake arbiters in lane groups (soft_lanes.pack): members, pairs, constants, and the
        # state the substeps carry (impulses, separations); scratch for each body's turn so far.
        "lane_members", "lane_pairs", "lane_consts", "lane_state", "turns",
    ],
)
H, MAX_PUSH, SLOP = 0, 1, 2


@numba.njit(cache=True)
def speculative_margins(vel, angvel, half, inv_mass, base, dt, gravity_dv):
    """Per body: `base`, plus for dynamic bodies the farthest any of its points can travel in
    dt (centre speed, gravity's gain over the step, spin times the half diagonal)."""
    n = vel.shape[0]
    out = np.full(n, base)
    if dt == 0.0:
        return out
    for i in range(n):
        if inv_mass[i] != 0.0:
            radius = np.hypot(half[i, 0], half[i, 1])
            speed = np.hypot(vel[i, 0], vel[i, 1]) + gravity_dv + abs(angvel[i]) * radius
            out[i] += speed * dt
    return out


@numba.njit(cache=True)
def island_depths(body1, body2, inv_mass):
    """(A,) the depth of each arbiter's island: the most contacts between one of its dynamic
    bodies and a static body (1 for an island that touches nothing static)."""
    n, n_arb = inv_mass.shape[0], body1.shape[0]
    far = n + 1
    depth = np.full(n, far, dtype=np.int64)
    for i in range(n):
        if inv_mass[i] == 0.0:
            depth[i] = 0
    changed = True
    while changed:  # shortest contact paths from the static bodies (at most n sweeps)
        changed = False
        for a in range(n_arb):
            b1, b2 = body1[a], body2[a]
            if depth[b1] + 1 < depth[b2]:
                depth[b2] = depth[b1] + 1
                changed = True
            if depth[b2] + 1 < depth[b1]:
                depth[b1] = depth[b2] + 1
                changed = True
    # Each island's deepest body: an island's dynamic bodies are those its arbiters touch.
    root = island_roots(body1, body2, inv_mass)
    deepest = np.ones(n, dtype=np.int64)
    for a in range(n_arb):
        for b in (body1[a], body2[a]):
            if inv_mass[b] != 0.0 and depth[b] != far:
                deepest[root[a]] = max(deepest[root[a]], depth[b])
    return deepest[root]


@numba.njit(cache=True)
def island_push_limits(body1, body2, inv_mass, max_push, out):
    """Each arbiter's push-out speed limit (into `out`): max_push over the depth of its island.

    A contact's push-out is a relative speed and the push-outs down a stack add up, so dividing
    by the depth keeps the top of a column of overlapping boxes at about max_push.
    """
    depth = island_depths(body1, body2, inv_mass)
    for a in range(body1.shape[0]):
        out[a] = max_push / depth[a]


@numba.njit(cache=True)
def prepare_contacts(arb, stage, pos, inv_mass, inv_inertia, contact_soft, static_soft):
    """Lever arms, effective masses, adjusted separations, softness (stage.push already set).
    Returns the largest mass ratio, and whether any contact's push-out is at its cap: bodies
    created overlapping are being pushed apart (a resting contact's push is far below it)."""
    worst_ratio = 1.0
    capped = False
    for a in range(arb.body1.shape[0]):
        b1 = arb.body1[a]
        b2 = arb.body2[a]
        nx, ny = arb.normal[a, 0], arb.normal[a, 1]
        tx, ty = ny, -nx
        im1, im2 = inv_mass[b1], inv_mass[b2]
        ii1, ii2 = inv_inertia[b1], inv_inertia[b2]
        soft = static_soft if (im1 == 0.0 or im2 == 0.0) else contact_soft
        stage.bias_rate[a] = soft[0]
        stage.mass_scale[a] = soft[1]
        stage.impulse_scale[a] = soft[2]
        if im1 != 0.0 and im2 != 0.0:
            worst_ratio = max(worst_ratio, max(im1, im2) / min(im1, im2))
        for c in range(arb.count[a]):
            r1x = arb.position[a, c, 0] - pos[b1, 0]
            r1y = arb.position[a, c, 1] - pos[b1, 1]
            r2x = arb.position[a, c, 0] - pos[b2, 0]
            r2y = arb.position[a, c, 1] - pos[b2, 1]
            arb.r1[a, c, 0], arb.r1[a, c, 1] = r1x, r1y
            arb.r2[a, c, 0], arb.r2[a, c, 1] = r2x, r2y
            rn1 = r1x * ny - r1y * nx
            rn2 = r2x * ny - r2y * nx
            arb.mass_n[a, c] = 1.0 / (im1 + im2 + ii1 * rn1 * rn1 + ii2 * rn2 * rn2)
            rt1 = r1x * ty - r1y * tx
            rt2 = r2x * ty - r2y * tx
            arb.mass_t[a, c] = 1.0 / (im1 + im2 + ii1 * rt1 * rt1 + ii2 * rt2 * rt2)
            stage.adjusted[a, c] = arb.separation[a, c] - ((r2x - r1x) * nx + (r2y - r1y) * ny)
            stage.separation[a, c] = arb.separation[a, c]
            capped |= soft[0] * (arb.separation[a, c] + stage.params[SLOP]) < -stage.push[a]
    return worst_ratio, capped


@numba.njit(cache=True)
def adaptive_parameters(constants, g, h):
    """Stage.adaptive from the scene's options (constants; g = |gravity|): (on, minimum passes,
    tolerance factor, |g| h, relative tolerance); all zero, off, unless "adaptive" is set."""
    if constants[ADAPTIVE] == 0.0:
        return np.zeros(5)
    return np.array([1.0, constants[ADAPTIVE_MIN], constants[ADAPTIVE_FACTOR], g * h, constants[ADAPTIVE_RELATIVE]])


@numba.njit(cache=True)
def build_stage(arb, pos, angle, inv_mass, inv_inertia, awake, constants, settings, g):
    """This step's Stage after collide, with the awake arbiters in lanes, and its passes per
    substep: (stage, biased passes, relax passes). `settings`: substep_settings' for this step's
    substeps; g = |gravity|.

    Worlds with a high mass ratio across a contact or joint get the heavy passes, and a step in
    which some push-out is at its cap the recovery passes."""
    h, contact_soft, static_soft, joint_soft, params = settings
    n_arb = arb.body1.shape[0]
    stage = Stage(pos.copy(), angle.copy(), np.zeros((n_arb, 2)), np.zeros((n_arb, 2)), np.zeros(n_arb),
                  np.zeros(n_arb), np.zeros(n_arb), params, joint_soft, adaptive_parameters(constants, g, h),
                  np.empty(n_arb), np.empty((0, soft_lanes.LANES), np.int64),
                  np.empty((0, 2 * soft_lanes.LANES), np.int64), np.empty((0, soft_lanes.CONST_ROWS * soft_lanes.LANES)),
                  np.empty((0, soft_lanes.STATE_ROWS * soft_lanes.LANES)), np.empty((pos.shape[0], 4)))
    island_push_limits(arb.body1, arb.body2, inv_mass, params[MAX_PUSH], stage.push)
    worst_ratio, capped = prepare_contacts(arb, stage, pos, inv_mass, inv_inertia, contact_soft, static_soft)
    members, pairs, consts, state = soft_lanes.pack(arb, stage.adjusted, stage.separation, stage.bias_rate,
                                                    stage.mass_scale, stage.impulse_scale, stage.push, inv_mass,
                                                    inv_inertia, pos.shape[0], awake, constants[BLOCK_SOLVE] != 0.0)
    stage = Stage(stage.pos0, stage.angle0, stage.adjusted, stage.separation, stage.bias_rate, stage.mass_scale,
                  stage.impulse_scale, stage.params, stage.joint_soft, stage.adaptive, stage.push, members, pairs,
                  consts, state, stage.turns)
    heavy = max(worst_ratio, constants[JOINT_MASS_RATIO]) >= constants[HEAVY_MASS_RATIO]
    passes = int(constants[ITERATIONS]) + (int(constants[HEAVY_ITERATIONS]) if heavy else 0)
    relax_passes = int(constants[RELAX_ITERATIONS]) + (int(constants[HEAVY_RELAX_ITERATIONS]) if heavy else 0)
    if constants[USE_BIAS] != 0.0 and capped:
        passes += int(constants[RECOVERY_ITERATIONS])
        relax_passes += int(constants[RECOVERY_RELAX_ITERATIONS])
    return stage, passes, relax_passes


@numba.njit(cache=True)
def lane_solve(stage, bodies, use_bias, passes, eligible):
    """`passes` soft passes over the step's lanes (stage.lane_*) in `eligible` ((G, LANES); None:
    all), or with the scene's adaptive iterations (stage.adaptive): after the minimum, an
    arbiter whose last pass changed its impulses by less than its tolerance
    (engine/solvers/adaptive.py's, with a substep of gravity) sits the next passes out, unless an
    arbiter that had not converged moved one of its bodies in that pass. Returns (arbiter
    passes, arbiters frozen at the end)."""
    members, pairs, consts, state = stage.lane_members, stage.lane_pairs, stage.lane_consts, stage.lane_state
    h, slop = stage.params[H], stage.params[SLOP]
    settings = stage.adaptive
    min_passes = int(settings[1])
    adaptive = settings[0] != 0.0 and passes > min_passes
    if eligible is None and not adaptive:
        soft_lanes.plain_passes(members, pairs, consts, state, bodies.vel, bodies.angvel, use_bias, h, slop, passes)
        return passes * soft_lanes.lane_count(members), 0
    if eligible is None:
        eligible = members >= 0
    factor, g_h, relative = settings[2], settings[3], settings[4]
    return soft_lanes.masked_passes(members, pairs, consts, state, bodies.vel, bodies.angvel, use_bias, h, slop,
                                    passes, eligible, min_passes if adaptive else passes, factor * relative,
                                    soft_lanes.gravity_tolerances(members, consts, factor, g_h),
                                    bodies.inv_mass != 0.0)


@numba.njit(cache=True)
def solve_contacts_kernel(arb, stage, bodies, use_bias, passes, block_solve, solve_mask):
    """lane_solve over the arbiters in solve_mask (awake ones: the step's lanes hold only those),
    from and back to their impulses in `arb` (a learned solver sets them between the stages).
    Returns (arbiter passes, arbiters frozen at the end). block_solve was the packing's (the
    stage's lanes say where the block solve is taken)."""
    members, state = stage.lane_members, stage.lane_state
    soft_lanes.load_impulses(members, arb.count, arb.pn, arb.pt, state)
    counts = lane_solve(stage, bodies, use_bias, passes, soft_lanes.lanes_in(members, solve_mask))
    soft_lanes.store_impulses(members, state, arb.count, arb.pn, arb.pt)
    return counts


@numba.njit(cache=True)
def prepare_joints(jt, angle):
    """World-frame lever arms from the bodies' current rotations."""
    for j in range(jt.body1.shape[0]):
        b1, b2 = jt.body1[j], jt.body2[j]
        c1, s1 = np.cos(angle[b1]), np.sin(angle[b1])
        c2, s2 = np.cos(angle[b2]), np.sin(angle[b2])
        jt.r1[j, 0] = c1 * jt.local1[j, 0] - s1 * jt.local1[j, 1]
        jt.r1[j, 1] = s1 * jt.local1[j, 0] + c1 * jt.local1[j, 1]
        jt.r2[j, 0] = c2 * jt.local2[j, 0] - s2 * jt.local2[j, 1]
        jt.r2[j, 1] = s2 * jt.local2[j, 0] + c2 * jt.local2[j, 1]


# IEEE division, as box2d-lite's joints: a determinant rounded to zero (a lever arm of hundreds
# of kilometres) leaves the world non-finite instead of raising from the kernel.
@numba.njit(cache=True, error_model="numpy")
def solve_joints_kernel(jt, bodies, joint_soft, use_bias, passes, joint_awake):
    """Soft point joints: lever arms and drift from the current poses, then `passes` passes."""
    pos, angle, vel, angvel, inv_mass, inv_inertia = bodies
    prepare_joints(jt, angle)
    for _ in range(passes):
        for j in range(jt.body1.shape[0]):
            if not joint_awake[j]:
                continue
            b1, b2 = jt.body1[j], jt.body2[j]
            r1x, r1y = jt.r1[j, 0], jt.r1[j, 1]
            r2x, r2y = jt.r2[j, 0], jt.r2[j, 1]
            im = inv_mass[b1] + inv_mass[b2]
            ii1, ii2 = inv_inertia[b1], inv_inertia[b2]
            k11 = im + ii1 * r1y * r1y + ii2 * r2y * r2y
            k12 = -ii1 * r1x * r1y - ii2 * r2x * r2y
            k22 = im + ii1 * r1x * r1x + ii2 * r2x * r2x
            inv_det = 1.0 / (k11 * k22 - k12 * k12)
            dvx = (vel[b2, 0] - angvel[b2] * r2y) - (vel[b1, 0] - angvel[b1] * r1y)
            dvy = (vel[b2, 1] + angvel[b2] * r2x) - (vel[b1, 1] + angvel[b1] * r1x)
            ms, imp_s = 1.0, 0.0
            if use_bias:
                rate = joint_soft[0]
                dvx += rate * ((pos[b2, 0] + r2x) - (pos[b1, 0] + r1x))
                dvy += rate * ((pos[b2, 1] + r2y) - (pos[b1, 1] + r1y))
                ms, imp_s = joint_soft[1], joint_soft[2]
            ix = -ms * inv_det * (k22 * dvx - k12 * dvy) - imp_s * jt.p[j, 0]
            iy = -ms * inv_det * (-k12 * dvx + k11 * dvy) - imp_s * jt.p[j, 1]
            jt.p[j, 0] += ix
            jt.p[j, 1] += iy
            apply_impulse(bodies, b1, b2, ix, iy, r1x, r1y, r2x, r2y)


@numba.njit(cache=True)
def warm_start_joints(jt, bodies, joint_awake):
    """Apply every awake joint's accumulated impulse at the start of a substep."""
    for j in range(jt.body1.shape[0]):
        if joint_awake[j]:
            apply_impulse(bodies, jt.body1[j], jt.body2[j], jt.p[j, 0], jt.p[j, 1], jt.r1[j, 0], jt.r1[j, 1],
                          jt.r2[j, 0], jt.r2[j, 1])


@numba.njit(cache=True)
def begin_stages(jt, stage, bodies, gx, gy, use_bias, passes, body_awake, joint_awake):
    """A substep's stages before its contact solve: forces, joints prepared, warm start (contacts
    from the lanes, then joints), joints."""
    integrate_forces(bodies, stage.params[H], gx, gy, body_awake)
    prepare_joints(jt, bodies.angle)
    soft_lanes.warm_start(stage.lane_members, stage.lane_pairs, stage.lane_consts, stage.lane_state, bodies.vel,
                          bodies.angvel)
    warm_start_joints(jt, bodies, joint_awake)
    solve_joints_kernel(jt, bodies, stage.joint_soft, use_bias, passes, joint_awake)


@numba.njit(cache=True)
def end_stages(jt, stage, bodies, relax_passes, joint_awake):
    """A substep's stages after its contact solve: integrate, then relax joints and contacts (the
    lanes' separations updated first). Returns the relax solve's (arbiter passes, arbiters frozen)."""
    integrate_velocities(bodies, stage.params[H])
    solve_joints_kernel(jt, bodies, stage.joint_soft, False, relax_passes, joint_awake)
    soft_lanes.update_separations(stage.lane_members, stage.lane_pairs, stage.lane_consts, stage.lane_state,
                                  bodies.pos, bodies.angle, stage.pos0, stage.angle0, stage.turns)
    return lane_solve(stage, bodies, False, relax_passes, None)


@numba.njit(cache=True)
def substep_begin(arb, jt, stage, bodies, gx, gy, use_bias, passes, body_awake, arbiter_awake, joint_awake):
    """begin_stages from the impulses in `arb`. Every substep loop (this method's and the
    learner's) runs substep_begin -> its contact solve -> substep_end, so the stages around the
    contacts live in one place; the lanes hold the step's awake arbiters (arbiter_awake was the
    packing's)."""
    soft_lanes.load_impulses(stage.lane_members, arb.count, arb.pn, arb.pt, stage.lane_state)
    begin_stages(jt, stage, bodies, gx, gy, use_bias, passes, body_awake, joint_awake)


@numba.njit(cache=True)
def substep_end(arb, jt, stage, bodies, relax_passes, block_solve, arbiter_awake, joint_awake):
    """end_stages from the impulses in `arb`, which get the relaxed impulses back, and
    stage.separation the current separations. Returns the relax solve's (arbiter passes,
    arbiters frozen). block_solve and arbiter_awake were the packing's."""
    members, state = stage.lane_members, stage.lane_state
    soft_lanes.load_impulses(members, arb.count, arb.pn, arb.pt, state)
    counts = end_stages(jt, stage, bodies, relax_passes, joint_awake)
    soft_lanes.store_impulses(members, state, arb.count, arb.pn, arb.pt)
    soft_lanes.store_separations(members, state, arb.count, stage.separation)
    return counts


@numba.njit(cache=True, nogil=True)
def run_substeps(arb, jt, stage, pos, angle, vel, angvel, inv_mass, inv_inertia, gx, gy,
                 substeps, use_bias, passes, relax_passes, block_solve, body_awake, arbiter_awake,
                 joint_awake):
    """The whole substep loop in one kernel, for the analytic solve (no Python between stages):
    substep_begin, the biased solve, substep_end, with the impulses in the lanes throughout.

    Stage for stage the same as SoftStepMethod._substep_loop, which calls a replaceable solver.
    Returns the contact solves' (arbiter passes, arbiters frozen), summed over the step.
    """
    bodies = Bodies(pos, angle, vel, angvel, inv_mass, inv_inertia)
    members, state = stage.lane_members, stage.lane_state
    soft_lanes.load_impulses(members, arb.count, arb.pn, arb.pt, state)
    total_passes = 0
    total_frozen = 0
    for _ in range(substeps):
        begin_stages(jt, stage, bodies, gx, gy, use_bias, passes, body_awake, joint_awake)
        # Separations are current: positions last moved before the previous substep's relax.
        solved, frozen = lane_solve(stage, bodies, use_bias, passes, None)
        relaxed, relax_frozen = end_stages(jt, stage, bodies, relax_passes, joint_awake)
        total_passes += solved + relaxed
        total_frozen += frozen + relax_frozen
    soft_lanes.store_impulses(members, state, arb.count, arb.pn, arb.pt)
    soft_lanes.store_separations(members, state, arb.count, stage.separation)
    return total_passes, total_frozen
