"""Adaptive iterations: sequential impulses that stop iterating an arbiter once it has converged
(docs/DESIGN.md, adaptive iterations)."""
import numba
import numpy as np

from engine.joints import apply_joint_impulse
from engine.options import WorkOptions
# The plain kernel's per-arbiter solves, so both kernels share one arithmetic.
from engine.solvers.box2d_lite import (ADAPTIVE_MODE, BIAS, MASS_N, MASS_T, R1X, R1Y, R2X, R2Y, iterate, load_pair,
                                       pack_points, point_impulses, store_pair)
from engine.solvers.schedule import level_order
from engine.tolerance import ABSOLUTE, RELATIVE

DEFAULTS = WorkOptions()  # the scene's defaults (engine/options.py) are the solver's
# The prototype's "convergence freeze" (LEARNING-NOTES.md), as AdaptiveSolver keywords.
PROTOTYPE = {"min_iterations": 2, "tolerance_factor": 0.1, "relative_tolerance": RELATIVE}


@numba.njit(inline="always")
def _tracked_point(v, a, c, im1, ii1, im2, ii2, arb, packed):
    """The plain kernel's point solve (accumulated impulses), also returning the point's
    squared increment and squared accumulated impulse, for judging convergence in the pass."""
    q = packed[a, c]
    pn0 = arb.pn[a, c]
    pt0 = arb.pt[a, c]
    out = point_impulses(v[0], v[1], v[2], v[3], v[4], v[5], im1, ii1, im2, ii2,
                 arb.normal[a, 0], arb.normal[a, 1], q[R1X], q[R1Y], q[R2X], q[R2Y],
                 q[MASS_N], q[MASS_T], q[BIAS], pn0, pt0, arb.friction[a], True)
    pn, pt = out[6], out[7]
    arb.pn[a, c] = pn
    arb.pt[a, c] = pt
    dn = pn - pn0
    dt = pt - pt0
    return out[:6], dn * dn + dt * dt, pn * pn + pt * pt


@numba.njit(inline="always")
def _tracked_one(a, arb, packed, vel, angvel, inv_mass, inv_inertia):
    """One pass over arbiter a's points; returns its squared increment and squared impulse."""
    b1, b2 = np.uint64(arb.body1[a]), np.uint64(arb.body2[a])
    im1, ii1, im2, ii2 = inv_mass[b1], inv_inertia[b1], inv_mass[b2], inv_inertia[b2]
    v = load_pair(vel, angvel, b1, b2)
    inc2 = 0.0
    p2 = 0.0
    for c in range(arb.count[a]):
        v, dinc, dp = _tracked_point(v, a, c, im1, ii1, im2, ii2, arb, packed)
        inc2 += dinc
        p2 += dp
    store_pair(vel, angvel, b1, b2, v)
    return inc2, p2


@numba.njit(inline="always")
def _tracked_two(a, b, arb, packed, vel, angvel, inv_mass, inv_inertia):
    """_tracked_one for two independent two-point arbiters, interleaved in straight-line code
    so their dependency chains overlap."""
    a1, a2, b1, b2 = np.uint64(arb.body1[a]), np.uint64(arb.body2[a]), np.uint64(arb.body1[b]), np.uint64(arb.body2[b])
    ima1, iia1, ima2, iia2 = inv_mass[a1], inv_inertia[a1], inv_mass[a2], inv_inertia[a2]
    imb1, iib1, imb2, iib2 = inv_mass[b1], inv_inertia[b1], inv_mass[b2], inv_inertia[b2]
    va = load_pair(vel, angvel, a1, a2)
    vb = load_pair(vel, angvel, b1, b2)
    va, inc_a0, p_a0 = _tracked_point(va, a, 0, ima1, iia1, ima2, iia2, arb, packed)
    vb, inc_b0, p_b0 = _tracked_point(vb, b, 0, imb1, iib1, imb2, iib2, arb, packed)
    va, inc_a1, p_a1 = _tracked_point(va, a, 1, ima1, iia1, ima2, iia2, arb, packed)
    vb, inc_b1, p_b1 = _tracked_point(vb, b, 1, imb1, iib1, imb2, iib2, arb, packed)
    store_pair(vel, angvel, a1, a2, va)
    store_pair(vel, angvel, b1, b2, vb)
    return inc_a0 + inc_a1, p_a0 + p_a1, inc_b0 + inc_b1, p_b0 + p_b1


@numba.njit(inline="always")
def below_tolerance(inc2, p2, relative_tol, gravity_tol):
    """Is an increment (squared norm inc2) below the tolerance of an impulse (squared norm p2)?

    Scalars only: an inlined helper taking arrays, with branches, would keep numba's reference
    counting of those arrays (and of every array of the arbiter store) in the hot loop."""
    tol = relative_tol * np.sqrt(p2) + gravity_tol
    return inc2 < tol * tol


@numba.njit(cache=True)
def gravity_tolerances(arb, inv_mass, tolerance_factor, gravity_impulse):
    """Each arbiter's absolute tolerance: tolerance_factor x ABSOLUTE of `gravity_impulse`
    (|g| times the step, or a soft-step substep) on its effective mass; 0 between static bodies."""
    n = arb.body1.shape[0]
    out = np.empty(n)
    for a in range(n):
        im = inv_mass[arb.body1[a]] + inv_mass[arb.body2[a]]
        out[a] = tolerance_factor * ABSOLUTE * gravity_impulse / im if im > 0.0 else 0.0
    return out


@numba.njit(cache=True)
def iterate_adaptive(arb, jt, bodies, min_iterations, max_iterations, tolerance_factor, gravity_dt, solve_mask,
                     joint_mask, check_every=1, rejoin=True, relative_tolerance=RELATIVE):
    """Up to `max_iterations` passes over the arbiters in solve_mask that have not converged, and
    every pass over the joints in joint_mask; arbiters outside solve_mask (accepted predictions, a
    sleeping island) are left alone. Returns (arbiter passes, arbiters frozen at the end, passes run)."""
    vel, angvel, inv_mass, inv_inertia = bodies.vel, bodies.angvel, bodies.inv_mass, bodies.inv_inertia
    n_arb = arb.body1.shape[0]
    n_joint = jt.body1.shape[0]
    order, starts = level_order(arb.body1, arb.body2, inv_mass, vel.shape[0])
    packed = pack_points(arb)
    # Sequence numbers order the solves of the step. frozen_at[a]: when a froze (-1: still
    # iterating); touched[b]: the last solve that had not converged and moved body b.
    frozen_at = np.full(n_arb, -1, np.int64)
    touched = np.full(vel.shape[0] + 1, -1, np.int64)

    # The bodies whose touches make an arbiter stale: a static body never moves, so it reads
    # the extra slot past the bodies, which no solve writes.
    moved1 = np.empty(n_arb, np.uint64)
    moved2 = np.empty(n_arb, np.uint64)
    for a in range(n_arb):
        b1, b2 = arb.body1[a], arb.body2[a]
        moved1[a] = b1 if inv_mass[b1] != 0.0 else vel.shape[0]
        moved2[a] = b2 if inv_mass[b2] != 0.0 else vel.shape[0]
    # The tolerance's parts: relative to ||P||, and each arbiter's share of a step of gravity.
    relative_tol = tolerance_factor * relative_tolerance
    gravity_tol = gravity_tolerances(arb, inv_mass, tolerance_factor, gravity_dt)
    todo = np.empty(n_arb, np.int64)
    todo_starts = np.empty(starts.shape[0], np.int64)
    arbiter_passes = 0
    frozen = 0
    passes = 0
    seq = 0
    count = arb.count
    judge = True
    n_todo = 0
    for it in range(max_iterations):
        # This pass's arbiters, grouped by level: the unfrozen, and (with rejoin) the frozen
        # whose bodies were touched after they froze. After an unjudged pass nothing froze
        # or went stale (check_every > 1), so the list stands.
        if judge:
            n_todo = 0
            for lv in range(starts.shape[0] - 1):
                todo_starts[lv] = n_todo
                for k in range(starts[lv], starts[lv + 1]):
                    # Branch-free: whether an arbiter is frozen or stale is data, and
                    # mispredicted branches here cost as much as a sparse pass's solves.
                    a = np.uint64(order[k])
                    at = frozen_at[a]
                    stale = (touched[moved1[a]] > at) | (touched[moved2[a]] > at)
                    take = solve_mask[a] & ((at < 0) | (rejoin & stale))
                    frozen -= take & (at >= 0)
                    frozen_at[a] = -1 if take else at
                    todo[n_todo] = a
                    n_todo += take
            todo_starts[starts.shape[0] - 1] = n_todo
        if n_todo == 0 and n_joint == 0:
            break
        passes += 1
        arbiter_passes += n_todo
        # Judged from the minimum on, every check_every passes; after the last it would not matter.
        judge = it + 1 >= min_iterations and it + 1 < max_iterations \
            and (it + 1 - min_iterations) % check_every == 0
        for lv in range(todo_starts.shape[0] - 1):
            k = todo_starts[lv]
            end = todo_starts[lv + 1]
            while k < end:
                a = np.uint64(todo[k])
                if k + 1 < end and count[a] == 2 and count[todo[k + 1]] == 2:
                    b = np.uint64(todo[k + 1])
                    inc_a, p_a, inc_b, p_b = _tracked_two(a, b, arb, packed, vel, angvel, inv_mass,
                                                          inv_inertia)
                    if judge:
                        seq += 1
                        if below_tolerance(inc_a, p_a, relative_tol, gravity_tol[a]):
                            frozen_at[a] = seq
                            frozen += 1
                        else:
                            touched[np.uint64(arb.body1[a])] = seq
                            touched[np.uint64(arb.body2[a])] = seq
                        seq += 1
                        if below_tolerance(inc_b, p_b, relative_tol, gravity_tol[b]):
                            frozen_at[b] = seq
                            frozen += 1
                        else:
                            touched[np.uint64(arb.body1[b])] = seq
                            touched[np.uint64(arb.body2[b])] = seq
                    else:
                        seq += 2
                    k += 2
                else:
                    inc_a, p_a = _tracked_one(a, arb, packed, vel, angvel, inv_mass, inv_inertia)
                    seq += 1
                    if judge:
                        if below_tolerance(inc_a, p_a, relative_tol, gravity_tol[a]):
                            frozen_at[a] = seq
                            frozen += 1
                        else:
                            touched[np.uint64(arb.body1[a])] = seq
                            touched[np.uint64(arb.body2[a])] = seq
                    k += 1
        for j in range(n_joint):
            if joint_mask[j]:
                apply_joint_impulse(jt, j, bodies)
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
        gravity_dt = float(np.hypot(world.gravity[0], world.gravity[1])) * world.dt
        return (ADAPTIVE_MODE, max(1, self.min_iterations - done), self.tolerance_factor, gravity_dt, self.check_every,
                self.rejoin, self.relative_tolerance)

    @staticmethod
    def stats(n_arb, asleep, passes, frozen):
        """A step's statistics (also built by the whole-step kernel's path)."""
        iterated = n_arb - asleep
        return {
            "arbiters": n_arb, "asleep": asleep, "iterated": iterated, "frozen": int(frozen),
            "arbiter_passes": int(passes),
            "iteration_equivalents": passes / iterated if iterated else 0.0,
        }
