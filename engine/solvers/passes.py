"""The passes a box2d-lite step runs over its arbiters and joints: plain, adaptive or certified,
one kernel for every caller (the one-call step, the separate calls and the learner's solves).

A plan is one tuple, (mode, min_passes, tolerance_factor, gravity_dt, check_every, rejoin,
relative_tolerance): PLAIN, ADAPTIVE's (AdaptiveSolver.pass_plan) or CERTIFIED's
(CertifiedSolver.pass_plan, tolerance_factor the certificate and gravity_dt its |g| dt).
"""
import numba
import numpy as np

from engine.solvers.adaptive import iterate_adaptive
from engine.solvers.box2d_lite import ADAPTIVE_MODE, CERTIFIED_MODE, PLAIN_MODE, iterate
from engine.solvers.certified import certified_passes

PLAIN = (PLAIN_MODE, 0, 0.0, 0.0, 1, False, 0.0)


@numba.njit(cache=True)
def masked_passes(arb, jt, bodies, iterations, accumulate_impulses, solve_mask, joint_mask, plan):
    """Up to `iterations` passes over the arbiters in solve_mask and the joints in joint_mask, as
    `plan` says (adaptive and certified passes need accumulated impulses; without them the
    passes are plain). Returns (arbiter passes, arbiters frozen, passes, arbiters uncertified)."""
    mode, min_passes, tolerance_factor, gravity_dt, check_every, rejoin, relative_tolerance = plan
    if mode == ADAPTIVE_MODE and accumulate_impulses:
        arbiter_passes, frozen, passes = iterate_adaptive(
            arb, jt, bodies, min(min_passes, iterations), iterations, tolerance_factor, gravity_dt, solve_mask,
            joint_mask, check_every, rejoin, relative_tolerance)
        return arbiter_passes, frozen, passes, 0
    if mode == CERTIFIED_MODE and accumulate_impulses:
        passes, uncertified = certified_passes(arb, jt, bodies, solve_mask, joint_mask, gravity_dt, iterations,
                                               min_passes, tolerance_factor)
        return passes * np.count_nonzero(solve_mask), 0, passes, uncertified
    iterate(arb, jt, bodies, iterations, accumulate_impulses, solve_mask, joint_mask)
    return iterations * np.count_nonzero(solve_mask), 0, iterations, 0
