"""METRICS.md §1's tolerance on an arbiter's impulses, defined once (docs/DESIGN.md, one tolerance):

    tol = RELATIVE * ||P|| + ABSOLUTE * m_eff * |g| * dt,   m_eff = 1 / (invMass1 + invMass2)
"""
import numba

RELATIVE = 0.05
ABSOLUTE = 0.01


@numba.njit(cache=True)
def tolerance(p_norm, m_eff, g_dt):
    """The tolerance for impulses of norm `p_norm` on effective mass `m_eff`, `g_dt` = |g| dt."""
    return RELATIVE * p_norm + ABSOLUTE * m_eff * g_dt
