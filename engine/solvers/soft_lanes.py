"""soft-step's contact solve, warm start and separations in vector lanes (docs/DESIGN.md, soft-step).

Once per step the awake arbiters are packed into groups of LANES level by level (schedule.levels:
each level's arbiters share no dynamic body, and every body sees its arbiters in index order, so
the passes run the sequential order's arithmetic), a
group's rows flat as box2d-lite's (row r of lane l at r * LANES + l): the step's constants, and
the state the substeps carry (accumulated impulses and current separations). Every substep's
warm start, biased solve, separations and relax then run over the groups, each lane doing one
arbiter's scalar arithmetic with selects for its branches, the results into a stack scratch
(box2d_lite.lane_scratch) so the lane loop vectorizes.

The kernels that inline a group's solve use IEEE division (error_model="numpy"): a division
checked for a zero divisor is a branch that keeps the lane loop from vectorizing, and a lane past
its level's end divides zeros whose answer nothing reads.
"""
import numba
import numpy as np

from engine.solvers.box2d_lite import (LANE_ROWS, PN0, PN1, PT0, PT1, V1X, V1Y, V2X, V2Y, W1, W2, load_pair,
                                       pad_lanes, stack_scratch, store_pair)
from engine.solvers.box2d_lite import apply_pair as _push
from engine.solvers.box2d_lite import max_of as _max
from engine.solvers.box2d_lite import min_of as _min
from engine.solvers.adaptive import below_tolerance, gravity_tolerance
from engine.solvers.schedule import lane_slots, levels

# Arbiters per group: two AVX2 vectors of four, so each instruction of a lane's long chain of
# dependent arithmetic has an independent one beside it (pyramid_20: 1.45-1.49x a box2d-lite step
# against 1.53x with four; a column, one arbiter per level, pays for the empty lanes: 12x against
# 9.7x; docs/notes/2026-12-25-soft-step-and-adaptive-speed.md).
LANES = 8
# A group solve's results (box2d_lite's layout: impulses, then velocities), LANE_ROWS x LANES.
lane_scratch = stack_scratch(LANE_ROWS * LANES)

# Box2D 2.x's guard on the 2x2 block solve: beyond this condition number the two points are
# nearly the same constraint and are solved one at a time instead.
MAX_CONDITION_NUMBER = 1000.0

# A group's constants (consts, per step): inverse masses, normal, friction, 1.0 for two points,
# the soft coefficients and push-out limit, the block solve's 2x2 effective mass, its determinant
# and 1.0 where it is taken; then each point's lever arms, effective masses and adjusted separation.
(IM1, II1, IM2, II2, NX, NY, MU, TWO, RATE, MASS_SCALE, IMPULSE_SCALE, PUSH, K11, K12, K22, DET,
 BLOCK) = range(17)
POINT_ROW = 17
R1X, R1Y, R2X, R2Y, MASS_N, MASS_T, ADJUSTED = range(7)
POINT_ROWS = 7
CONST_ROWS = POINT_ROW + 2 * POINT_ROWS
# A group's state (state, carried from substep to substep): the accumulated impulses (PN0 .. PT1,
# also the first rows of a solve's results in the stack scratch), then each point's separation.
SEP0, SEP1 = 4, 5
STATE_ROWS = 6


# ------------------------------------------------------------------ one contact's scalars


@numba.njit(inline="always")
def contact_bias(s, deepest, use_bias, h, slop, max_push, bias_rate):
    """The velocity bias of a contact point at separation s in an arbiter whose deepest point
    is at `deepest`: speculative s / h, else the soft push-out, capped at max_push at the
    deepest point and less at a shallower one by the spring's rate times how much shallower,
    so a push-out at its cap still resists a tilt (both points capped alike would not)."""
    if s > 0.0:
        # Speculative: allow exactly the approach that closes the gap within the substep.
        return s / h
    if use_bias:
        return _max(bias_rate * _min(0.0, s + slop), _min(0.0, bias_rate * (s - deepest) - max_push))
    return 0.0


@numba.njit(inline="always")
def _coefficients(s, deepest, use_bias, h, slop, max_push, bias_rate, mass_scale, impulse_scale):
    """(bias, mass_scale, impulse_scale) of a contact point at separation s for this pass."""
    bias = contact_bias(s, deepest, use_bias, h, slop, max_push, bias_rate)
    if s > 0.0 or not use_bias:
        return bias, 1.0, 0.0  # speculative or relaxing: rigid
    return bias, mass_scale, impulse_scale


@numba.njit(inline="always")
def _speed(v, r1x, r1y, r2x, r2y, dx, dy):
    """Relative velocity at a contact (v2 + w2 x r2 - v1 - w1 x r1, v the pair's six) along (dx, dy)."""
    return ((v[3] - v[5] * r2y) - (v[0] - v[2] * r1y)) * dx + ((v[4] + v[5] * r2x) - (v[1] + v[2] * r1x)) * dy


@numba.njit(inline="always")
def _block(p1, p2, e1, e2, k11, k12, k22, det, ms1, ms2):
    """Both normal impulses of a two-point arbiter at once: (solved, P1', P2'), branch-free.

    One point's soft update, P' = max(P - ms m (vn + b) - is P, 0), equals max(y, 0) with
    y = ms (P - m (vn + b)) (ms + is = 1): the rigid solution, scaled. For two points y uses the
    2x2 effective mass K, and the clamp becomes the mixed LCP P' >= 0, w = K (P' - y) >= 0,
    P'.w = 0, solved by trying which points push (both, only the first, only the second,
    neither, in that order). Whether K is well conditioned is the caller's (the BLOCK row).
    """
    y1 = ms1 * (p1 - (k22 * e1 - k12 * e2) / det)
    y2 = ms2 * (p2 - (-k12 * e1 + k11 * e2) / det)
    c1 = -(k11 * y1 + k12 * y2)
    c2 = -(k12 * y1 + k22 * y2)
    x1 = -c1 / k11
    x2 = -c2 / k22
    both = (y1 >= 0.0) & (y2 >= 0.0)
    first = (x1 >= 0.0) & (k12 * x1 + c2 >= 0.0)
    second = (x2 >= 0.0) & (k12 * x2 + c1 >= 0.0)
    neither = (c1 >= 0.0) & (c2 >= 0.0)
    q1 = y1 if both else (x1 if first else 0.0)
    q2 = y2 if both else (0.0 if first else (x2 if second else 0.0))
    return both | first | second | neither, q1, q2


@numba.njit(inline="always")
def _apply(v, im1, ii1, im2, ii2, r1x, r1y, r2x, r2y, px, py):
    """box2d_lite.apply_pair on a pair's six velocities: -P on body 1, +P on body 2."""
    return _push(v[0], v[1], v[2], v[3], v[4], v[5], im1, ii1, im2, ii2, r1x, r1y, r2x, r2y, px, py)


@numba.njit(inline="always")
def _select(take, a, b):
    """a where `take`, else b, for a pair's six velocities."""
    return (a[0] if take else b[0], a[1] if take else b[1], a[2] if take else b[2],
            a[3] if take else b[3], a[4] if take else b[4], a[5] if take else b[5])


# ------------------------------------------------------------------ a group's lanes


@numba.njit(inline="always")
def _solve_lane(v, q, st, l, use_bias, h, slop):
    """One arbiter's soft solve in lane l (constants q, state st, rows flat): its normal impulses
    together where the block solve takes them, else one at a time, then friction point by point
    within the cone of the new normal impulse. Returns (velocities, pn0, pt0, pn1, pt1).
    Both ways and both points are always computed and the arbiter's own selected."""
    im1, ii1, im2, ii2 = q[IM1 * LANES + l], q[II1 * LANES + l], q[IM2 * LANES + l], q[II2 * LANES + l]
    nx, ny = q[NX * LANES + l], q[NY * LANES + l]
    two = q[TWO * LANES + l] != 0.0
    a, b = POINT_ROW, POINT_ROW + POINT_ROWS
    r1ax, r1ay = q[(a + R1X) * LANES + l], q[(a + R1Y) * LANES + l]
    r2ax, r2ay = q[(a + R2X) * LANES + l], q[(a + R2Y) * LANES + l]
    r1bx, r1by = q[(b + R1X) * LANES + l], q[(b + R1Y) * LANES + l]
    r2bx, r2by = q[(b + R2X) * LANES + l], q[(b + R2Y) * LANES + l]
    rate, scale_m, scale_i = q[RATE * LANES + l], q[MASS_SCALE * LANES + l], q[IMPULSE_SCALE * LANES + l]
    max_push = q[PUSH * LANES + l]
    s0, s1 = st[SEP0 * LANES + l], st[SEP1 * LANES + l]
    deepest = _min(s0, s1) if two else s0
    bias1, ms1, is1 = _coefficients(s0, deepest, use_bias, h, slop, max_push, rate, scale_m, scale_i)
    bias2, ms2, is2 = _coefficients(s1, deepest, use_bias, h, slop, max_push, rate, scale_m, scale_i)
    p1, p2 = st[PN0 * LANES + l], st[PN1 * LANES + l]
    e1 = _speed(v, r1ax, r1ay, r2ax, r2ay, nx, ny) + bias1
    e2 = _speed(v, r1bx, r1by, r2bx, r2by, nx, ny) + bias2
    # Together.
    solved, q1b, q2b = _block(p1, p2, e1, e2, q[K11 * LANES + l], q[K12 * LANES + l], q[K22 * LANES + l],
                              q[DET * LANES + l], ms1, ms2)
    block = (q[BLOCK * LANES + l] != 0.0) & solved
    d1, d2 = q1b - p1, q2b - p2
    vb = _apply(v, im1, ii1, im2, ii2, r1ax, r1ay, r2ax, r2ay, d1 * nx, d1 * ny)
    vb = _apply(vb, im1, ii1, im2, ii2, r1bx, r1by, r2bx, r2by, d2 * nx, d2 * ny)
    # One at a time: P' = max(P - ms m (vn + b) - is P, 0).
    q1s = _max(p1 - ms1 * q[(a + MASS_N) * LANES + l] * e1 - is1 * p1, 0.0)
    d1 = q1s - p1
    vs = _apply(v, im1, ii1, im2, ii2, r1ax, r1ay, r2ax, r2ay, d1 * nx, d1 * ny)
    e2 = _speed(vs, r1bx, r1by, r2bx, r2by, nx, ny) + bias2
    q2s = _max(p2 - ms2 * q[(b + MASS_N) * LANES + l] * e2 - is2 * p2, 0.0)
    d2 = q2s - p2
    vs2 = _apply(vs, im1, ii1, im2, ii2, r1bx, r1by, r2bx, r2by, d2 * nx, d2 * ny)
    v = _select(block, vb, _select(two, vs2, vs))
    pn0 = q1b if block else q1s
    pn1 = q2b if block else (q2s if two else p2)
    # Friction.
    tx, ty = ny, -nx
    mu = q[MU * LANES + l]
    old0, old1 = st[PT0 * LANES + l], st[PT1 * LANES + l]
    limit = mu * pn0
    pt0 = _max(-limit, _min(old0 - q[(a + MASS_T) * LANES + l] * _speed(v, r1ax, r1ay, r2ax, r2ay, tx, ty), limit))
    d = pt0 - old0
    vf0 = _apply(v, im1, ii1, im2, ii2, r1ax, r1ay, r2ax, r2ay, d * tx, d * ty)
    limit = mu * pn1
    pt1 = _max(-limit, _min(old1 - q[(b + MASS_T) * LANES + l] * _speed(vf0, r1bx, r1by, r2bx, r2by, tx, ty), limit))
    d = pt1 - old1
    vf1 = _apply(vf0, im1, ii1, im2, ii2, r1bx, r1by, r2bx, r2by, d * tx, d * ty)
    return _select(two, vf1, vf0), pn0, pt0, pn1, pt1 if two else old1


@numba.njit(inline="always")
def solve_group(lanes, pairs, q, st, vel, angvel, use_bias, h, slop):
    """One soft pass over a group's arbiters into `lanes` (box2d_lite's scratch layout: impulses,
    then velocities), storing nothing else."""
    for l in range(LANES):
        v, pn0, pt0, pn1, pt1 = _solve_lane(load_pair(vel, angvel, pairs[l], pairs[LANES + l]), q, st, l, use_bias,
                                            h, slop)
        lanes[PN0 * LANES + l], lanes[PT0 * LANES + l] = pn0, pt0
        lanes[PN1 * LANES + l], lanes[PT1 * LANES + l] = pn1, pt1
        lanes[V1X * LANES + l], lanes[V1Y * LANES + l], lanes[W1 * LANES + l] = v[0], v[1], v[2]
        lanes[V2X * LANES + l], lanes[V2Y * LANES + l], lanes[W2 * LANES + l] = v[3], v[4], v[5]


@numba.njit(inline="always")
def _store_velocities(lanes, pairs, l, vel, angvel):
    store_pair(vel, angvel, pairs[l], pairs[LANES + l],
               (lanes[V1X * LANES + l], lanes[V1Y * LANES + l], lanes[W1 * LANES + l],
                lanes[V2X * LANES + l], lanes[V2Y * LANES + l], lanes[W2 * LANES + l]))


# ------------------------------------------------------------------ packing and the step's state


@numba.njit(cache=True)
def pack(arb, adjusted, separation, bias_rate, mass_scale, impulse_scale, push, inv_mass, inv_inertia, n_bodies,
         mask, block_solve):
    """The arbiters in `mask` in lane groups, level by level: (members (G, LANES) arbiter per lane
    or -1, pairs (G, 2 * LANES) bodies, consts (G, CONST_ROWS * LANES), state (G, STATE_ROWS *
    LANES)), from the step's prepared arbiters (lever arms, effective masses) and the per-arbiter
    soft-step stage arrays. A one-point arbiter's second point, and a lane past its level's end,
    hold zeros (and the group's first bodies): they compute, and nothing reads them."""
    level, top = levels(arb.body1, arb.body2, inv_mass, n_bodies, mask)
    group, lane, n_groups = lane_slots(level, top, LANES)
    members = np.full((n_groups, LANES), -1, np.int64)
    for a in range(level.shape[0]):
        if group[a] >= 0:
            members[np.uint64(group[a]), np.uint64(lane[a])] = a
    pairs = np.empty((n_groups, 2 * LANES), np.int64)
    consts = np.empty((n_groups, CONST_ROWS * LANES))
    state = np.empty((n_groups, STATE_ROWS * LANES))
    # Group by group, so a group's rows (a cache line each) are written while they are at hand.
    for g in range(n_groups):
        q = consts[g]
        for l in range(LANES):
            if members[g, l] < 0:
                continue
            a = np.uint64(members[g, l])
            b1, b2 = np.uint64(arb.body1[a]), np.uint64(arb.body2[a])
            pairs[g, l], pairs[g, LANES + l] = b1, b2
            im1, ii1, im2, ii2 = inv_mass[b1], inv_inertia[b1], inv_mass[b2], inv_inertia[b2]
            nx, ny = arb.normal[a, 0], arb.normal[a, 1]
            q[IM1 * LANES + l], q[II1 * LANES + l], q[IM2 * LANES + l], q[II2 * LANES + l] = im1, ii1, im2, ii2
            q[NX * LANES + l], q[NY * LANES + l] = nx, ny
            q[MU * LANES + l] = arb.friction[a]
            two = arb.count[a] == 2
            q[TWO * LANES + l] = 1.0 if two else 0.0
            q[RATE * LANES + l], q[MASS_SCALE * LANES + l] = bias_rate[a], mass_scale[a]
            q[IMPULSE_SCALE * LANES + l], q[PUSH * LANES + l] = impulse_scale[a], push[a]
            for c in range(2):
                row = POINT_ROW + c * POINT_ROWS
                used = c < arb.count[a]
                q[(row + R1X) * LANES + l] = arb.r1[a, c, 0] if used else 0.0
                q[(row + R1Y) * LANES + l] = arb.r1[a, c, 1] if used else 0.0
                q[(row + R2X) * LANES + l] = arb.r2[a, c, 0] if used else 0.0
                q[(row + R2Y) * LANES + l] = arb.r2[a, c, 1] if used else 0.0
                q[(row + MASS_N) * LANES + l] = arb.mass_n[a, c] if used else 0.0
                q[(row + MASS_T) * LANES + l] = arb.mass_t[a, c] if used else 0.0
                q[(row + ADJUSTED) * LANES + l] = adjusted[a, c] if used else 0.0
                state[g, (2 * c) * LANES + l] = arb.pn[a, c] if used else 0.0
                state[g, (2 * c + 1) * LANES + l] = arb.pt[a, c] if used else 0.0
                state[g, (SEP0 + c) * LANES + l] = separation[a, c] if used else 0.0
            # The block solve's 2x2 effective mass of the two normal impulses, and whether it is well
            # conditioned enough to take (lever arms are fixed for the step).
            k11 = k12 = k22 = 0.0
            if two:
                r1ax, r1ay, r2ax, r2ay = arb.r1[a, 0, 0], arb.r1[a, 0, 1], arb.r2[a, 0, 0], arb.r2[a, 0, 1]
                r1bx, r1by, r2bx, r2by = arb.r1[a, 1, 0], arb.r1[a, 1, 1], arb.r2[a, 1, 0], arb.r2[a, 1, 1]
                rn1a = r1ax * ny - r1ay * nx
                rn2a = r2ax * ny - r2ay * nx
                rn1b = r1bx * ny - r1by * nx
                rn2b = r2bx * ny - r2by * nx
                k11 = im1 + im2 + ii1 * rn1a * rn1a + ii2 * rn2a * rn2a
                k22 = im1 + im2 + ii1 * rn1b * rn1b + ii2 * rn2b * rn2b
                k12 = im1 + im2 + ii1 * rn1a * rn1b + ii2 * rn2a * rn2b
            det = k11 * k22 - k12 * k12
            q[K11 * LANES + l], q[K12 * LANES + l], q[K22 * LANES + l], q[DET * LANES + l] = k11, k12, k22, det
            q[BLOCK * LANES + l] = 1.0 if block_solve and two and k11 * k11 < MAX_CONDITION_NUMBER * det else 0.0
    pad_lanes(members, pairs, consts, state)
    return members, pairs, consts, state


@numba.njit(cache=True)
def load_impulses(members, count, pn, pt, state):
    """The arbiters' accumulated impulses (pn, pt: (A, 2)) into their lanes."""
    for g in range(members.shape[0]):
        for l in range(LANES):
            if members[g, l] >= 0:
                a = np.uint64(members[g, l])
                for c in range(count[a]):
                    state[g, (2 * c) * LANES + l], state[g, (2 * c + 1) * LANES + l] = pn[a, c], pt[a, c]


@numba.njit(cache=True)
def store_impulses(members, state, count, pn, pt):
    """The lanes' accumulated impulses back to the arbiters' (A, 2) arrays."""
    for g in range(members.shape[0]):
        for l in range(LANES):
            if members[g, l] >= 0:
                a = np.uint64(members[g, l])
                for c in range(count[a]):
                    pn[a, c], pt[a, c] = state[g, (2 * c) * LANES + l], state[g, (2 * c + 1) * LANES + l]


@numba.njit(cache=True)
def store_separations(members, state, count, separation):
    """The lanes' current separations back to the arbiters' (A, 2) array."""
    for g in range(members.shape[0]):
        for l in range(LANES):
            if members[g, l] >= 0:
                a = np.uint64(members[g, l])
                for c in range(count[a]):
                    separation[a, c] = state[g, (SEP0 + c) * LANES + l]


@numba.njit(cache=True)
def lane_count(members):
    """How many lanes hold an arbiter."""
    n = 0
    for g in range(members.shape[0]):
        for l in range(LANES):
            n += members[g, l] >= 0
    return n


@numba.njit(cache=True)
def lanes_in(members, mask):
    """(G, LANES): whether each lane's arbiter is in `mask` (an arbiter mask, (A,))."""
    out = np.zeros(members.shape, np.bool_)
    for g in range(members.shape[0]):
        for l in range(LANES):
            if members[g, l] >= 0:
                out[g, l] = mask[np.uint64(members[g, l])]
    return out


@numba.njit(cache=True)
def gravity_tolerances(members, consts, tolerance_factor, gravity_impulse):
    """(G, LANES) each lane's absolute tolerance (adaptive.gravity_tolerance; 0 past a level's end)."""
    out = np.zeros(members.shape)
    for g in range(members.shape[0]):
        for l in range(LANES):
            if members[g, l] >= 0:
                out[g, l] = gravity_tolerance(consts[g, IM1 * LANES + l] + consts[g, IM2 * LANES + l],
                                              tolerance_factor, gravity_impulse)
    return out


# ------------------------------------------------------------------ the substep's stages

# A body's turn since the step began (update_separations): cos and sin by their series up to
# this angle (rad), libm's past it.
SMALL_TURN = 0.25
C2, C4, C6, C8, C10, C12 = -1.0 / 2.0, 1.0 / 24.0, -1.0 / 720.0, 1.0 / 40320.0, -1.0 / 3628800.0, 1.0 / 479001600.0
S3, S5, S7, S9, S11, S13 = (-1.0 / 6.0, 1.0 / 120.0, -1.0 / 5040.0, 1.0 / 362880.0, -1.0 / 39916800.0,
                            1.0 / 6227020800.0)


@numba.njit(cache=True)
def warm_start(members, pairs, consts, state, vel, angvel):
    """Apply every lane's accumulated impulses to its bodies (the start of a substep)."""
    lanes = lane_scratch()
    a, b = POINT_ROW, POINT_ROW + POINT_ROWS
    for g in range(members.shape[0]):
        q, st = consts[g], state[g]
        for l in range(LANES):
            v = load_pair(vel, angvel, pairs[g, l], pairs[g, LANES + l])
            im1, ii1, im2, ii2 = q[IM1 * LANES + l], q[II1 * LANES + l], q[IM2 * LANES + l], q[II2 * LANES + l]
            nx, ny = q[NX * LANES + l], q[NY * LANES + l]
            pn, pt = st[PN0 * LANES + l], st[PT0 * LANES + l]
            v0 = _apply(v, im1, ii1, im2, ii2, q[(a + R1X) * LANES + l], q[(a + R1Y) * LANES + l],
                       q[(a + R2X) * LANES + l], q[(a + R2Y) * LANES + l], pn * nx + pt * ny, pn * ny - pt * nx)
            pn, pt = st[PN1 * LANES + l], st[PT1 * LANES + l]
            v1 = _apply(v0, im1, ii1, im2, ii2, q[(b + R1X) * LANES + l], q[(b + R1Y) * LANES + l],
                       q[(b + R2X) * LANES + l], q[(b + R2Y) * LANES + l], pn * nx + pt * ny, pn * ny - pt * nx)
            v = _select(q[TWO * LANES + l] != 0.0, v1, v0)
            lanes[V1X * LANES + l], lanes[V1Y * LANES + l], lanes[W1 * LANES + l] = v[0], v[1], v[2]
            lanes[V2X * LANES + l], lanes[V2Y * LANES + l], lanes[W2 * LANES + l] = v[3], v[4], v[5]
        for l in range(LANES):
            if members[g, l] >= 0:
                _store_velocities(lanes, pairs[g], l, vel, angvel)


@numba.njit(cache=True)
def update_separations(members, pairs, consts, state, pos, angle, pos0, angle0, turns):
    """Each lane's separations now, from how far its two anchor points moved since the step
    began (pos0, angle0); `turns` (n, 4) is scratch for each body's rotation so far (cos, sin)
    and displacement."""
    n = pos.shape[0]
    for i in range(n):
        x = angle[i] - angle0[i]
        x2 = x * x
        # Taylor's series of the turn, within one unit in the last place of libm's up to
        # SMALL_TURN (a step's turn, nearly always), in a loop that vectorizes.
        turns[i, 0] = 1.0 + x2 * (C2 + x2 * (C4 + x2 * (C6 + x2 * (C8 + x2 * (C10 + x2 * C12)))))
        turns[i, 1] = x * (1.0 + x2 * (S3 + x2 * (S5 + x2 * (S7 + x2 * (S9 + x2 * (S11 + x2 * S13))))))
        turns[i, 2] = pos[i, 0] - pos0[i, 0]
        turns[i, 3] = pos[i, 1] - pos0[i, 1]
    for i in range(n):
        x = angle[i] - angle0[i]
        if not abs(x) <= SMALL_TURN:
            turns[i, 0], turns[i, 1] = np.cos(x), np.sin(x)
    for g in range(members.shape[0]):
        q, st = consts[g], state[g]
        for l in range(LANES):
            b1, b2 = np.uint64(pairs[g, l]), np.uint64(pairs[g, LANES + l])
            c1, s1, c2, s2 = turns[b1, 0], turns[b1, 1], turns[b2, 0], turns[b2, 1]
            dx = turns[b2, 2] - turns[b1, 2]
            dy = turns[b2, 3] - turns[b1, 3]
            nx, ny = q[NX * LANES + l], q[NY * LANES + l]
            for c in range(2):
                row = POINT_ROW + c * POINT_ROWS
                r1x, r1y = q[(row + R1X) * LANES + l], q[(row + R1Y) * LANES + l]
                r2x, r2y = q[(row + R2X) * LANES + l], q[(row + R2Y) * LANES + l]
                # Anchor offset r2 - r1 with each lever arm turned by its body's rotation so far.
                ox = (c2 * r2x - s2 * r2y) - (c1 * r1x - s1 * r1y)
                oy = (s2 * r2x + c2 * r2y) - (s1 * r1x + c1 * r1y)
                st[(SEP0 + c) * LANES + l] = (dx + ox) * nx + (dy + oy) * ny + q[(row + ADJUSTED) * LANES + l]


@numba.njit(cache=True, error_model="numpy")
def plain_passes(members, pairs, consts, state, vel, angvel, use_bias, h, slop, passes):
    """`passes` soft passes over every lane, in order (level by level)."""
    lanes = lane_scratch()
    for _ in range(passes):
        for g in range(members.shape[0]):
            st = state[g]
            solve_group(lanes, pairs[g], consts[g], st, vel, angvel, use_bias, h, slop)
            for r in range((PT1 + 1) * LANES):  # the impulse rows
                st[r] = lanes[r]
            for l in range(LANES):
                if members[g, l] >= 0:
                    _store_velocities(lanes, pairs[g], l, vel, angvel)


@numba.njit(cache=True, error_model="numpy")
def masked_passes(members, pairs, consts, state, vel, angvel, use_bias, h, slop, passes, eligible, judge_from,
                  relative_tol, gravity_tol, dynamic):
    """`passes` soft passes over the lanes in `eligible` ((G, LANES)), a group with none active
    skipped: from pass `judge_from` on (never, at `passes` or more), a lane whose pass changed its
    impulses by less than its tolerance (below_tolerance: relative_tol, and gravity_tol (G, LANES))
    sits the next passes out, unless a lane that had not converged moved one of its bodies in that
    pass (dynamic: (n,) whether a body can move). Returns (arbiter passes, lanes frozen at the end)."""
    lanes = lane_scratch()
    n_groups = members.shape[0]
    active = eligible.copy()
    group_active = np.empty(n_groups, np.bool_)
    converged = np.zeros((n_groups, LANES), np.bool_)
    touched = np.zeros(dynamic.shape[0], np.bool_)
    arbiter_passes = 0
    for it in range(passes):
        judge = it + 1 >= judge_from and it + 1 < passes
        for g in range(n_groups):
            group_active[g] = active[g].any()
        for g in range(n_groups):
            if not group_active[g]:
                continue
            st = state[g]
            solve_group(lanes, pairs[g], consts[g], st, vel, angvel, use_bias, h, slop)
            for l in range(LANES):
                if not active[g, l]:
                    continue
                arbiter_passes += 1
                if judge:
                    pn0, pt0 = lanes[PN0 * LANES + l], lanes[PT0 * LANES + l]
                    pn1, pt1 = lanes[PN1 * LANES + l], lanes[PT1 * LANES + l]
                    dn0, dt0 = pn0 - st[PN0 * LANES + l], pt0 - st[PT0 * LANES + l]
                    dn1, dt1 = pn1 - st[PN1 * LANES + l], pt1 - st[PT1 * LANES + l]
                    inc2 = (0.0 + (dn0 * dn0 + dt0 * dt0)) + (dn1 * dn1 + dt1 * dt1)
                    p2 = (0.0 + (pn0 * pn0 + pt0 * pt0)) + (pn1 * pn1 + pt1 * pt1)
                    converged[g, l] = below_tolerance(inc2, p2, relative_tol, gravity_tol[g, l])
                for r in range(PT1 + 1):
                    st[r * LANES + l] = lanes[r * LANES + l]
                _store_velocities(lanes, pairs[g], l, vel, angvel)
        if not judge:
            continue
        touched[:] = False
        for g in range(n_groups):
            for l in range(LANES):
                if active[g, l] and not converged[g, l]:
                    b1, b2 = np.uint64(pairs[g, l]), np.uint64(pairs[g, LANES + l])
                    touched[b1] = dynamic[b1]
                    touched[b2] = dynamic[b2]
        # A frozen lane whose body a lane that had not converged moved comes back.
        for g in range(n_groups):
            for l in range(LANES):
                if eligible[g, l] and (converged[g, l] or not active[g, l]):
                    b1, b2 = np.uint64(pairs[g, l]), np.uint64(pairs[g, LANES + l])
                    active[g, l] = touched[b1] or touched[b2]
                converged[g, l] = False
    frozen = 0
    for g in range(n_groups):
        for l in range(LANES):
            frozen += eligible[g, l] and not active[g, l]
    return arbiter_passes, frozen
