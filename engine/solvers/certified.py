"""The certified contact solve: accelerated passes until every arbiter meets the certificate
(docs/DESIGN.md, the certified solve).

An arbiter is certified when one more solve of it, alone, from the current state would move its
accumulated impulses by less than `CERTIFICATE` x METRICS.md's absolute tolerance part,
0.01 m_eff |g| dt. The passes are box2d-lite's own lane passes (`box2d_lite.lane_pass`), each
followed by a nonsmooth nonlinear conjugate gradient step (NNCG, Silcowitz, Niebe and Erleben
2010): the impulses move on by beta times the last direction, beta = |g_k|^2 / |g_(k-1)|^2 of
the passes' increments g, restarting when beta > 1, clamped to the friction cone and applied to
the velocities as the warm start applies impulses. On the seed paper's scenes it certifies in
2-4 times fewer passes than the plain passes (docs/notes/2026-12-25-certified-solve.md).
"""
import numba
import numpy as np

from engine.joints import apply_joint_impulse
from engine.solvers.box2d_lite import (BIAS, CERTIFIED_MODE, IM1, II1, IM2, II2, LANES, MU, NX, NY, POINT_ROW, PN0,
                                       PN1, PT0, PT1, R1X, R1Y, R2X, R2Y, V1X, V1Y, V2X, V2Y, W1, W2,
                                       apply_pair, lane_pass, lane_scratch, load_pair, max_of, min_of, point_impulses,
                                       scheduled_lanes, solve_group, store_pair, unpack_impulses)
from engine.tolerance import tolerance

# The certificate, in units of METRICS.md's absolute part (0.01 m_eff |g| dt); the hybrid's too.
# It is tighter than what 10 plain passes leave in a settling pyramid, so a resting pyramid stays at
# rest (docs/notes/2026-12-17-certificate.md).
CERTIFICATE = 1.0
# Where gravity is zero the certificate still needs a scale: |g| dt is taken as at least this
# acceleration (m/s^2) times dt.
MIN_GRAVITY = 1.0
DEFAULT_MAX_PASSES = 1000


@numba.njit(cache=True)
def certificate_scale(gx, gy, dt):
    """|g| dt for the certificate (at least MIN_GRAVITY dt)."""
    return max_of(np.sqrt(gx * gx + gy * gy), MIN_GRAVITY) * dt


@numba.njit(cache=True)
def residuals(arb, mask, bodies):
    """(A,) the certificate's measure: how far one more solve of each masked arbiter, alone, from
    the current state would move its accumulated impulses (the norm over its slots). Nothing
    is written; arbiters outside the mask get 0."""
    n = arb.body1.shape[0]
    out = np.zeros(n)
    for a in range(n):
        if not mask[a]:
            continue
        b1, b2 = np.uint64(arb.body1[a]), np.uint64(arb.body2[a])
        im1, ii1, im2, ii2 = bodies.inv_mass[b1], bodies.inv_inertia[b1], bodies.inv_mass[b2], bodies.inv_inertia[b2]
        v = load_pair(bodies.vel, bodies.angvel, b1, b2)
        change2 = 0.0
        for c in range(arb.count[a]):
            pn, pt = arb.pn[a, c], arb.pt[a, c]
            got = point_impulses(v[0], v[1], v[2], v[3], v[4], v[5], im1, ii1, im2, ii2,
                                 arb.normal[a, 0], arb.normal[a, 1], arb.r1[a, c, 0], arb.r1[a, c, 1],
                                 arb.r2[a, c, 0], arb.r2[a, c, 1], arb.mass_n[a, c], arb.mass_t[a, c],
                                 arb.bias[a, c], pn, pt, arb.friction[a], True)
            v = got[:6]
            dn = got[6] - pn
            dt = got[7] - pt
            change2 += dn * dn + dt * dt
        out[a] = np.sqrt(change2)
    return out


@numba.njit(cache=True)
def certificate_limits(arb, inv_mass, g_dt, certificate):
    """(A,) the certificate's tolerance: `certificate` x METRICS.md's absolute part per arbiter."""
    n = arb.body1.shape[0]
    out = np.empty(n)
    for a in range(n):
        out[a] = certificate * tolerance(0.0, 1.0 / (inv_mass[arb.body1[a]] + inv_mass[arb.body2[a]]), g_dt)
    return out


@numba.njit(cache=True)
def lane_limits(members, limit):
    """(G, LANES) each lane's certificate tolerance (`limit` per arbiter), infinite for an empty
    lane: it never fails."""
    out = np.full(members.shape, np.inf)
    for g in range(members.shape[0]):
        for l in range(LANES):
            if members[g, l] >= 0:
                out[g, l] = limit[members[g, l]]
    return out


@numba.njit(cache=True)
def lane_uncertified(members, pairs, consts, impulses, vel, angvel, limits):
    """How many scheduled arbiters fail the certificate in the current state: one more solve of
    each lane, alone, without storing anything (`residuals`, four lanes at a time)."""
    lanes = lane_scratch()
    failed = 0
    for g in range(members.shape[0]):
        solve_group(lanes, pairs[g], consts[g], impulses[g], vel, angvel, True)
        for l in range(LANES):
            change2 = 0.0
            for r in range(4):
                d = lanes[r * LANES + l] - impulses[g, r * LANES + l]
                change2 += d * d
            lim = limits[g, l]
            failed += change2 >= lim * lim
    return failed


@numba.njit(inline="always")
def _cone(pn, pt, mu):
    pn = max_of(pn, 0.0)
    return pn, max_of(-mu * pn, min_of(pt, mu * pn))


@numba.njit(inline="always")
def _momentum_point(q, l, row, imp, direction, c, beta, v):
    """One contact point of lane l: its impulses moved by beta times its direction, clamped to the
    cone, and the change applied to the lane's velocities v; returns (velocities, pn, pt)."""
    kn, kt = (2 * c) * LANES + l, (2 * c + 1) * LANES + l
    pn0, pt0 = imp[kn], imp[kt]
    pn, pt = _cone(pn0 + beta * direction[kn], pt0 + beta * direction[kt], q[MU * LANES + l])
    dn, dt = pn - pn0, pt - pt0
    nx, ny = q[NX * LANES + l], q[NY * LANES + l]
    px, py = dn * nx + dt * ny, dn * ny - dt * nx
    return apply_pair(v[0], v[1], v[2], v[3], v[4], v[5], q[IM1 * LANES + l], q[II1 * LANES + l],
                      q[IM2 * LANES + l], q[II2 * LANES + l], q[(row + R1X) * LANES + l], q[(row + R1Y) * LANES + l],
                      q[(row + R2X) * LANES + l], q[(row + R2Y) * LANES + l], px, py), pn, pt


@numba.njit(cache=True)
def nncg_step(members, pairs, consts, impulses, direction, vel, angvel, beta):
    """impulses <- cone(impulses + beta * direction) lane by lane, each lane's change applied to
    its bodies' velocities (as apply_impulses does); direction <- beta * direction. Lanes as in
    box2d_lite.lane_pass: the results of a group go to a stack scratch first, both points always
    computed (an unused point's impulses, direction and lever arms are zero: it changes nothing)."""
    lanes = lane_scratch()
    for g in range(members.shape[0]):
        q, imp, d, bodies = consts[g], impulses[g], direction[g], pairs[g]
        for l in range(LANES):
            v = load_pair(vel, angvel, bodies[l], bodies[LANES + l])
            v, pn0, pt0 = _momentum_point(q, l, POINT_ROW, imp, d, 0, beta, v)
            v, pn1, pt1 = _momentum_point(q, l, POINT_ROW + BIAS + 1, imp, d, 1, beta, v)
            lanes[PN0 * LANES + l], lanes[PT0 * LANES + l] = pn0, pt0
            lanes[PN1 * LANES + l], lanes[PT1 * LANES + l] = pn1, pt1
            lanes[V1X * LANES + l], lanes[V1Y * LANES + l], lanes[W1 * LANES + l] = v[0], v[1], v[2]
            lanes[V2X * LANES + l], lanes[V2Y * LANES + l], lanes[W2 * LANES + l] = v[3], v[4], v[5]
        for r in range((PT1 + 1) * LANES):
            imp[r] = lanes[r]
            d[r] *= beta
        for l in range(LANES):
            if members[g, l] >= 0:
                store_pair(vel, angvel, bodies[l], bodies[LANES + l],
                           (lanes[V1X * LANES + l], lanes[V1Y * LANES + l], lanes[W1 * LANES + l],
                            lanes[V2X * LANES + l], lanes[V2Y * LANES + l], lanes[W2 * LANES + l]))


@numba.njit(inline="always")
def _increments(impulses, previous, limit2):
    """A pass's increments, into `previous` (which held the impulses before it): their squared
    norm over every lane (for beta), and how many lanes moved by their tolerance or more (while
    any did, the state cannot be certified yet)."""
    step2 = 0.0
    moved = 0
    for g in range(impulses.shape[0]):
        for l in range(LANES):
            d0 = impulses[g, l] - previous[g, l]
            d1 = impulses[g, LANES + l] - previous[g, LANES + l]
            d2 = impulses[g, 2 * LANES + l] - previous[g, 2 * LANES + l]
            d3 = impulses[g, 3 * LANES + l] - previous[g, 3 * LANES + l]
            previous[g, l], previous[g, LANES + l] = d0, d1
            previous[g, 2 * LANES + l], previous[g, 3 * LANES + l] = d2, d3
            lane2 = d0 * d0 + d1 * d1 + d2 * d2 + d3 * d3
            step2 += lane2
            moved += lane2 >= limit2[g, l]
    return step2, moved


@numba.njit(cache=True)
def certified_passes(arb, jt, bodies, solve_mask, joint_mask, g_dt, max_passes, min_passes=0,
                     certificate=CERTIFICATE):
    """Accelerated passes over the arbiters in solve_mask and the joints in joint_mask until every
    such arbiter is certified (after at least `min_passes`), or `max_passes` passes.
    Returns (passes, arbiters left uncertified). Arbiters outside the mask keep their impulses.

    Each pass is box2d-lite's lane pass, then the NNCG step; the certificate is checked exactly
    (lane_uncertified) before the first pass and whenever a pass moved no arbiter by its
    tolerance or more, and once more at the cap.
    """
    lanes = scheduled_lanes(arb, bodies, solve_mask)
    members, pairs, consts, impulses = lanes
    limits = lane_limits(members, certificate_limits(arb, bodies.inv_mass, g_dt, certificate))
    limit2 = limits * limits
    vel, angvel = bodies.vel, bodies.angvel
    n_joints = jt.body1.shape[0]
    previous = np.empty_like(impulses)
    direction = np.zeros_like(impulses)
    last2 = 0.0
    passes = 0
    uncertified = -1
    if min_passes == 0:
        uncertified = lane_uncertified(members, pairs, consts, impulses, vel, angvel, limits)
    while uncertified != 0 and passes < max_passes:
        previous[:] = impulses
        lane_pass(members, pairs, consts, impulses, vel, angvel, True)
        for j in range(n_joints):
            if joint_mask[j]:
                apply_joint_impulse(jt, j, bodies)
        passes += 1
        step2, moved = _increments(impulses, previous, limit2)
        beta = step2 / last2 if last2 > 0.0 else 0.0
        last2 = step2
        if beta > 1.0:
            direction[:] = 0.0  # restart: the increments grew
        else:
            if beta > 0.0:
                nncg_step(members, pairs, consts, impulses, direction, vel, angvel, beta)
            direction += previous  # beta times the last direction, plus this pass's increment
        if passes >= min_passes and (moved == 0 or passes == max_passes):
            uncertified = lane_uncertified(members, pairs, consts, impulses, vel, angvel, limits)
    if uncertified < 0:
        uncertified = lane_uncertified(members, pairs, consts, impulses, vel, angvel, limits)
    unpack_impulses(members, impulses, arb)
    return passes, uncertified


class CertifiedSolver:
    """The analytic solve of a scene with `"certify": true`: certified passes, at most
    `max_passes` a step (the scene's `max_iterations`). A scene with joints gives them at least
    its `iterations` passes (the certificate covers contacts only). Steps report `passes` and
    `uncertified` (arbiters left uncertified at the cap)."""

    name = "analytic"

    def __init__(self, max_passes=DEFAULT_MAX_PASSES):
        self.max_passes = int(max_passes)

    def pass_plan(self, world, done=0):
        """passes.masked_passes' plan for this solver in `world`, after `done` passes run elsewhere
        (a learned solver's cheap passes)."""
        min_passes = max(0, world.iterations - done) if world.joints.body1.shape[0] else 0
        return (CERTIFIED_MODE, min_passes, CERTIFICATE, float(certificate_scale(*world.gravity.tolist(), world.dt)),
                1, False, 0.0)

    def solve(self, world):
        _, min_passes, certificate, g_dt = self.pass_plan(world)[:4]
        if not world.joint_awake.any():
            min_passes = 0
        passes, uncertified = certified_passes(world.arbiters, world.joints, world.bodies, world.arbiter_awake,
                                               world.joint_awake, g_dt, self.max_passes, min_passes, certificate)
        return self.stats(world.arbiter_count, passes, uncertified)

    def whole_step(self, world, method):
        """The step in one kernel call (Box2DLiteMethod.plain_step), with these passes."""
        n, _, _, passes, uncertified = method.plain_step(world, self.max_passes, self.pass_plan(world))
        return self.stats(n, passes, uncertified)

    @staticmethod
    def stats(n_arbiters, passes, uncertified):
        return {"arbiters": int(n_arbiters), "passes": int(passes), "uncertified": int(uncertified)}
