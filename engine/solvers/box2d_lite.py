"""The `box2d-lite` contact solve: sequential impulses with accumulated clamping.

This is step 5 of the step: a fixed number of passes over every arbiter (in body-index
order) and then every joint. The passes are inherently sequential, so they live in one numba
kernel. Arbiters are visited level by level (`schedule.level_order`), which reproduces
Box2D-Lite's order exactly for every body, and two independent arbiters are solved side by
side so the processor can overlap their long chains of dependent arithmetic.
"""
import numba
import numpy as np

from engine.joints import apply_joint_impulse
from engine.solvers.schedule import masked_levels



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


# Per-point constants of the pass, packed contiguously: lever arms, effective masses, bias.
R1X, R1Y, R2X, R2Y, MASS_N, MASS_T, BIAS = range(7)
POINT_WIDTH = 8


@numba.njit(cache=True)
def pack_points(arb):
    n = arb.body1.shape[0]
    packed = np.empty((n, 2, POINT_WIDTH))
    for a in range(n):
        for c in range(arb.count[a]):
            packed[a, c, R1X] = arb.r1[a, c, 0]
            packed[a, c, R1Y] = arb.r1[a, c, 1]
            packed[a, c, R2X] = arb.r2[a, c, 0]
            packed[a, c, R2Y] = arb.r2[a, c, 1]
            packed[a, c, MASS_N] = arb.mass_n[a, c]
            packed[a, c, MASS_T] = arb.mass_t[a, c]
            packed[a, c, BIAS] = arb.bias[a, c]
    return packed


@numba.njit(inline="always")
def _solve_packed_point(v, a, c, im1, ii1, im2, ii2, arb, packed, accumulate_impulses):
    """point_impulses for point c of arbiter a; v = (v1x, v1y, w1, v2x, v2y, w2)."""
    q = packed[a, c]
    out = point_impulses(v[0], v[1], v[2], v[3], v[4], v[5], im1, ii1, im2, ii2,
                 arb.normal[a, 0], arb.normal[a, 1], q[R1X], q[R1Y], q[R2X], q[R2Y],
                 q[MASS_N], q[MASS_T], q[BIAS], arb.pn[a, c], arb.pt[a, c], arb.friction[a],
                 accumulate_impulses)
    arb.pn[a, c] = out[6]
    arb.pt[a, c] = out[7]
    return out[:6]


@numba.njit(inline="always")
def load_pair(vel, angvel, b1, b2):
    return vel[b1, 0], vel[b1, 1], angvel[b1], vel[b2, 0], vel[b2, 1], angvel[b2]


@numba.njit(inline="always")
def store_pair(vel, angvel, b1, b2, v):
    vel[b1, 0], vel[b1, 1], angvel[b1] = v[0], v[1], v[2]
    vel[b2, 0], vel[b2, 1], angvel[b2] = v[3], v[4], v[5]


@numba.njit(inline="always")
def _solve_one(a, arb, packed, vel, angvel, inv_mass, inv_inertia, accumulate_impulses):
    """One pass over the points of arbiter a."""
    b1, b2 = arb.body1[a], arb.body2[a]
    im1, ii1, im2, ii2 = inv_mass[b1], inv_inertia[b1], inv_mass[b2], inv_inertia[b2]
    v = load_pair(vel, angvel, b1, b2)
    for c in range(arb.count[a]):
        v = _solve_packed_point(v, a, c, im1, ii1, im2, ii2, arb, packed, accumulate_impulses)
    store_pair(vel, angvel, b1, b2, v)


@numba.njit(inline="always")
def _solve_two(a, b, arb, packed, vel, angvel, inv_mass, inv_inertia, accumulate_impulses):
    """One pass over two two-point arbiters that share no dynamic body, interleaved in
    straight-line code so their chains of dependent arithmetic overlap. A static body shared
    by both never changes velocity (zero inverse mass), so the store order does not matter."""
    a1, a2, b1, b2 = arb.body1[a], arb.body2[a], arb.body1[b], arb.body2[b]
    ima1, iia1, ima2, iia2 = inv_mass[a1], inv_inertia[a1], inv_mass[a2], inv_inertia[a2]
    imb1, iib1, imb2, iib2 = inv_mass[b1], inv_inertia[b1], inv_mass[b2], inv_inertia[b2]
    va = load_pair(vel, angvel, a1, a2)
    vb = load_pair(vel, angvel, b1, b2)
    for c in range(2):
        va = _solve_packed_point(va, a, c, ima1, iia1, ima2, iia2, arb, packed, accumulate_impulses)
        vb = _solve_packed_point(vb, b, c, imb1, iib1, imb2, iib2, arb, packed, accumulate_impulses)
    store_pair(vel, angvel, a1, a2, va)
    store_pair(vel, angvel, b1, b2, vb)


@numba.njit(cache=True)
def iterate(arb, jt, vel, angvel, inv_mass, inv_inertia, iterations, accumulate_impulses, solve_mask,
            joint_mask=None):
    """`iterations` passes of sequential impulses over the arbiters in solve_mask and the joints
    in joint_mask (None: all).

    Arbiters outside the mask keep the impulses already applied (a learned solver's accepted
    predictions, a sleeping island) and are left alone, so the rest converge around them.
    """
    todo, starts = masked_levels(arb.body1, arb.body2, inv_mass, vel.shape[0], solve_mask)
    packed = pack_points(arb)
    for _ in range(iterations):
        contact_pass(todo, starts, arb, packed, vel, angvel, inv_mass, inv_inertia, accumulate_impulses)
        for j in range(jt.body1.shape[0]):
            if joint_mask is None or joint_mask[j]:
                apply_joint_impulse(jt, j, vel, angvel, inv_mass, inv_inertia)


@numba.njit(cache=True)
def contact_pass(todo, starts, arb, packed, vel, angvel, inv_mass, inv_inertia, accumulate_impulses):
    """One pass of sequential impulses over the scheduled arbiters (schedule.masked_levels),
    level by level, two independent two-point arbiters at a time."""
    count = arb.count
    for lv in range(starts.shape[0] - 1):
        k = starts[lv]
        end = starts[lv + 1]
        while k < end:
            a = todo[k]
            if k + 1 < end and count[a] == 2 and count[todo[k + 1]] == 2:
                _solve_two(a, todo[k + 1], arb, packed, vel, angvel, inv_mass, inv_inertia,
                           accumulate_impulses)
                k += 2
            else:
                _solve_one(a, arb, packed, vel, angvel, inv_mass, inv_inertia, accumulate_impulses)
                k += 1


class Box2DLiteSolver:
    """The analytic solve of the `box2d-lite` method: `iterations` passes of sequential impulses."""

    name = "analytic"

    def __init__(self, iterations=None):
        # None: use the scene's own iteration count.
        self.iterations = iterations

    def solve(self, world):
        iterations = world.iterations if self.iterations is None else self.iterations
        # Only the awake arbiters and joints (all of them unless the scene sleeps).
        iterate(world.arbiters, world.joints, world.vel, world.angvel, world.inv_mass,
                world.inv_inertia, iterations, world.accumulate_impulses, world.arbiter_awake,
                world.joint_awake)
        return None

    def whole_step(self, world, method):
        """The step in one kernel call (Box2DLiteMethod.plain_step)."""
        method.plain_step(world, world.iterations if self.iterations is None else self.iterations, None)
        return None
