"""Adaptive iterations: sequential impulses that stop iterating an arbiter once it has converged.

Every arbiter in the mask gets `min_iterations` passes; after each later pass an arbiter whose
impulse increment in that pass fell below its tolerance is frozen, and rejoins only if a
neighbour that has not converged pushes one of its bodies afterwards. The loop ends when
every arbiter is frozen and untouched, or after `max_iterations` passes; joints get every
pass. The tolerance is METRICS.md §1's, times a factor:

    tol = factor * (0.05 * ||P|| + 0.01 * m_eff * |g| * dt),   m_eff = 1 / (invMass1 + invMass2)

with `P` the arbiter's accumulated (Pn, Pt) over its contact slots and the increment the change
of those numbers in the last pass. An arbiter freezes only when its increment is strictly
below the tolerance, so a zero factor never freezes anything and reproduces the plain
`box2d-lite` iterations bit for bit (the same passes, the same order, the same arithmetic).
"""
import numba
import numpy as np

from engine.joints import apply_joint_impulse
# The plain kernel's per-arbiter solves, so both kernels share one arithmetic.
from engine.solvers.box2d_lite import _pack_points, _solve_one, _solve_two, iterate
from engine.solvers.schedule import level_order

# The prototype's "convergence freeze" settings (LEARNING-NOTES.md): 2 passes for all, then
# only the arbiters whose increment exceeds 0.1 x the tolerance.
DEFAULT_MIN_ITERATIONS = 2
DEFAULT_TOLERANCE_FACTOR = 0.1

# METRICS.md §1: relative and absolute (gravity impulse over one step) parts of the tolerance.
RELATIVE_TOL = 0.05
GRAVITY_TOL = 0.01


@numba.njit(inline="always")
def _snapshot(arb, a, saved, slot):
    for c in range(arb.count[a]):
        saved[slot, c, 0] = arb.pn[a, c]
        saved[slot, c, 1] = arb.pt[a, c]


@numba.njit(inline="always")
def _converged(arb, a, saved, slot, relative_tol, gravity_tol):
    """Was arbiter a's last increment below its tolerance? (gravity_tol: its absolute part)"""
    inc2 = 0.0
    p2 = 0.0
    for c in range(arb.count[a]):
        dn = arb.pn[a, c] - saved[slot, c, 0]
        dt = arb.pt[a, c] - saved[slot, c, 1]
        inc2 += dn * dn + dt * dt
        p2 += arb.pn[a, c] * arb.pn[a, c] + arb.pt[a, c] * arb.pt[a, c]
    tol = relative_tol * np.sqrt(p2) + gravity_tol[a]
    return inc2 < tol * tol


@numba.njit(cache=True)
def iterate_adaptive(arb, jt, vel, angvel, inv_mass, inv_inertia, min_iterations, max_iterations,
                     tolerance_factor, gravity_dt, solve_mask, joint_mask):
    """Up to `max_iterations` passes over the arbiters in solve_mask that have not converged.

    Joints in joint_mask get every pass (they are few; freezing them drifts soft chains).
    Arbiters outside solve_mask are left alone (a learned solver's accepted predictions, a
    sleeping island). Returns (arbiter passes, arbiters frozen at the end, passes run).

    Arbiters are visited in the plain kernel's level order, which keeps every body's sequence
    of solves, so the results equal passes in Box2D-Lite's order; passes that judge nothing
    run the plain kernel's loop (two independent arbiters side by side).
    """
    n_arb = arb.body1.shape[0]
    n_joint = jt.body1.shape[0]
    order, starts = level_order(arb.body1, arb.body2, inv_mass, vel.shape[0])
    packed = _pack_points(arb)
    # Sequence numbers order the solves of the step. frozen_at[a]: when a froze (-1: still
    # iterating); touched[b]: the last solve that had not converged and moved dynamic body b.
    # A frozen arbiter whose body is touched after it froze is stale again and rejoins:
    # sequential impulses couple neighbours, so convergence is judged locally.
    frozen_at = np.full(n_arb, -1, np.int64)
    touched = np.full(vel.shape[0], -1, np.int64)
    # The tolerance's parts: relative to ||P||, and each arbiter's share of a step of gravity.
    relative_tol = tolerance_factor * RELATIVE_TOL
    gravity_tol = np.empty(n_arb)
    for a in range(n_arb):
        im = inv_mass[arb.body1[a]] + inv_mass[arb.body2[a]]
        gravity_tol[a] = tolerance_factor * GRAVITY_TOL * gravity_dt / im if im > 0.0 else 0.0
    todo = np.empty(n_arb, np.int64)
    todo_starts = np.empty(starts.shape[0], np.int64)
    saved = np.empty((2, 2, 2))
    arbiter_passes = 0
    frozen = 0
    passes = 0
    seq = 0
    count = arb.count
    for it in range(max_iterations):
        # This pass's arbiters, grouped by level: the unfrozen, and the frozen whose bodies
        # were touched after they froze.
        n_todo = 0
        for lv in range(starts.shape[0] - 1):
            todo_starts[lv] = n_todo
            for k in range(starts[lv], starts[lv + 1]):
                a = order[k]
                if not solve_mask[a]:
                    continue
                if frozen_at[a] >= 0:
                    if touched[arb.body1[a]] <= frozen_at[a] and touched[arb.body2[a]] <= frozen_at[a]:
                        continue
                    frozen_at[a] = -1
                    frozen -= 1
                todo[n_todo] = a
                n_todo += 1
        todo_starts[starts.shape[0] - 1] = n_todo
        if n_todo == 0 and n_joint == 0:
            break
        passes += 1
        arbiter_passes += n_todo
        # Freezing is judged once the minimum is done; after the last pass it would not matter.
        if it + 1 >= min_iterations and it + 1 < max_iterations:
            for k in range(n_todo):
                a = todo[k]
                _snapshot(arb, a, saved, 0)
                _solve_one(a, arb, packed, vel, angvel, inv_mass, inv_inertia, True)
                seq += 1
                if _converged(arb, a, saved, 0, relative_tol, gravity_tol):
                    frozen_at[a] = seq
                    frozen += 1
                else:
                    # Static bodies never move, so they carry no staleness.
                    if inv_mass[arb.body1[a]] != 0.0:
                        touched[arb.body1[a]] = seq
                    if inv_mass[arb.body2[a]] != 0.0:
                        touched[arb.body2[a]] = seq
        else:
            # The plain kernel's pass: two independent two-point arbiters side by side.
            for lv in range(todo_starts.shape[0] - 1):
                k = todo_starts[lv]
                end = todo_starts[lv + 1]
                while k < end:
                    a = todo[k]
                    if k + 1 < end and count[a] == 2 and count[todo[k + 1]] == 2:
                        _solve_two(a, todo[k + 1], arb, packed, vel, angvel, inv_mass, inv_inertia, True)
                        k += 2
                    else:
                        _solve_one(a, arb, packed, vel, angvel, inv_mass, inv_inertia, True)
                        k += 1
            seq += n_todo
        for j in range(n_joint):
            if joint_mask[j]:
                apply_joint_impulse(jt, j, vel, angvel, inv_mass, inv_inertia)
    return arbiter_passes, frozen, passes


def _check_count(value, name, minimum):
    if isinstance(value, bool) or not isinstance(value, (int, np.integer)) or value < minimum:
        raise ValueError(f"{name}: must be an integer of at least {minimum}, got {value!r}")
    return int(value)


class AdaptiveSolver:
    """The analytic solve with adaptive iterations; a configuration for speed-against-error.

    `max_iterations=None` uses the scene's iteration count. Steps return statistics:
    `arbiters` (this step's), `asleep` (left alone: in a sleeping island), `iterated` (given at
    least one pass), `frozen` (stopped before the maximum), `arbiter_passes` and
    `iteration_equivalents` (passes per iterated arbiter; the plain method's is `iterations`).
    """

    name = "analytic"

    def __init__(self, min_iterations=DEFAULT_MIN_ITERATIONS, max_iterations=None,
                 tolerance_factor=DEFAULT_TOLERANCE_FACTOR):
        self.min_iterations = _check_count(min_iterations, "min_iterations", 1)
        self.max_iterations = None if max_iterations is None else _check_count(max_iterations, "max_iterations", 0)
        if isinstance(tolerance_factor, bool) or not isinstance(tolerance_factor, (int, float)) \
                or not np.isfinite(tolerance_factor) or tolerance_factor < 0:
            raise ValueError(f"tolerance_factor: must be a finite number >= 0, got {tolerance_factor!r}")
        self.tolerance_factor = float(tolerance_factor)

    def __repr__(self):
        return (f"AdaptiveSolver(min_iterations={self.min_iterations}, max_iterations={self.max_iterations}, "
                f"tolerance_factor={self.tolerance_factor})")

    def solve(self, world):
        arb = world.arbiters
        max_iterations = world.iterations if self.max_iterations is None else self.max_iterations
        arbiter_mask, joint_mask = world.arbiter_awake, world.joint_awake
        n_arb = arb.body1.shape[0]
        asleep = int(n_arb - np.count_nonzero(arbiter_mask))
        iterated = n_arb - asleep
        if not world.accumulate_impulses:
            # Without accumulated impulses there is no increment to judge: plain passes.
            iterate(arb, world.joints, world.vel, world.angvel, world.inv_mass, world.inv_inertia,
                    max_iterations, False, arbiter_mask, joint_mask)
            passes, frozen = iterated * max_iterations, 0
        else:
            gravity_dt = float(np.hypot(*world.gravity)) * world.dt
            passes, frozen, _ = iterate_adaptive(
                arb, world.joints, world.vel, world.angvel, world.inv_mass, world.inv_inertia,
                min(self.min_iterations, max_iterations), max_iterations, self.tolerance_factor,
                gravity_dt, arbiter_mask, joint_mask)
        return {
            "arbiters": n_arb, "asleep": asleep, "iterated": iterated, "frozen": int(frozen),
            "arbiter_passes": int(passes),
            "iteration_equivalents": passes / iterated if iterated else 0.0,
        }

