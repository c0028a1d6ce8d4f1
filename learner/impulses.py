"""Numba kernels that put predicted impulses into a world and find accepted arbiters beside deferred ones."""
import numba
import numpy as np

from engine.integrate import apply_impulse


@numba.njit(cache=True)
def apply_impulses(arb, mask, p, bodies):
    """Set the accumulated impulses of masked arbiters to p (A, 4), applying the difference.

    Applying only the change from what is already accumulated keeps the velocities exactly
    those the new accumulated impulses imply (the warm start and cheap iterations included).
    """
    for a in range(arb.body1.shape[0]):
        if not mask[a]:
            continue
        b1, b2 = np.uint64(arb.body1[a]), np.uint64(arb.body2[a])
        nx, ny = arb.normal[a, 0], arb.normal[a, 1]
        tx, ty = ny, -nx
        for c in range(arb.count[a]):
            dpn = p[a, 2 * c] - arb.pn[a, c]
            dpt = p[a, 2 * c + 1] - arb.pt[a, c]
            arb.pn[a, c] = p[a, 2 * c]
            arb.pt[a, c] = p[a, 2 * c + 1]
            apply_impulse(bodies, b1, b2, dpn * nx + dpt * tx, dpn * ny + dpt * ty,
                          arb.r1[a, c, 0], arb.r1[a, c, 1], arb.r2[a, c, 0], arb.r2[a, c, 1])


@numba.njit(cache=True)
def touching_deferred(arb, accept, inv_mass):
    """Accepted arbiters that share a dynamic body with a deferred one.

    The deferred arbiters are re-solved around the accepted impulses, which stay fixed: an
    error in an accepted neighbour cannot be corrected, so a cautious gate defers those too.
    """
    n_bodies = inv_mass.shape[0]
    has_deferred = np.zeros(n_bodies, dtype=np.bool_)
    for a in range(arb.body1.shape[0]):
        if not accept[a]:
            has_deferred[np.uint64(arb.body1[a])] = True
            has_deferred[np.uint64(arb.body2[a])] = True
    out = np.zeros(arb.body1.shape[0], dtype=np.bool_)
    for a in range(arb.body1.shape[0]):
        if accept[a]:
            b1, b2 = np.uint64(arb.body1[a]), np.uint64(arb.body2[a])
            if (inv_mass[b1] != 0.0 and has_deferred[b1]) or (inv_mass[b2] != 0.0 and has_deferred[b2]):
                out[a] = True
    return out
