"""The `soft-step` method: substeps, soft contacts and joints, warm starting, relax (docs/DESIGN.md, soft-step)."""
import math
from collections import namedtuple

import numba
import numpy as np

from engine.carried import carried_keys, carried_value
from engine.integrate import Bodies, apply_impulse, integrate_forces, integrate_velocities
from engine.islands import island_roots
from engine.protocols import SubstepSolver
# Box2D-Lite's scalar helpers: plain-select max/min, and an impulse on two bodies' velocities.
from engine.solvers.box2d_lite import apply_pair as _push
from engine.solvers.box2d_lite import max_of as _max
from engine.solvers.box2d_lite import min_of as _min
from engine.solvers.soft_sweep import sweep_fast_bodies
from engine.solvers.adaptive import below_tolerance, gravity_tolerances

# The margin on required_stiffness's estimates: a column's Rayleigh bound is not its exact
# buckling load, and a contact sinking to the slop and the sag limit must stay shallow.
STIFFNESS_SAFETY = 4.0
SAG_FRACTION = 0.1
JOINT_STRETCH = 0.05  # m: the most all joints together may stretch under their loads
NEED_DECAY = 0.99  # per step: a need falls to a third in 110 steps (1.8 s at 60 Hz)

# Box2D 2.x's guard on the 2x2 block solve: beyond this condition number the two points are
# nearly the same constraint and are solved one at a time instead.
MAX_CONDITION_NUMBER = 1000.0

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
    ],
)
H, MAX_PUSH, SLOP = 0, 1, 2



def soft_coefficients(hertz, damping_ratio, h):
    """(bias_rate, mass_scale, impulse_scale) of a spring of `hertz` and `damping_ratio`."""
    if hertz == 0.0:
        return 0.0, 1.0, 0.0  # rigid
    omega = 2.0 * math.pi * hertz
    a1 = 2.0 * damping_ratio + h * omega
    a2 = h * omega * a1
    a3 = 1.0 / (1.0 + a2)
    return omega / a1, a2 * a3, a3


# ------------------------------------------------------------------ kernels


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
def required_stiffness(body1, body2, count, normal, pn, half, angle, inv_mass, inv_inertia, h, g, sag_fraction):
    """The contact stiffness omega^2 (1/s^2) this step's stacks need, from the normal impulses
    of the last substep (length h) and the weights (gravity g): the larger of the columns' and
    the sag's bounds (docs/DESIGN.md, soft-step)."""
    n = inv_mass.shape[0]
    supports = np.zeros(n, dtype=np.int64)
    support = np.full(n, -1, dtype=np.int64)
    load = np.zeros(body1.shape[0])
    need = 0.0
    # A resting load is at most the weight of every dynamic body; an impact's is not resting.
    heaviest_load = 0.0
    for b in range(n):
        if inv_mass[b] != 0.0:
            heaviest_load += g / inv_mass[b]
    for a in range(body1.shape[0]):
        ny = normal[a, 1]
        if count[a] == 0 or abs(ny) < 0.7:
            continue
        upper, lower = (body2[a], body1[a]) if ny > 0.0 else (body1[a], body2[a])
        if inv_mass[upper] == 0.0:
            continue
        total = 0.0
        for c in range(count[a]):
            total += pn[a, c]
        load[a] = min(total / h * abs(ny), heaviest_load)
        supports[upper] += 1
        support[upper] = a
        thinner = 1e9
        for b in (upper, lower):
            if inv_mass[b] != 0.0:
                thinner = min(thinner, 2.0 * min(half[b, 0], half[b, 1]))
        stiff = 4.0 if inv_mass[lower] == 0.0 else 1.0
        need = max(need, load[a] * (inv_mass[upper] + inv_mass[lower]) / (stiff * sag_fraction * thinner))
    top = supports == 1
    for b in range(n):
        if supports[b] == 1:
            a = support[b]
            below = body1[a] if body2[a] == b else body2[a]
            top[below] = False
    for b in range(n):
        if not top[b]:
            continue
        # Walk the chain of single supports down from this top; k counts joints from the base.
        length = 0
        j = b
        while supports[j] == 1 and length < n:
            a = support[j]
            j = body1[a] if body2[a] == j else body2[a]
            length += 1
            if inv_mass[j] == 0.0:
                break
        # Per joint from the base: the height of the body on it, its load, its tilt stiffness.
        height = np.empty(length)
        force = np.empty(length)
        stiffness = np.empty(length)
        weight = 0.0  # of the chain's bodies above the joint, in case the impulses lag
        j = b
        for k in range(length - 1, -1, -1):
            a = support[j]
            below = body1[a] if body2[a] == j else body2[a]
            c, s = abs(np.cos(angle[j])), abs(np.sin(angle[j]))
            height[k] = 2.0 * (c * half[j, 1] + s * half[j, 0])
            weight += g / inv_mass[j]
            force[k] = height[k] * max(load[a], weight)
            stiffness[k] = (4.0 if inv_mass[below] == 0.0 else 1.0) / (inv_inertia[j] + inv_inertia[below])
            j = below
        # Trial modes: joints first..last tilt by theta each, the chain above `last` rigid.
        above = np.zeros(length + 1)  # above[m]: sum of h_k F_k over joints k >= m
        for k in range(length - 1, -1, -1):
            above[k] = above[k + 1] + force[k]
        for first in range(length):
            lowered = 0.0
            den = 0.0
            for last in range(first, length):
                turns = last - first + 1
                lowered += force[last] * turns * turns
                den += stiffness[last]
                need = max(need, (lowered + turns * turns * above[last + 1]) / den)
    return need


@numba.njit(cache=True)
def joint_stretch_stiffness(body1, body2, p, inv_mass, h, stretch):
    """The joint stiffness omega^2 (1/s^2) that keeps the joints' springs, all together,
    stretched less than `stretch` under the loads of the last substep (length h): a joint
    carrying F stretches by F / (m omega^2) (m = 1 / (im1 + im2))."""
    total = 0.0
    for j in range(body1.shape[0]):
        total += np.hypot(p[j, 0], p[j, 1]) / h * (inv_mass[body1[j]] + inv_mass[body2[j]])
    return total / stretch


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
def update_separations(arb, stage, pos, angle):
    """Each contact's separation now, from how far its two anchor points moved since collide."""
    n = pos.shape[0]
    turn_c = np.empty(n)  # each body's rotation since the step began, as cos and sin
    turn_s = np.empty(n)
    for i in range(n):
        turn_c[i] = np.cos(angle[i] - stage.angle0[i])
        turn_s[i] = np.sin(angle[i] - stage.angle0[i])
    for a in range(arb.body1.shape[0]):
        b1 = arb.body1[a]
        b2 = arb.body2[a]
        c1, s1, c2, s2 = turn_c[b1], turn_s[b1], turn_c[b2], turn_s[b2]
        dx = (pos[b2, 0] - stage.pos0[b2, 0]) - (pos[b1, 0] - stage.pos0[b1, 0])
        dy = (pos[b2, 1] - stage.pos0[b2, 1]) - (pos[b1, 1] - stage.pos0[b1, 1])
        for c in range(arb.count[a]):
            r1x, r1y = arb.r1[a, c, 0], arb.r1[a, c, 1]
            r2x, r2y = arb.r2[a, c, 0], arb.r2[a, c, 1]
            # Anchor offset r2 - r1 with each lever arm turned by its body's rotation so far.
            ox = (c2 * r2x - s2 * r2y) - (c1 * r1x - s1 * r1y)
            oy = (s2 * r2x + c2 * r2y) - (s1 * r1x + c1 * r1y)
            stage.separation[a, c] = (dx + ox) * arb.normal[a, 0] + (dy + oy) * arb.normal[a, 1] \
                + stage.adjusted[a, c]


@numba.njit(cache=True)
def warm_start(arb, jt, bodies, arbiter_awake, joint_awake):
    """Apply every accumulated impulse (contacts and joints) at the start of a substep."""
    for a in range(arb.body1.shape[0]):
        if not arbiter_awake[a]:
            continue
        b1, b2 = arb.body1[a], arb.body2[a]
        nx, ny = arb.normal[a, 0], arb.normal[a, 1]
        for c in range(arb.count[a]):
            px = arb.pn[a, c] * nx + arb.pt[a, c] * ny
            py = arb.pn[a, c] * ny - arb.pt[a, c] * nx
            apply_impulse(bodies, b1, b2, px, py, arb.r1[a, c, 0], arb.r1[a, c, 1], arb.r2[a, c, 0], arb.r2[a, c, 1])
    for j in range(jt.body1.shape[0]):
        if joint_awake[j]:
            apply_impulse(bodies, jt.body1[j], jt.body2[j], jt.p[j, 0], jt.p[j, 1], jt.r1[j, 0], jt.r1[j, 1],
                          jt.r2[j, 0], jt.r2[j, 1])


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
def _speed(v1x, v1y, w1, v2x, v2y, w2, r1x, r1y, r2x, r2y, dx, dy):
    """Relative velocity at a contact (v2 + w2 x r2 - v1 - w1 x r1) along (dx, dy)."""
    return ((v2x - w2 * r2y) - (v1x - w1 * r1y)) * dx + ((v2y + w2 * r2x) - (v1y + w1 * r1x)) * dy


@numba.njit(inline="always")
def _block(p1, p2, e1, e2, k11, k12, k22, ms1, ms2):
    """Both normal impulses of a two-point arbiter at once: (solved, P1', P2').

    One point's soft update, P' = max(P - ms m (vn + b) - is P, 0), equals max(y, 0) with
    y = ms (P - m (vn + b)) (ms + is = 1): the rigid solution, scaled. For two points y uses the
    2x2 effective mass K, and the clamp becomes the mixed LCP P' >= 0, w = K (P' - y) >= 0,
    P'.w = 0, solved by trying which points push (both, only the first, only the second,
    neither). Not solved where K is ill-conditioned (the points are nearly one constraint).
    """
    det = k11 * k22 - k12 * k12
    if not k11 * k11 < MAX_CONDITION_NUMBER * det:
        return False, p1, p2
    y1 = ms1 * (p1 - (k22 * e1 - k12 * e2) / det)
    y2 = ms2 * (p2 - (-k12 * e1 + k11 * e2) / det)
    c1 = -(k11 * y1 + k12 * y2)
    c2 = -(k12 * y1 + k22 * y2)
    if y1 >= 0.0 and y2 >= 0.0:
        return True, y1, y2  # both points pushing
    x1 = -c1 / k11
    if x1 >= 0.0 and k12 * x1 + c2 >= 0.0:
        return True, x1, 0.0  # only the first
    x2 = -c2 / k22
    if x2 >= 0.0 and k12 * x2 + c1 >= 0.0:
        return True, 0.0, x2  # only the second
    if c1 >= 0.0 and c2 >= 0.0:
        return True, 0.0, 0.0  # neither
    return False, p1, p2


@numba.njit(cache=True)
def plain_contact_passes(arb, stage, vel, angvel, inv_mass, inv_inertia, use_bias, passes, block_solve,
                         solve_mask):
    """`passes` soft passes over the arbiters in solve_mask, in body-index order: each
    arbiter's normal impulses (together where it can), then its friction.

    Straight-line code over scalars: the two bodies' velocities stay in registers for the
    whole arbiter.
    """
    h, slop = stage.params[H], stage.params[SLOP]
    for _ in range(passes):
        for a in range(arb.body1.shape[0]):
            if not solve_mask[a]:
                continue
            max_push = stage.push[a]
            b1, b2 = arb.body1[a], arb.body2[a]
            im1, ii1, im2, ii2 = inv_mass[b1], inv_inertia[b1], inv_mass[b2], inv_inertia[b2]
            v1x, v1y, w1 = vel[b1, 0], vel[b1, 1], angvel[b1]
            v2x, v2y, w2 = vel[b2, 0], vel[b2, 1], angvel[b2]
            nx, ny = arb.normal[a, 0], arb.normal[a, 1]
            rate, scale_m, scale_i = stage.bias_rate[a], stage.mass_scale[a], stage.impulse_scale[a]
            r1ax, r1ay, r2ax, r2ay = arb.r1[a, 0, 0], arb.r1[a, 0, 1], arb.r2[a, 0, 0], arb.r2[a, 0, 1]
            deepest = stage.separation[a, 0]
            if arb.count[a] == 2:
                deepest = _min(deepest, stage.separation[a, 1])
            bias1, ms1, is1 = _coefficients(stage.separation[a, 0], deepest, use_bias, h, slop, max_push,
                                            rate, scale_m, scale_i)
            p1 = arb.pn[a, 0]
            e1 = _speed(v1x, v1y, w1, v2x, v2y, w2, r1ax, r1ay, r2ax, r2ay, nx, ny) + bias1
            two = arb.count[a] == 2
            done = False
            if two:
                r1bx, r1by, r2bx, r2by = arb.r1[a, 1, 0], arb.r1[a, 1, 1], arb.r2[a, 1, 0], arb.r2[a, 1, 1]
                bias2, ms2, is2 = _coefficients(stage.separation[a, 1], deepest, use_bias, h, slop, max_push,
                                                rate, scale_m, scale_i)
                p2 = arb.pn[a, 1]
                if block_solve:
                    rn1a = r1ax * ny - r1ay * nx
                    rn2a = r2ax * ny - r2ay * nx
                    rn1b = r1bx * ny - r1by * nx
                    rn2b = r2bx * ny - r2by * nx
                    k11 = im1 + im2 + ii1 * rn1a * rn1a + ii2 * rn2a * rn2a
                    k22 = im1 + im2 + ii1 * rn1b * rn1b + ii2 * rn2b * rn2b
                    k12 = im1 + im2 + ii1 * rn1a * rn1b + ii2 * rn2a * rn2b
                    e2 = _speed(v1x, v1y, w1, v2x, v2y, w2, r1bx, r1by, r2bx, r2by, nx, ny) + bias2
                    done, q1, q2 = _block(p1, p2, e1, e2, k11, k12, k22, ms1, ms2)
                    if done:
                        d1, d2 = q1 - p1, q2 - p2
                        v1x, v1y, w1, v2x, v2y, w2 = _push(v1x, v1y, w1, v2x, v2y, w2, im1, ii1, im2, ii2,
                                                           r1ax, r1ay, r2ax, r2ay, d1 * nx, d1 * ny)
                        v1x, v1y, w1, v2x, v2y, w2 = _push(v1x, v1y, w1, v2x, v2y, w2, im1, ii1, im2, ii2,
                                                           r1bx, r1by, r2bx, r2by, d2 * nx, d2 * ny)
                        arb.pn[a, 0], arb.pn[a, 1] = q1, q2
            if not done:
                # One point at a time: P' = max(P - ms m (vn + b) - is P, 0).
                q1 = _max(p1 - ms1 * arb.mass_n[a, 0] * e1 - is1 * p1, 0.0)
                d1 = q1 - p1
                v1x, v1y, w1, v2x, v2y, w2 = _push(v1x, v1y, w1, v2x, v2y, w2, im1, ii1, im2, ii2,
                                                   r1ax, r1ay, r2ax, r2ay, d1 * nx, d1 * ny)
                arb.pn[a, 0] = q1
                if two:
                    e2 = _speed(v1x, v1y, w1, v2x, v2y, w2, r1bx, r1by, r2bx, r2by, nx, ny) + bias2
                    q2 = _max(p2 - ms2 * arb.mass_n[a, 1] * e2 - is2 * p2, 0.0)
                    d2 = q2 - p2
                    v1x, v1y, w1, v2x, v2y, w2 = _push(v1x, v1y, w1, v2x, v2y, w2, im1, ii1, im2, ii2,
                                                       r1bx, r1by, r2bx, r2by, d2 * nx, d2 * ny)
                    arb.pn[a, 1] = q2
            # Friction, point by point, within the friction cone of the new normal impulse.
            tx, ty = ny, -nx
            mu = arb.friction[a]
            for c in range(arb.count[a]):
                r1x, r1y, r2x, r2y = arb.r1[a, c, 0], arb.r1[a, c, 1], arb.r2[a, c, 0], arb.r2[a, c, 1]
                vt = _speed(v1x, v1y, w1, v2x, v2y, w2, r1x, r1y, r2x, r2y, tx, ty)
                limit = mu * arb.pn[a, c]
                old = arb.pt[a, c]
                new = _max(-limit, _min(old - arb.mass_t[a, c] * vt, limit))
                arb.pt[a, c] = new
                d = new - old
                v1x, v1y, w1, v2x, v2y, w2 = _push(v1x, v1y, w1, v2x, v2y, w2, im1, ii1, im2, ii2,
                                                   r1x, r1y, r2x, r2y, d * tx, d * ty)
            vel[b1, 0], vel[b1, 1], angvel[b1] = v1x, v1y, w1
            vel[b2, 0], vel[b2, 1], angvel[b2] = v2x, v2y, w2


def adaptive_parameters(options, gravity, h):
    """Stage.adaptive from the scene's solver options: (on, minimum passes, tolerance factor,
    |g| h, relative tolerance); all zero, off, unless "adaptive" is set."""
    if not options.adaptive:
        return np.zeros(5)
    return np.array([1.0, options.adaptive_min_iterations, options.adaptive_tolerance_factor,
                     float(np.hypot(gravity[0], gravity[1])) * h, options.adaptive_relative_tolerance])


@numba.njit(cache=True)
def solve_contacts_kernel(arb, stage, bodies, use_bias, passes, block_solve, solve_mask):
    """plain_contact_passes, or with the scene's adaptive iterations (stage.adaptive): after the
    minimum, an arbiter whose last pass changed its impulses by less than its tolerance
    (engine/solvers/adaptive.py's, with a substep of gravity) sits the next passes out, unless
    an arbiter that had not converged moved one of its bodies in that pass. Returns (arbiter
    passes, arbiters frozen at the end)."""
    n = arb.body1.shape[0]
    settings = stage.adaptive
    min_passes = int(settings[1])
    if settings[0] == 0.0 or passes <= min_passes:
        plain_contact_passes(arb, stage, bodies.vel, bodies.angvel, bodies.inv_mass, bodies.inv_inertia, use_bias,
                             passes, block_solve, solve_mask)
        return passes * np.count_nonzero(solve_mask), 0
    factor, g_h, relative = settings[2], settings[3], settings[4]
    gravity_tol = gravity_tolerances(arb, bodies.inv_mass, factor, g_h)
    active = solve_mask.copy()
    touched = np.zeros(bodies.inv_mass.shape[0], np.bool_)
    arbiter_passes = 0
    for it in range(passes):
        pn0 = arb.pn.copy()
        pt0 = arb.pt.copy()
        plain_contact_passes(arb, stage, bodies.vel, bodies.angvel, bodies.inv_mass, bodies.inv_inertia, use_bias,
                             1, block_solve, active)
        arbiter_passes += np.count_nonzero(active)
        if it + 1 < min_passes or it + 1 == passes:
            continue
        touched[:] = False
        for a in range(n):
            if not active[a]:
                continue
            inc2 = 0.0
            p2 = 0.0
            for c in range(arb.count[a]):
                dn = arb.pn[a, c] - pn0[a, c]
                dt = arb.pt[a, c] - pt0[a, c]
                inc2 += dn * dn + dt * dt
                p2 += arb.pn[a, c] * arb.pn[a, c] + arb.pt[a, c] * arb.pt[a, c]
            if below_tolerance(inc2, p2, factor * relative, gravity_tol[a]):
                active[a] = False
            else:
                touched[arb.body1[a]] = bodies.inv_mass[arb.body1[a]] != 0.0
                touched[arb.body2[a]] = bodies.inv_mass[arb.body2[a]] != 0.0
        # A frozen arbiter whose body a solve that had not converged moved comes back.
        for a in range(n):
            if solve_mask[a] and not active[a] and (touched[arb.body1[a]] or touched[arb.body2[a]]):
                active[a] = True
    frozen = 0
    for a in range(n):
        frozen += solve_mask[a] and not active[a]
    return arbiter_passes, frozen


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
def substep_begin(arb, jt, stage, bodies, gx, gy, use_bias, passes, body_awake, arbiter_awake, joint_awake):
    """A substep's stages before its contact solve: forces, joints prepared, warm start, joints.

    Every substep loop (this method's and the learner's) runs substep_begin -> its contact
    solve -> substep_end, so the stages around the contacts live in one place.
    """
    h = stage.params[H]
    integrate_forces(bodies, h, gx, gy, body_awake)
    prepare_joints(jt, bodies.angle)
    warm_start(arb, jt, bodies, arbiter_awake, joint_awake)
    solve_joints_kernel(jt, bodies, stage.joint_soft, use_bias, passes, joint_awake)


@numba.njit(cache=True)
def substep_end(arb, jt, stage, bodies, relax_passes, block_solve, arbiter_awake, joint_awake):
    """A substep's stages after its contact solve: integrate, then relax joints and contacts.
    Returns the relax solve's (arbiter passes, arbiters frozen)."""
    integrate_velocities(bodies, stage.params[H])
    solve_joints_kernel(jt, bodies, stage.joint_soft, False, relax_passes, joint_awake)
    update_separations(arb, stage, bodies.pos, bodies.angle)
    return solve_contacts_kernel(arb, stage, bodies, False, relax_passes, block_solve, arbiter_awake)


@numba.njit(cache=True, nogil=True)
def run_substeps(arb, jt, stage, pos, angle, vel, angvel, inv_mass, inv_inertia, gx, gy,
                 substeps, use_bias, passes, relax_passes, block_solve, body_awake, arbiter_awake,
                 joint_awake):
    """The whole substep loop in one kernel, for the analytic solve (no Python between stages).

    Stage for stage the same as SoftStepMethod._substep_loop, which calls a replaceable solver.
    Returns the contact solves' (arbiter passes, arbiters frozen), summed over the step.
    """
    bodies = Bodies(pos, angle, vel, angvel, inv_mass, inv_inertia)
    total_passes = 0
    total_frozen = 0
    for _ in range(substeps):
        substep_begin(arb, jt, stage, bodies, gx, gy, use_bias, passes, body_awake, arbiter_awake, joint_awake)
        # Separations are current: positions last moved before the previous substep's relax.
        solved, frozen = solve_contacts_kernel(arb, stage, bodies, use_bias, passes, block_solve, arbiter_awake)
        relaxed, relax_frozen = substep_end(arb, jt, stage, bodies, relax_passes, block_solve, arbiter_awake,
                                            joint_awake)
        total_passes += solved + relaxed
        total_frozen += frozen + relax_frozen
    return total_passes, total_frozen


# ------------------------------------------------------------------ method and solver


def solve_contacts(world, solve_mask=None):
    """The analytic biased soft solve of the current substep over the arbiters in solve_mask
    (default: every awake arbiter; a sleeping one must never be solved)."""
    method = world.method
    if solve_mask is None:
        solve_mask = world.arbiter_awake
    return solve_contacts_kernel(world.arbiters, method.stage, world.bodies, method.use_bias, method.passes,
                                 method.block_solve, solve_mask)


class SoftStepSolver:
    """The analytic contact solve of one soft-step substep (biased, soft, block-solved)."""

    name = "analytic"

    def solve(self, world):
        solve_contacts(world)
        return None

    def run_substeps(self, world, relax_passes):
        """The step's substep loop with this solve, in one kernel call."""
        passes, frozen = run_substeps(*world.method.loop_args(world, relax_passes))
        return world.method.adaptive_stats(passes, frozen)


class SoftStepMethod:
    """The `soft-step` method after collide: prepare, then the substep loop."""

    name = "soft-step"

    def __init__(self, scene):
        self.options = options = scene.solver
        self.dt = scene.dt
        self.block_solve = options.block_solve
        self.use_bias = scene.position_correction
        self.max_substeps = max(options.substeps, options.max_substeps)
        self.need = 0.0  # the contact stiffness the stacks need (omega^2), fading (_choose_substeps)
        self._set_substeps(options.substeps)
        self.stage = None  # this step's Stage, built after collide
        self.substep = 0   # index of the substep being solved
        self.passes = options.iterations
        self.joint_mass_ratio = _joint_mass_ratio(scene)

    def _contact_hertz(self, substeps):
        """The contact spring's frequency at `substeps`: Box2D v3 keeps it at most a quarter
        of the substep rate."""
        rate = 0.25 * substeps / self.dt
        hertz = self.options.contact_hertz
        return rate if hertz is None else min(hertz, rate)

    def _set_substeps(self, substeps):
        """The substep count and everything that follows from it (h, the soft coefficients)."""
        options = self.options
        self.substeps = substeps
        self.h = self.dt / substeps
        hertz = self._contact_hertz(substeps)
        zeta = options.contact_damping_ratio
        # Contacts against static bodies are twice as stiff (Box2D v3).
        self.contact_soft = np.array(soft_coefficients(hertz, zeta, self.h))
        self.static_soft = np.array(soft_coefficients(2.0 * hertz, zeta, self.h))
        joint_hertz = 2.0 * hertz if options.joint_hertz is None else options.joint_hertz
        self.joint_soft = np.array(soft_coefficients(joint_hertz, options.joint_damping_ratio, self.h))
        self.params = np.array([self.h, options.max_push_speed, options.linear_slop])

    def _choose_substeps(self, world):
        """The fewest substeps from `substeps` to `max_substeps` whose contact springs hold this
        step's stacks (required_stiffness, from last step's impulses); warm-start impulses are
        rescaled to the new substep length."""
        if self.max_substeps == self.options.substeps:
            return
        arb = world.arbiters
        need = STIFFNESS_SAFETY * required_stiffness(
            arb.body1, arb.body2, arb.count, arb.normal, arb.pn, world.half, world.angle, world.inv_mass,
            world.inv_inertia, self.h, float(np.hypot(*world.gravity)), SAG_FRACTION)
        if self.options.joint_hertz is None and world.joints.body1.shape[0]:
            # Joints are twice as stiff as contacts: omega^2 four times.
            jt = world.joints
            need = max(need, 0.25 * joint_stretch_stiffness(jt.body1, jt.body2, jt.p, world.inv_mass, self.h,
                                                            JOINT_STRETCH))
        # A need fades over seconds, so a stack's substeps do not flicker with its impulses.
        need = self.need = max(need, NEED_DECAY * self.need)
        substeps = self.options.substeps
        while substeps < self.max_substeps and (2.0 * math.pi * self._contact_hertz(substeps)) ** 2 < need:
            substeps += 1
        if substeps != self.substeps:
            scale = self.substeps / substeps  # impulses per substep scale with its length
            arb.pn[:] *= scale
            arb.pt[:] *= scale
            world.joints.p[:] *= scale
            self._set_substeps(substeps)

    def default_solver(self):
        return SoftStepSolver()

    def reset(self, world):
        self.stage = None
        self.need = 0.0
        self._set_substeps(self.options.substeps)

    def contact_margins(self, world):
        """Half the speculative distance per body, plus (speed_margin) its reach in one step."""
        reach_dt = world.dt if self.options.speed_margin else 0.0
        return speculative_margins(world.vel, world.angvel, world.half, world.inv_mass,
                                   0.5 * self.options.speculative_distance, reach_dt,
                                   float(np.hypot(*world.gravity)) * world.dt)

    def advance(self, world):
        arb = world.arbiters
        n_arb = arb.body1.shape[0]
        if not world.warm_starting:
            world.joints.p[:] = 0.0
        self._choose_substeps(world)
        self.stage = Stage(
            world.pos.copy(), world.angle.copy(), np.zeros((n_arb, 2)), np.zeros((n_arb, 2)),
            np.zeros(n_arb), np.zeros(n_arb), np.zeros(n_arb), self.params, self.joint_soft,
            adaptive_parameters(self.options, world.gravity, self.h), np.empty(n_arb),
        )
        island_push_limits(arb.body1, arb.body2, world.inv_mass, self.params[MAX_PUSH], self.stage.push)
        worst_ratio, capped = prepare_contacts(arb, self.stage, world.pos, world.inv_mass,
                                       world.inv_inertia, self.contact_soft, self.static_soft)
        heavy = max(worst_ratio, self.joint_mass_ratio) >= self.options.heavy_mass_ratio
        self.passes = self.options.iterations + (self.options.heavy_iterations if heavy else 0)
        relax_passes = self.options.relax_iterations + (
            self.options.heavy_relax_iterations if heavy else 0)
        if self.use_bias and capped:
            self.passes += self.options.recovery_iterations
            relax_passes += self.options.recovery_relax_iterations
        # A SubstepSolver (the method's own, the learner's) runs the whole loop in one call;
        # any other solver is called per substep.
        if isinstance(world.solver, SubstepSolver):
            stats = world.solver.run_substeps(world, relax_passes)
        else:
            stats = self._substep_loop(world, relax_passes)
        if self.options.sweep:
            sweep_fast_bodies(self.stage.pos0, self.stage.angle0, world.pos, world.angle, world.half,
                              world.inv_mass, arb.body1, arb.body2, arb.count)
        return stats

    def loop_args(self, world, relax_passes):
        """run_substeps' arguments for this step (the learner's substep kernels start with the same)."""
        return (world.arbiters, world.joints, self.stage, *world.bodies, world.gravity[0], world.gravity[1],
                self.substeps, self.use_bias, self.passes, relax_passes, self.block_solve, _body_awake(world),
                world.arbiter_awake, world.joint_awake)

    def adaptive_stats(self, passes, frozen):
        """With adaptive iterations, a step reports its contact solves' work (every substep's
        biased and relax solves): arbiter passes, and arbiters frozen at the end of each solve,
        summed; None without (the plain method reports nothing)."""
        if not self.options.adaptive:
            return None
        return {"arbiter_passes": int(passes), "frozen": int(frozen)}

    def _substep_loop(self, world, relax_passes):
        """run_substeps stage for stage, with the contact solve left to world.solver."""
        arb, jt, stage = world.arbiters, world.joints, self.stage
        body_awake, arbiter_awake, joint_awake = _body_awake(world), world.arbiter_awake, world.joint_awake
        totals = {}
        for substep in range(self.substeps):
            self.substep = substep
            substep_begin(arb, jt, stage, world.bodies, world.gravity[0], world.gravity[1], self.use_bias,
                          self.passes, body_awake, arbiter_awake, joint_awake)
            _add_stats(totals, world.solver.solve(world))
            substep_end(arb, jt, stage, world.bodies, relax_passes, self.block_solve, arbiter_awake, joint_awake)
        return totals

    # ------------------------------------------------------------ carried state (engine/carried.py)

    def carried_state(self):
        """What the next step reads of this method: the stiffness its stacks need (fading over
        seconds) and the substeps it chose from it."""
        return {"need": np.float64(self.need), "substeps": np.int64(self.substeps)}

    def restore_carried_state(self, state):
        """Put back carried_state's values, each checked first (SnapshotError names the key)."""
        carried_keys(state, ("need", "substeps"))
        need = float(carried_value(state, "need", np.float64, (), minimum=0.0))
        substeps = int(carried_value(state, "substeps", np.int64, (), minimum=self.options.substeps,
                                     maximum=self.max_substeps))
        self.need = need
        if substeps != self.substeps:
            self._set_substeps(substeps)
        self.stage = None


def _body_awake(world):
    """Per-body mask of the bodies this step moves (every body unless the scene sleeps)."""
    if world.sleep is None:
        return np.ones(world.n_bodies, dtype=np.bool_)
    return world.sleep.awake


def _add_stats(totals, stats):
    """Sum a substep's statistics into the step's: numbers add, and so do counts in a dict
    (deferral reasons); anything else is the last substep's."""
    for key, value in (stats or {}).items():
        if isinstance(value, (int, float)) and not isinstance(value, bool) and key in totals:
            totals[key] += value
        elif isinstance(value, dict) and isinstance(totals.get(key), dict):
            _add_stats(totals[key], value)
        else:
            totals[key] = dict(value) if isinstance(value, dict) else value


def _joint_mass_ratio(scene):
    """The largest mass ratio between two dynamic bodies a joint connects (1 if none)."""
    masses = np.array([b.mass if b.mass is not None else np.nan for b in scene.bodies])
    if not scene.joints:
        return 1.0
    m1 = masses[[j.body1 for j in scene.joints]]
    m2 = masses[[j.body2 for j in scene.joints]]
    ratio = np.maximum(m1, m2) / np.minimum(m1, m2)
    ratio = ratio[np.isfinite(ratio)]
    return float(ratio.max()) if ratio.size else 1.0
