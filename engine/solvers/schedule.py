"""An order for the sequential-impulse passes that keeps Box2D-Lite's results bit for bit: arbiters
that share no dynamic body commute, so each level's arbiters are independent."""
import numba
import numpy as np


@numba.njit(cache=True)
def levels(body1, body2, inv_mass, n_bodies, mask=None):
    """(level, top): each arbiter's level, one more than the last level seen on either of its
    dynamic bodies in Box2D-Lite's order (0 for an arbiter outside `mask`), and the highest."""
    n = body1.shape[0]
    last = np.zeros(n_bodies, np.int64)
    level = np.zeros(n, np.uint64)
    top = 0
    for a in range(n):
        if mask is not None and not mask[a]:
            continue
        b1, b2 = np.uint64(body1[a]), np.uint64(body2[a])
        lv = 0
        if inv_mass[b1] != 0.0:
            lv = last[b1]
        if inv_mass[b2] != 0.0 and last[b2] > lv:
            lv = last[b2]
        lv += 1
        level[a] = lv
        if inv_mass[b1] != 0.0:
            last[b1] = lv
        if inv_mass[b2] != 0.0:
            last[b2] = lv
        if lv > top:
            top = lv
    return level, top
