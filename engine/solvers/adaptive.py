"""Adaptive iterations: sequential impulses that stop iterating an arbiter once it has converged
(docs/DESIGN.md, adaptive iterations)."""
import numba
import numpy as np

from engine.joints import apply_joint_impulse
from engine.options import WorkOptions
# The plain passes' lane schedule and group solve, so both share one arithmetic and one order.
from engine.solvers.box2d_lite import (ADAPTIVE_MODE, IM1, IM2, LANES, PN0, PN1, PT0, PT1, V1X, V1Y, V2X, V2Y, W1, W2,
                                       solve_group, iterate, lane_scratch, scheduled_lanes, store_pair,
                                       unpack_impulses)
from engine.tolerance import ABSOLUTE, RELATIVE

DEFAULTS = WorkOptions()  # the scene's defaults (engine/options.py) are the solver's
# The prototype's "convergence freeze" (LEARNING-NOTES.md), as AdaptiveSolver keywords.
PROTOTYPE = {"min_iterations": 2, "tolerance_factor": 0.1, "relative_tolerance": RELATIVE}


@numba.njit(inline="always")
def below_tolerance(inc2, p2, relative_tol, gravity_tol):
    """Is an increment (squared norm inc2) below the tolerance of an impulse (squared norm p2)?

    Scalars only: an inlined helper taking arrays, with branches, would keep numba's reference
    counting of those arrays (and of every array of the arbiter store) in the hot loop."""
    tol = relative_tol * np.sqrt(p2) + gravity_tol
    return inc2 < tol * tol


@numba.njit(inline="always")
def gravity_tolerance(im, tolerance_factor, gravity_impulse):
    """An arbiter's absolute tolerance: tolerance_factor x ABSOLUTE of `gravity_impulse` (|g|
    times the step, or a soft-step substep) on its effective mass (im: its two bodies' inverse
    masses summed); 0 between static bodies."""
    return tolerance_factor * ABSOLUTE * gravity_impulse / im if im > 0.0 else 0.0


@numba.njit(cache=True)
def lane_tolerances(members, pairs, consts, inv_mass, tolerance_factor, gravity_dt, n_bodies):
    """Per lane of scheduled_lanes' groups: its arbiter's absolute tolerance (gravity_tolerance,
    from the inverse masses in its constants) and its square, and the two bodies whose touches
    make it stale, a static body (or an empty lane's) as the slot n_bodies, which no solve
    writes."""
    n_groups = members.shape[0]
    tol = np.zeros((n_groups, LANES))
    tol2 = np.zeros((n_groups, LANES))
    moved = np.full((n_groups, 2 * LANES), n_bodies, np.uint64)
    for g in range(n_groups):
        for l in range(LANES):
            if members[g, l] < 0:
                continue
            tol[g, l] = gravity_tolerance(consts[g, IM1 * LANES + l] + consts[g, IM2 * LANES + l], tolerance_factor,
                                          gravity_dt)
            tol2[g, l] = tol[g, l] * tol[g, l]
            for k in (l, LANES + l):
                b = np.uint64(pairs[g, k])
                if inv_mass[b] != 0.0:
                    moved[g, k] = b
    return tol, tol2, moved


@numba.njit(cache=True)
def iterate_adaptive(arb, jt, bodies, min_iterations, max_iterations, tolerance_factor, gravity_dt, solve_mask,
                     joint_mask, check_every=1, rejoin=True, relative_tolerance=RELATIVE):
    """Up to `max_iterations` passes over the arbiters in solve_mask that have not converged, and
    every pass over the joints in joint_mask; arbiters outside solve_mask (accepted predictions, a
    sleeping island) are left alone. Returns (arbiter passes, arbiters frozen at the end, passes run).

    The passes are box2d-lite's lane passes (scheduled_lanes' groups, level by level): a frozen
    arbiter's lane is solved with its group and not stored, and a group whose lanes are all
    frozen is skipped."""
    vel, angvel, inv_mass = bodies.vel, bodies.angvel, bodies.inv_mass
    n_bodies = vel.shape[0]
    n_joint = jt.body1.shape[0]
    members, pairs, consts, impulses = scheduled_lanes(arb, bodies, solve_mask)
    n_groups = members.shape[0]
    tol, tol2, moved = lane_tolerances(members, pairs, consts, inv_mass, tolerance_factor, gravity_dt, n_bodies)
    relative_tol = tolerance_factor * relative_tolerance
    # Solves are ordered by (pass, group), and a group's lanes share no dynamic body.
    # frozen_at[g, l]: when lane l froze (-1: still iterating); touched[b]: the last solve that
    # had not converged and moved body b.
    frozen_at = np.full((n_groups, LANES), -1, np.int64)
    touched = np.full(n_bodies + 1, -1, np.int64)
    active = np.zeros((n_groups, LANES), np.bool_)
    group_active = np.zeros(n_groups, np.bool_)
    lanes = lane_scratch()
    arbiter_passes = 0
    frozen = 0
    passes = 0
    judge = True
    n_todo = 0
    for it in range(max_iterations):
        # This pass's lanes: the unfrozen, and (with rejoin) the frozen whose bodies were touched
        # after they froze. After an unjudged pass nothing froze or went stale (check_every > 1),
        # so the lanes stand.
        if judge:
            n_todo = 0
            for g in range(n_groups):
                any_lane = False
                for l in range(LANES):
                    # Branch-free: whether a lane is frozen or stale is data.
                    at = frozen_at[g, l]
                    stale = (touched[moved[g, l]] > at) | (touched[moved[g, LANES + l]] > at)
                    take = (members[g, l] >= 0) & ((at < 0) | (rejoin & stale))
                    frozen -= take & (at >= 0)
                    frozen_at[g, l] = -1 if take else at
                    active[g, l] = take
                    n_todo += take
                    any_lane |= take
                group_active[g] = any_lane
        if n_todo == 0 and n_joint == 0:
            break
        passes += 1
        arbiter_passes += n_todo
        # Judged from the minimum on, every check_every passes; after the last it would not matter.
        judge = it + 1 >= min_iterations and it + 1 < max_iterations \
            and (it + 1 - min_iterations) % check_every == 0
        for g in range(n_groups):
            if not group_active[g]:
                continue
            imp = impulses[g]
            solve_group(lanes, pairs[g], consts[g], imp, vel, angvel, True)
            seq = it * n_groups + g
            for l in range(LANES):
                if not active[g, l]:
                    continue
                if judge:
                    dn0 = lanes[PN0 * LANES + l] - imp[PN0 * LANES + l]
                    dt0 = lanes[PT0 * LANES + l] - imp[PT0 * LANES + l]
                    dn1 = lanes[PN1 * LANES + l] - imp[PN1 * LANES + l]
                    dt1 = lanes[PT1 * LANES + l] - imp[PT1 * LANES + l]
                    inc2 = (0.0 + (dn0 * dn0 + dt0 * dt0)) + (dn1 * dn1 + dt1 * dt1)
                    if relative_tol == 0.0:
                        # below_tolerance without the impulse's norm, which a zero factor ignores.
                        converged = inc2 < tol2[g, l]
                    else:
                        pn0, pt0 = lanes[PN0 * LANES + l], lanes[PT0 * LANES + l]
                        pn1, pt1 = lanes[PN1 * LANES + l], lanes[PT1 * LANES + l]
                        p2 = (0.0 + (pn0 * pn0 + pt0 * pt0)) + (pn1 * pn1 + pt1 * pt1)
                        converged = below_tolerance(inc2, p2, relative_tol, tol[g, l])
                    if converged:
                        frozen_at[g, l] = seq
                        frozen += 1
                    else:
                        touched[np.uint64(pairs[g, l])] = seq
                        touched[np.uint64(pairs[g, LANES + l])] = seq
                for r in range(PT1 + 1):
                    imp[r * LANES + l] = lanes[r * LANES + l]
                store_pair(vel, angvel, pairs[g, l], pairs[g, LANES + l],
                           (lanes[V1X * LANES + l], lanes[V1Y * LANES + l], lanes[W1 * LANES + l],
                            lanes[V2X * LANES + l], lanes[V2Y * LANES + l], lanes[W2 * LANES + l]))
        for j in range(n_joint):
            if joint_mask[j]:
                apply_joint_impulse(jt, j, bodies)
    unpack_impulses(members, impulses, arb)
    return arbiter_passes, frozen, passes


def _check_number(value, name):
    if isinstance(value, bool) or not isinstance(value, (int, float)) or not np.isfinite(value) or value < 0:
        raise ValueError(f"{name}: must be a finite number >= 0, got {value!r}")
    return float(value)


def _check_count(value, name, minimum):
    if isinstance(value, bool) or not isinstance(value, (int, np.integer)) or value < minimum:
        raise ValueError(f"{name}: must be an integer of at least {minimum}, got {value!r}")
    return int(value)


class AdaptiveSolver:
    """The analytic solve with adaptive iterations; a configuration for speed-against-error.

    `max_iterations=None` uses the scene's iteration count; `check_every`: judge convergence
    on every k-th pass after the minimum; `rejoin=False`: a frozen arbiter stays frozen for the
    rest of the step (cheaper passes, less accurate impulses). Steps return statistics:
    `arbiters` (this step's), `asleep` (left alone: in a sleeping island), `iterated` (given at
    least one pass), `frozen` (stopped before the maximum), `arbiter_passes` and
    `iteration_equivalents` (passes per iterated arbiter; the plain method's is `iterations`).
    """

    name = "analytic"

    def __init__(self, min_iterations=DEFAULTS.adaptive_min_iterations, max_iterations=None,
                 tolerance_factor=DEFAULTS.adaptive_tolerance_factor, check_every=1, rejoin=True,
                 relative_tolerance=DEFAULTS.adaptive_relative_tolerance):
        self.check_every = _check_count(check_every, "check_every", 1)
        if not isinstance(rejoin, (bool, np.bool_)):
            raise ValueError(f"rejoin: must be True or False, got {rejoin!r}")
        self.rejoin = bool(rejoin)
        self.min_iterations = _check_count(min_iterations, "min_iterations", 1)
        self.max_iterations = None if max_iterations is None else _check_count(max_iterations, "max_iterations", 0)
        self.tolerance_factor = _check_number(tolerance_factor, "tolerance_factor")
        self.relative_tolerance = _check_number(relative_tolerance, "relative_tolerance")
        self._plan_key = self._plan = None  # pass_plan's last plan and what it was built for

    def __repr__(self):
        return (f"AdaptiveSolver(min_iterations={self.min_iterations}, max_iterations={self.max_iterations}, "
                f"tolerance_factor={self.tolerance_factor}, check_every={self.check_every}, rejoin={self.rejoin}, "
                f"relative_tolerance={self.relative_tolerance})")

    def solve(self, world):
        arb = world.arbiters
        max_iterations = world.iterations if self.max_iterations is None else self.max_iterations
        arbiter_mask, joint_mask = world.arbiter_awake, world.joint_awake
        n_arb = arb.body1.shape[0]
        asleep = int(n_arb - np.count_nonzero(arbiter_mask))
        if not world.accumulate_impulses:
            # Without accumulated impulses there is no increment to judge: plain passes.
            iterate(arb, world.joints, world.bodies, max_iterations, False, arbiter_mask, joint_mask)
            return self.stats(n_arb, asleep, max_iterations * (n_arb - asleep), 0)
        min_passes, factor, gravity_dt, check_every, rejoin, relative = self.pass_plan(world)[1:]
        passes, frozen, _ = iterate_adaptive(arb, world.joints, world.bodies, min(min_passes, max_iterations),
                                             max_iterations, factor, gravity_dt, arbiter_mask, joint_mask, check_every,
                                             rejoin, relative)
        return self.stats(n_arb, asleep, passes, frozen)

    def whole_step(self, world, method):
        """The step in one kernel call (Box2DLiteMethod.plain_step), with these passes."""
        max_iterations = world.iterations if self.max_iterations is None else self.max_iterations
        n_arb, passes, frozen, _, _ = method.plain_step(world, max_iterations, self.pass_plan(world))
        return self.stats(n_arb, 0, passes, frozen)

    def pass_plan(self, world, done=0):
        """passes.masked_passes' plan for this solver in `world`, after `done` passes over every
        arbiter have run elsewhere (a learned solver's cheap passes): those count towards the
        minimum, and judging starts no earlier than the first pass run here."""
        key = (*world.gravity.tolist(), world.dt, done)
        if key != self._plan_key:
            # Built again only when gravity or the step changes (a NumPy call on scalars costs a
            # microsecond, a tenth of a small scene's passes).
            gravity_dt = float(np.hypot(key[0], key[1])) * world.dt
            self._plan_key, self._plan = key, (ADAPTIVE_MODE, max(1, self.min_iterations - done), self.tolerance_factor,
                                               gravity_dt, self.check_every, self.rejoin, self.relative_tolerance)
        return self._plan

    @staticmethod
    def stats(n_arb, asleep, passes, frozen):
        """A step's statistics (also built by the whole-step kernel's path)."""
        iterated = n_arb - asleep
        return {
            "arbiters": n_arb, "asleep": asleep, "iterated": iterated, "frozen": int(frozen),
            "arbiter_passes": int(passes),
            "iteration_equivalents": passes / iterated if iterated else 0.0,
        }
