"""The `box2d-lite` contact solve: sequential impulses with accumulated clamping.

This is step 5 of the step: a fixed number of passes over every arbiter (in body-index
order) and then every joint. The passes are inherently sequential, so they live in one numba
kernel. Arbiters are visited level by level (`schedule.levels`), which reproduces
Box2D-Lite's order exactly for every body; the arbiters of a level share no dynamic body, so
they are solved four at a time in the lanes of AVX2 vectors (`lane_pass`), each lane doing
exactly one arbiter's scalar arithmetic (no fused multiply-adds), so results stay bit for bit.
"""
import numba
import numpy as np
from numba.core import cgutils, types
from numba.extending import intrinsic
from numba.np.arrayobj import make_array, populate_array

from engine.joints import apply_joint_impulse
from engine.solvers.schedule import lane_slots, levels

# How a step's passes run (the first field of a pass plan, engine/solvers/passes.py): the plain
# passes, adaptive iterations, or certified passes.
PLAIN_MODE, ADAPTIVE_MODE, CERTIFIED_MODE = 0, 1, 2


@numba.njit(inline="always")
def max_of(a, b):
    # Box2D-Lite's Max and Min; plain selects, without Python's NaN handling.
    return a if a > b else b


@numba.njit(inline="always")
def min_of(a, b):
    return a if a < b else b


@numba.njit(inline="always")
def apply_pair(v1x, v1y, w1, v2x, v2y, w2, im1, ii1, im2, ii2, r1x, r1y, r2x, r2y, px, py):
    """Impulse P at the contact: -P on body 1, +P on body 2 (momentum is conserved)."""
    return (v1x - im1 * px, v1y - im1 * py, w1 - ii1 * (r1x * py - r1y * px),
            v2x + im2 * px, v2y + im2 * py, w2 + ii2 * (r2x * py - r2y * px))


@numba.njit(inline="always")
def point_impulses(v1x, v1y, w1, v2x, v2y, w2, im1, ii1, im2, ii2, nx, ny, r1x, r1y, r2x, r2y,
           mass_n, mass_t, bias, pn, pt, mu, accumulate_impulses):
    """One contact point: the normal impulse, then friction; returns the new body velocities
    and accumulated impulses."""
    tx, ty = ny, -nx
    # Relative velocity at the contact: v2 + w2 x r2 - v1 - w1 x r1.
    dvx = ((v2x - w2 * r2y) - v1x) + w1 * r1y
    dvy = ((v2y + w2 * r2x) - v1y) - w1 * r1x
    vn = dvx * nx + dvy * ny
    dpn = mass_n * (-vn + bias)
    if accumulate_impulses:
        pn0 = pn
        pn = max_of(pn0 + dpn, 0.0)
        dpn = pn - pn0
    else:
        dpn = max_of(dpn, 0.0)
    v1x, v1y, w1, v2x, v2y, w2 = apply_pair(v1x, v1y, w1, v2x, v2y, w2, im1, ii1, im2, ii2,
                                        r1x, r1y, r2x, r2y, dpn * nx, dpn * ny)

    dvx = ((v2x - w2 * r2y) - v1x) + w1 * r1y
    dvy = ((v2y + w2 * r2x) - v1y) - w1 * r1x
    vt = dvx * tx + dvy * ty
    dpt = mass_t * (-vt)
    if accumulate_impulses:
        max_pt = mu * pn
        pt0 = pt
        pt = max_of(-max_pt, min_of(pt0 + dpt, max_pt))
        dpt = pt - pt0
    else:
        max_pt = mu * dpn
        dpt = max_of(-max_pt, min_of(dpt, max_pt))
    v1x, v1y, w1, v2x, v2y, w2 = apply_pair(v1x, v1y, w1, v2x, v2y, w2, im1, ii1, im2, ii2,
                                        r1x, r1y, r2x, r2y, dpt * tx, dpt * ty)
    return v1x, v1y, w1, v2x, v2y, w2, pn, pt


# Per-point constants of the pass (rows of a lane group's, scheduled_lanes): lever arms, effective
# masses, bias.
R1X, R1Y, R2X, R2Y, MASS_N, MASS_T, BIAS = range(7)


@numba.njit(inline="always")
def load_pair(vel, angvel, b1, b2):
    # Unsigned indices (body indices are never negative): numba indexes them without wrapping.
    b1, b2 = np.uint64(b1), np.uint64(b2)
    return vel[b1, 0], vel[b1, 1], angvel[b1], vel[b2, 0], vel[b2, 1], angvel[b2]


@numba.njit(inline="always")
def store_pair(vel, angvel, b1, b2, v):
    b1, b2 = np.uint64(b1), np.uint64(b2)
    vel[b1, 0], vel[b1, 1], angvel[b1] = v[0], v[1], v[2]
    vel[b2, 0], vel[b2, 1], angvel[b2] = v[3], v[4], v[5]


# The lane pass: the arbiters of each level in groups of LANES (they share no dynamic body), one
# arbiter per vector lane. A group's numbers are lane-contiguous, row r of group g at [g, r * LANES + l].
LANES = 4
# Per-lane constants of a solve (consts): inverse masses, normal, friction, 1.0 for two points,
# then each point's lever arms, effective masses and bias (R1X .. BIAS at POINT_ROW + 7 c).
IM1, II1, IM2, II2, NX, NY, MU, TWO = range(8)
POINT_ROW = 8
CONST_ROWS = POINT_ROW + 2 * (BIAS + 1)
# The rows of the accumulated impulses (impulses), which are also the first rows of the pass's
# results (the stack scratch), then the velocities.
PN0, PT0, PN1, PT1 = range(4)
V1X, V1Y, W1, V2X, V2Y, W2 = range(4, 10)
LANE_ROWS = 10


@numba.njit(cache=True)
def pad_lanes(members, pairs, *rows):
    """The lanes past a level's end (members -1; members (G, lanes), pairs (G, 2 lanes)): their
    group's first bodies, and zeros in each block of `rows` (lane-contiguous, as the groups'
    constants), so they compute and nothing reads them."""
    lanes = members.shape[1]
    for g in range(members.shape[0]):
        for l in range(lanes):
            if members[g, l] >= 0:
                continue
            pairs[g, l], pairs[g, lanes + l] = pairs[g, 0], pairs[g, lanes]
            for block in rows:
                block[g, l::lanes] = 0.0


@numba.njit(cache=True)
def scheduled_lanes(arb, bodies, solve_mask):
    """The arbiters in solve_mask in lane groups, level by level (schedule.levels), each level's in
    Box2D-Lite's order: (members (G, LANES) arbiter per lane or -1, bodies (G, 2 * LANES), consts
    (G, CONST_ROWS * LANES), impulses (G, 4 * LANES)), row r of lane l at r * LANES + l. A lane
    past a level's end has its group's first bodies and zero constants, as has a one-point
    arbiter's second point: it computes, and nothing reads it."""
    inv_mass, inv_inertia = bodies.inv_mass, bodies.inv_inertia
    if not solve_mask.any():
        # Nothing to solve (a hybrid step that deferred nothing): no groups, without the levels.
        return (np.full((0, LANES), -1, np.int64), np.empty((0, 2 * LANES), np.int64),
                np.empty((0, CONST_ROWS * LANES)), np.empty((0, 4 * LANES)))
    level, top = levels(arb.body1, arb.body2, inv_mass, bodies.vel.shape[0], solve_mask)
    group, lane, n_groups = lane_slots(level, top, LANES)
    members = np.full((n_groups, LANES), -1, np.int64)
    pairs = np.empty((n_groups, 2 * LANES), np.int64)
    consts = np.empty((n_groups, CONST_ROWS * LANES))
    impulses = np.empty((n_groups, 4 * LANES))
    for a in range(level.shape[0]):
        if group[a] < 0:
            continue
        g, l = np.uint64(group[a]), np.uint64(lane[a])
        b1, b2 = np.uint64(arb.body1[a]), np.uint64(arb.body2[a])
        members[g, l] = a
        pairs[g, l], pairs[g, LANES + l] = b1, b2
        consts[g, IM1 * LANES + l], consts[g, II1 * LANES + l] = inv_mass[b1], inv_inertia[b1]
        consts[g, IM2 * LANES + l], consts[g, II2 * LANES + l] = inv_mass[b2], inv_inertia[b2]
        consts[g, NX * LANES + l], consts[g, NY * LANES + l] = arb.normal[a, 0], arb.normal[a, 1]
        consts[g, MU * LANES + l] = arb.friction[a]
        consts[g, TWO * LANES + l] = 1.0 if arb.count[a] == 2 else 0.0
        for c in range(2):
            row = POINT_ROW + c * (BIAS + 1)
            used = c < arb.count[a]
            consts[g, (row + R1X) * LANES + l] = arb.r1[a, c, 0] if used else 0.0
            consts[g, (row + R1Y) * LANES + l] = arb.r1[a, c, 1] if used else 0.0
            consts[g, (row + R2X) * LANES + l] = arb.r2[a, c, 0] if used else 0.0
            consts[g, (row + R2Y) * LANES + l] = arb.r2[a, c, 1] if used else 0.0
            consts[g, (row + MASS_N) * LANES + l] = arb.mass_n[a, c] if used else 0.0
            consts[g, (row + MASS_T) * LANES + l] = arb.mass_t[a, c] if used else 0.0
            consts[g, (row + BIAS) * LANES + l] = arb.bias[a, c] if used else 0.0
            impulses[g, (2 * c) * LANES + l] = arb.pn[a, c] if used else 0.0
            impulses[g, (2 * c + 1) * LANES + l] = arb.pt[a, c] if used else 0.0
    pad_lanes(members, pairs, consts, impulses)
    return members, pairs, consts, impulses


@numba.njit(cache=True)
def unpack_impulses(members, impulses, arb):
    """The lane groups' accumulated impulses back to the arbiters."""
    for g in range(members.shape[0]):
        for l in range(LANES):
            if members[g, l] >= 0:
                a = np.uint64(members[g, l])
                for c in range(arb.count[a]):
                    arb.pn[a, c], arb.pt[a, c] = impulses[g, 2 * c * LANES + l], impulses[g, (2 * c + 1) * LANES + l]


def stack_scratch(size):
    """An intrinsic making a flat float64 array of `size` on the stack of the calling kernel (never
    return it).

    LLVM can prove that stack memory aliases none of the arbiter and body arrays, so a lane loop
    that loads from those and stores only here vectorizes without runtime checks (a heap scratch
    array defeats it)."""
    @intrinsic
    def scratch(typingctx):
        array_type = types.Array(types.float64, 1, "C")

        def codegen(context, builder, signature, args):
            data = cgutils.alloca_once(builder, context.get_value_type(types.float64), size=size)
            out = make_array(array_type)(context, builder)
            intp = lambda k: context.get_constant(types.intp, k)
            populate_array(out, data=data, shape=[intp(size)], strides=[intp(8)], itemsize=intp(8), meminfo=None)
            return out._getvalue()

        return array_type(), codegen

    return scratch


# The lane pass's results: LANE_ROWS x LANES, flat.
lane_scratch = stack_scratch(LANE_ROWS * LANES)


@numba.njit(inline="always")
def _lane_point(v, q, l, row, pn, pt, accumulate_impulses):
    """point_impulses for the point at `row` of lane l of a group's constants q (flat: row r, lane l
    at r * LANES + l, so that every offset is a constant)."""
    return point_impulses(v[0], v[1], v[2], v[3], v[4], v[5], q[IM1 * LANES + l], q[II1 * LANES + l],
                          q[IM2 * LANES + l], q[II2 * LANES + l], q[NX * LANES + l], q[NY * LANES + l],
                          q[(row + R1X) * LANES + l], q[(row + R1Y) * LANES + l], q[(row + R2X) * LANES + l],
                          q[(row + R2Y) * LANES + l], q[(row + MASS_N) * LANES + l], q[(row + MASS_T) * LANES + l],
                          q[(row + BIAS) * LANES + l], pn, pt, q[MU * LANES + l], accumulate_impulses)


@numba.njit(inline="always")
def solve_group(lanes, bodies, q, imp, vel, angvel, accumulate_impulses):
    """One pass over a group's arbiters (its rows flat, as in _lane_point) into `lanes`, storing
    nothing else. Each lane does one arbiter's scalar arithmetic in the same order; both points
    are always solved, and a one-point arbiter keeps its first point's velocities (a select:
    lanes never branch)."""
    for l in range(LANES):
        v = load_pair(vel, angvel, bodies[l], bodies[LANES + l])
        p0 = _lane_point(v, q, l, POINT_ROW, imp[PN0 * LANES + l], imp[PT0 * LANES + l], accumulate_impulses)
        p1 = _lane_point(p0, q, l, POINT_ROW + BIAS + 1, imp[PN1 * LANES + l], imp[PT1 * LANES + l],
                         accumulate_impulses)
        two = q[TWO * LANES + l] != 0.0
        lanes[V1X * LANES + l] = p1[0] if two else p0[0]
        lanes[V1Y * LANES + l] = p1[1] if two else p0[1]
        lanes[W1 * LANES + l] = p1[2] if two else p0[2]
        lanes[V2X * LANES + l] = p1[3] if two else p0[3]
        lanes[V2Y * LANES + l] = p1[4] if two else p0[4]
        lanes[W2 * LANES + l] = p1[5] if two else p0[5]
        lanes[PN0 * LANES + l], lanes[PT0 * LANES + l] = p0[6], p0[7]
        lanes[PN1 * LANES + l], lanes[PT1 * LANES + l] = p1[6], p1[7]


@numba.njit(cache=True)
def lane_pass(members, bodies, consts, impulses, vel, angvel, accumulate_impulses):
    """One pass of sequential impulses over scheduled_lanes' groups, in order (level by level).
    Lanes past a level's end are solved and not stored; static bodies never change velocity,
    so two lanes storing the same one store the same numbers."""
    lanes = lane_scratch()
    for g in range(members.shape[0]):
        solve_group(lanes, bodies[g], consts[g], impulses[g], vel, angvel, accumulate_impulses)
        for r in range((PT1 + 1) * LANES):  # the impulse rows, the same in both
            impulses[g, r] = lanes[r]
        for l in range(LANES):
            if members[g, l] >= 0:
                store_pair(vel, angvel, bodies[g, l], bodies[g, LANES + l],
                           (lanes[V1X * LANES + l], lanes[V1Y * LANES + l], lanes[W1 * LANES + l],
                            lanes[V2X * LANES + l], lanes[V2Y * LANES + l], lanes[W2 * LANES + l]))


@numba.njit(cache=True)
def iterate(arb, jt, bodies, iterations, accumulate_impulses, solve_mask, joint_mask=None):
    """`iterations` passes of sequential impulses over the arbiters in solve_mask and the joints
    in joint_mask (None: all).

    Arbiters outside the mask keep the impulses already applied (a learned solver's accepted
    predictions, a sleeping island) and are left alone, so the rest converge around them.
    """
    lane_passes(scheduled_lanes(arb, bodies, solve_mask), arb, jt, bodies, iterations, accumulate_impulses, joint_mask)


@numba.njit(cache=True)
def lane_passes(lanes, arb, jt, bodies, iterations, accumulate_impulses, joint_mask=None):
    """`iterations` passes over packed lane groups (scheduled_lanes) and the joints in joint_mask;
    the arbiters hold the accumulated impulses after, and the groups go on from them if passed
    again (a caller reading the impulses between passes)."""
    members, pairs, consts, impulses = lanes
    for _ in range(iterations):
        lane_pass(members, pairs, consts, impulses, bodies.vel, bodies.angvel, accumulate_impulses)
        for j in range(jt.body1.shape[0]):
            if joint_mask is None or joint_mask[j]:
                apply_joint_impulse(jt, j, bodies)
    unpack_impulses(members, impulses, arb)


class Box2DLiteSolver:
    """The analytic solve of the `box2d-lite` method: `iterations` passes of sequential impulses."""

    name = "analytic"

    def __init__(self, iterations=None):
        # None: use the scene's own iteration count.
        self.iterations = iterations

    def solve(self, world):
        iterations = world.iterations if self.iterations is None else self.iterations
        # Only the awake arbiters and joints (all of them unless the scene sleeps).
        iterate(world.arbiters, world.joints, world.bodies, iterations, world.accumulate_impulses,
                world.arbiter_awake, world.joint_awake)
        return None

    def whole_step(self, world, method):
        """The step in one kernel call (Box2DLiteMethod.plain_step)."""
        method.plain_step(world, world.iterations if self.iterations is None else self.iterations)
        return None
