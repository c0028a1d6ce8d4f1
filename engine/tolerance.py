"""METRICS.md §1's tolerance on an arbiter's impulses, defined once:

    tol = RELATIVE * ||P|| + ABSOLUTE * m_eff * |g| * dt,   m_eff = 1 / (invMass1 + invMass2)

The adaptive freeze, the learner's feature scales, its gate and certificate, training's loss
and every prediction-rate measure call `tolerance`; it takes scalars inside kernels and
arrays from Python.
"""
import numba

RELATIVE = 0.05
ABSOLUTE = 0.01


@numba.njit(cache=True)
def tolerance(p_norm, m_eff, g_dt):
    """The tolerance for impulses of norm `p_norm` on effective mass `m_eff`, `g_dt` = |g| dt."""
    return RELATIVE * p_norm + ABSOLUTE * m_eff * g_dt
