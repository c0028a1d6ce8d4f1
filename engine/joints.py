"""Point joints: two bodies pinned at a shared anchor, with softness and a bias factor."""
from collections import namedtuple

import numba
import numpy as np

from engine.arbiters import FlatLayout, split_flat
from engine.flat_views import view2, view3
from engine.integrate import apply_impulse

Joints = namedtuple(
    "Joints",
    [
        "body1", "body2",       # (J,) int64
        "local1", "local2",     # (J, 2) anchor in each body's frame
        "softness",             # (J,) added to the diagonal of the effective mass
        "bias_factor",          # (J,) fraction of the drift corrected per step
        "p",                    # (J, 2) accumulated impulse
        "r1", "r2",             # (J, 2) lever arms in world frame (set by the pre-step)
        "mass",                 # (J, 2, 2) inverse of the 2x2 effective mass, [row, col]
        "bias",                 # (J, 2) position-correction velocity
    ],
)


def make_joints(specs, pos, angle):
    """Joints from scene specs; anchors are given in world coordinates at creation."""
    n = len(specs)
    body1 = np.array([j.body1 for j in specs], dtype=np.int64)
    body2 = np.array([j.body2 for j in specs], dtype=np.int64)
    anchor = np.array([j.anchor for j in specs], dtype=np.float64).reshape(n, 2)
    local1 = np.empty((n, 2))
    local2 = np.empty((n, 2))
    for local, body in ((local1, body1), (local2, body2)):
        c, s = np.cos(angle[body]), np.sin(angle[body])
        dx = anchor[:, 0] - pos[body, 0]
        dy = anchor[:, 1] - pos[body, 1]
        local[:, 0] = c * dx + s * dy
        local[:, 1] = -s * dx + c * dy
    return Joints(
        body1, body2, local1, local2,
        np.array([j.softness for j in specs], dtype=np.float64),
        np.array([j.bias_factor for j in specs], dtype=np.float64),
        np.zeros((n, 2)), np.zeros((n, 2)), np.zeros((n, 2)), np.zeros((n, 2, 2)), np.zeros((n, 2)),
    )


# The joints held as one flat store, each field one contiguous block of J rows, as the arbiters
# are (engine/arbiters.py): the one-call step takes one array, where the namedtuple's eleven cost
# numba's dispatch about 7 us a call. World.joints is a namedtuple of views on it, so writes from
# either side reach the same numbers.
JOINT_LAYOUT = FlatLayout(Joints, (("body1", ()), ("body2", ())),
                          (("local1", (2,)), ("local2", (2,)), ("softness", ()), ("bias_factor", ()), ("p", (2,)),
                           ("r1", (2,)), ("r2", (2,)), ("mass", (2, 2)), ("bias", (2,))))
JOINT_FLOAT_WIDTH = JOINT_LAYOUT.float_width  # local1, local2, softness, bias_factor, p, r1, r2, mass, bias: 18
JOINT_WIDTH = JOINT_LAYOUT.width  # ... and body1, body2


@numba.njit(cache=True)
def joints_from_flat(store):
    """The joints held in a store as views, inside a kernel (writes go to the store):
    JOINT_LAYOUT spelled out."""
    fl, it, n = split_flat(store, JOINT_FLOAT_WIDTH, JOINT_WIDTH)
    return Joints(
        it[0:n], it[n:2 * n], view2(fl, 0, n, 2), view2(fl, 2 * n, n, 2), fl[4 * n:5 * n], fl[5 * n:6 * n],
        view2(fl, 6 * n, n, 2), view2(fl, 8 * n, n, 2), view2(fl, 10 * n, n, 2), view3(fl, 12 * n, n, 2, 2),
        view2(fl, 16 * n, n, 2),
    )


# IEEE division, as the C++ original: a lever arm so long that K's determinant rounds to zero
# gives an infinite mass (a world that is no longer finite), where numba's default raised.
@numba.njit(cache=True, error_model="numpy")
def prestep_joints(jt, bodies, inv_dt, position_correction, warm_starting, mask=None):
    # Joints outside `mask` (asleep) are left as they are.
    pos, angle, inv_mass, inv_inertia = bodies.pos, bodies.angle, bodies.inv_mass, bodies.inv_inertia
    for j in range(jt.body1.shape[0]):
        if mask is not None and not mask[j]:
            continue
        b1 = jt.body1[j]
        b2 = jt.body2[j]
        c1, s1 = np.cos(angle[b1]), np.sin(angle[b1])
        c2, s2 = np.cos(angle[b2]), np.sin(angle[b2])
        r1x = c1 * jt.local1[j, 0] - s1 * jt.local1[j, 1]
        r1y = s1 * jt.local1[j, 0] + c1 * jt.local1[j, 1]
        r2x = c2 * jt.local2[j, 0] - s2 * jt.local2[j, 1]
        r2y = s2 * jt.local2[j, 0] + c2 * jt.local2[j, 1]
        jt.r1[j, 0], jt.r1[j, 1] = r1x, r1y
        jt.r2[j, 0], jt.r2[j, 1] = r2x, r2y
        im = inv_mass[b1] + inv_mass[b2]
        ii1, ii2 = inv_inertia[b1], inv_inertia[b2]
        # K = (m1^-1 + m2^-1) I + sum over bodies of I^-1 [r.y^2, -r.x r.y; -r.x r.y, r.x^2]
        k11 = (im + ii1 * r1y * r1y) + ii2 * r2y * r2y
        k12 = (0.0 + -ii1 * r1x * r1y) + -ii2 * r2x * r2y
        k21 = (0.0 + -ii1 * r1x * r1y) + -ii2 * r2x * r2y
        k22 = (im + ii1 * r1x * r1x) + ii2 * r2x * r2x
        k11 += jt.softness[j]
        k22 += jt.softness[j]
        det = 1.0 / (k11 * k22 - k12 * k21)
        jt.mass[j, 0, 0] = det * k22
        jt.mass[j, 0, 1] = -det * k12
        jt.mass[j, 1, 0] = -det * k21
        jt.mass[j, 1, 1] = det * k11
        if position_correction:
            dpx = (pos[b2, 0] + r2x) - (pos[b1, 0] + r1x)
            dpy = (pos[b2, 1] + r2y) - (pos[b1, 1] + r1y)
            jt.bias[j, 0] = -jt.bias_factor[j] * inv_dt * dpx
            jt.bias[j, 1] = -jt.bias_factor[j] * inv_dt * dpy
        else:
            jt.bias[j, 0] = 0.0
            jt.bias[j, 1] = 0.0
        if warm_starting:
            apply_impulse(bodies, b1, b2, jt.p[j, 0], jt.p[j, 1], r1x, r1y, r2x, r2y)
        else:
            jt.p[j, 0] = 0.0
            jt.p[j, 1] = 0.0


@numba.njit(cache=True)
def apply_joint_impulse(jt, j, bodies):
    vel, angvel = bodies.vel, bodies.angvel
    b1 = jt.body1[j]
    b2 = jt.body2[j]
    r1x, r1y = jt.r1[j, 0], jt.r1[j, 1]
    r2x, r2y = jt.r2[j, 0], jt.r2[j, 1]
    dvx = ((vel[b2, 0] - angvel[b2] * r2y) - vel[b1, 0]) + angvel[b1] * r1y
    dvy = ((vel[b2, 1] + angvel[b2] * r2x) - vel[b1, 1]) - angvel[b1] * r1x
    s = jt.softness[j]
    ex = (jt.bias[j, 0] - dvx) - s * jt.p[j, 0]
    ey = (jt.bias[j, 1] - dvy) - s * jt.p[j, 1]
    ix = jt.mass[j, 0, 0] * ex + jt.mass[j, 0, 1] * ey
    iy = jt.mass[j, 1, 0] * ex + jt.mass[j, 1, 1] * ey
    apply_impulse(bodies, b1, b2, ix, iy, r1x, r1y, r2x, r2y)
    jt.p[j, 0] += ix
    jt.p[j, 1] += iy
