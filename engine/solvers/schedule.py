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


@numba.njit(cache=True)
def lane_slots(level, top, lanes):
    """(group, lane, groups): each arbiter's group and lane when every level's arbiters, in
    their order, fill groups of `lanes` (a level's groups after the last level's), -1 for an
    arbiter of level 0 (outside the mask); and how many groups there are."""
    size = np.zeros(top + 1, np.int64)
    for a in range(level.shape[0]):
        size[level[a]] += 1
    first = np.empty(top + 1, np.int64)
    n_groups = 0
    for lv in range(1, top + 1):
        first[lv] = n_groups
        n_groups += (size[lv] + lanes - 1) // lanes
    fill = np.zeros(top + 1, np.int64)
    group = np.full(level.shape[0], -1, np.int64)
    lane = np.full(level.shape[0], -1, np.int64)
    for a in range(level.shape[0]):
        lv = level[a]
        if lv == 0:
            continue
        group[a] = first[lv] + fill[lv] // lanes
        lane[a] = fill[lv] % lanes
        fill[lv] += 1
    return group, lane, n_groups
